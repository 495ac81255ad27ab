"""2. Publish-path cost with a fault active: µs per message added over the bare publish.

A node process with an agent (``nodes/fault_probe.py``) publishes std_msgs/String with
no subscriber, in rounds that time the class's ``publish`` (bare) against the hooked one
on the same publisher, while this process cycles the faults: none, drop 0.0 / 0.5 / 1.0,
corrupt with a trivial mutator, delay 0 ms. Each round is labelled with the fault its
agent had before and after it, so the phases are told apart in the node process itself.

Reported per fault: wall µs per ``publish`` call (on the publishing thread) and process
CPU µs per message (every thread of the node process: a delay's release runs on the
scheduler thread), each as added over the bare publish. A stage's own cost is the hooked
time minus the bare publishes that still happen per message, and its ratio to the bare
publish of the same rounds. The publishes per message are the phase's counters (``(seen -
dropped - overflowed + duplicated) / seen``: what was published of what the fault saw),
the nominal ``1 - rate`` / ``1 + rate`` only if a phase has no counters. The hooked time
includes the hook's own idle cost (the ``none`` phase), so the stage is not measured
smaller than it is.

Targets: drop decision ≤ 2 µs per message; each stage of issue 16 (burst loss,
duplicate, reorder) and the drop decision <= 0.3 x the bare publish.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable
from typing import Any

from graphs import probe_fault_rounds, publishes_per_message
from report import Report

from faultplane import (
    corrupt_topic,
    delay_messages,
    drop_messages,
    duplicate_messages,
    reorder_messages,
)

TOPIC = "/cost"


def _identity(msg: Any) -> Any:
    return msg


PHASES: dict[str, Callable[[], Any] | None] = {
    "none": None,
    "drop 0.0": lambda: drop_messages(TOPIC, 0.0, seed=1),
    "drop 0.5": lambda: drop_messages(TOPIC, 0.5, seed=1),
    "drop 1.0": lambda: drop_messages(TOPIC, 1.0, seed=1),
    "drop 0.5 burst 4": lambda: drop_messages(TOPIC, 0.5, seed=1, burst=4.0),
    "duplicate 0.1": lambda: duplicate_messages(TOPIC, 0.1, seed=1),
    "reorder 0.1": lambda: reorder_messages(TOPIC, 0.1, seed=1),
    "corrupt": lambda: corrupt_topic(TOPIC, _identity),
    "delay 0": lambda: delay_messages(TOPIC, 0),
}
# The real publishes per message a fault leaves (the rest of the hooked time is its own),
# nominal: the phases' counters give the measured ones.
PUBLISHES = {"drop 0.0": 1.0, "drop 0.5": 0.5, "drop 1.0": 0.0, "drop 0.5 burst 4": 0.5,
             "duplicate 0.1": 1.1}
# The stages whose own cost is held to 0.3 x the bare publish (issue 16).
RATIO_TARGETS = ("drop 0.5", "drop 0.5 burst 4", "duplicate 0.1", "reorder 0.1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    cycles, phase_s = (2, 0.5) if args.quick else (6, 1.0)
    report = Report("fault_cost", "2. Publish-path cost with a fault active", quick=args.quick)
    rounds, counters = probe_fault_rounds(PHASES, TOPIC, cycles, phase_s)

    by_label: dict[str, list[dict[str, float]]] = {}
    for r in rounds:
        by_label.setdefault(r["label"], []).append(r)
    rows = []
    summary: dict[str, dict[str, float]] = {}
    for phase in PHASES:
        rs = by_label.get(phase, [])
        if not rs:
            report.note(f"no rounds were measured under {phase}")
            continue
        bare = statistics.median(r["bare_us"] for r in rs)
        hooked = statistics.median(r["hooked_us"] for r in rs)
        added = statistics.median(r["hooked_us"] - r["bare_us"] for r in rs)
        cpu_added = statistics.median(r["hooked_cpu_us"] - r["bare_cpu_us"] for r in rs)
        publishes = publishes_per_message(counters.get(phase, {}), PUBLISHES.get(phase, 1.0))
        stage = statistics.median(r["hooked_us"] - publishes * r["bare_us"] for r in rs)
        ratio = statistics.median((r["hooked_us"] - publishes * r["bare_us"]) / r["bare_us"]
                                  for r in rs)
        summary[phase] = {"rounds": len(rs), "bare_us": bare, "hooked_us": hooked,
                          "added_us": added, "cpu_added_us": cpu_added,
                          "decision_us": stage, "stage_us": stage, "stage_ratio": ratio}
        c = counters.get(phase, {})
        rows.append([phase, len(rs), bare, hooked, added, cpu_added, stage, ratio,
                     "/".join(str(c.get(name, 0)) for name in (
                         "seen", "dropped", "mutated", "delayed", "overflowed", "duplicated",
                         "reordered")) if c else "-"])
    report.table("µs per message, String, no subscriber (medians over rounds; added = "
                 "hooked - bare in the same round; stage = hooked - publishes * bare)",
                 ["fault", "rounds", "bare", "hooked", "added (wall)", "added (CPU)",
                  "stage", "stage / bare",
                  "seen/dropped/mutated/delayed/overflowed/duplicated/reordered"], rows)
    report.data.update(summary=summary, counters=counters, cycles=cycles, phase_s=phase_s,
                       rounds=rounds)
    if "drop 0.5" in summary:
        report.target("drop 0.5: decision cost per message", summary["drop 0.5"]["decision_us"],
                      2.0, "µs")
    if "drop 0.0" in summary:
        report.target("drop 0.0 (decision, every message kept): added per message",
                      summary["drop 0.0"]["added_us"], 2.0, "µs")
    for phase in RATIO_TARGETS:
        if phase in summary:
            report.target(f"{phase}: the stage's cost / a bare publish",
                          summary[phase]["stage_ratio"], 0.3, "x")
    report.save()


if __name__ == "__main__":
    main()
