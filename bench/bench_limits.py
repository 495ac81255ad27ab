"""12. limit_rate and limit_bandwidth: their per-message cost, and their accuracy.

Cost: a node process with an agent (``nodes/fault_probe.py``) times the class's
``publish`` of a small std_msgs/String (no subscriber) against the hooked one on the same
publisher, in rounds, while this process cycles: no fault, ``limit_rate`` at 100 kHz and
``limit_bandwidth`` at 10 GB/s (which every message passes: a message that goes at once is
passed on serialized, so the size costs nothing the publish would not have spent). A
limited message costs the decision but no publish, so the stage's cost is the hooked
time less the bare publishes that still happen (``hooked - passed * bare``, as the
drop decision's in bench_fault_cost.py), as a ratio of the bare publish measured beside
it in the same round.

Accuracy: a source paced by the clock (``nodes/paced_source.py``; an rclpy timer is too
irregular at kHz) publishes 5 to 100 times faster than the limit to a listener in
another process; the delivered rate is ``(k - 1) / (t_k - t_1)`` over the publish stamps
of the k messages the listener received, for ``hz`` = 1, 10, 100, 1000;
``limit_bandwidth`` likewise in bytes per second (CDR sizes, over the listener's receive
times: its queue releases them) over a stream four times too fast for it, the block kept
open until the queue has emptied. A source stalled longer than half a period (a loaded
machine) loses that time: the limit does not catch up (its burst is 1).

Targets: each stage's added cost <= 0.3x a bare publish; limit_rate within 2 % of hz;
limit_bandwidth within 5 % of bytes_per_s.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from graphs import (
    PYTHON,
    bench_node,
    example_node,
    probe_fault_rounds,
    publishes_per_message,
    wait_for_agents,
    wait_until,
)
from report import Report

from faultplane import Coordinator, limit_bandwidth, limit_rate

TOPIC = "/limits_cost"

PHASES: dict[str, Callable[[], Any] | None] = {
    "none": None,
    "limit_rate": lambda: limit_rate(TOPIC, 100_000),
    "limit_bandwidth": lambda: limit_bandwidth(TOPIC, 1e10),
}


def measure_cost(report: Report, quick: bool) -> None:
    cycles, phase_s = (2, 0.5) if quick else (6, 1.0)
    rounds, counters = probe_fault_rounds(PHASES, TOPIC, cycles, phase_s)
    rows = []
    for phase in PHASES:
        rs = [r for r in rounds if r["label"] == phase]
        if not rs:
            report.note(f"no rounds were measured under {phase}")
            continue
        # A limited message costs the decision but no publish: the stage's own cost is
        # the hooked time less the bare publishes that still happen (as for drop).
        passed = publishes_per_message(counters.get(phase, {}))
        bare = statistics.median(r["bare_us"] for r in rs)
        added = statistics.median(r["hooked_us"] - passed * r["bare_us"] for r in rs)
        ratio = statistics.median((r["hooked_us"] - passed * r["bare_us"]) / r["bare_us"]
                                  for r in rs)
        rows.append([phase, len(rs), bare, added, ratio, passed])
        if phase != "none":
            report.target(f"{phase}: its cost per message / bare publish", ratio, 0.3, "x")
        report.data.setdefault("cost", {})[phase] = {"bare_us": bare, "added_us": added,
                                                     "ratio": ratio, "passed": passed}
    report.table("µs per message, String, no subscriber (medians over rounds; the stage's "
                 "cost = hooked - passed fraction * bare)",
                 ["phase", "rounds", "bare", "stage cost", "cost / bare", "passed"], rows)


def receive_times(out: Path) -> list[tuple[str, float]]:
    lines = [line.rsplit(" ", 1) for line in out.read_text().splitlines() if line.strip()]
    return [(data, int(ns) / 1e9) for data, ns in lines]


def stream(coord: Coordinator, tmp: Path, name: str, rate: float, seconds: float,
           prefix: str = "") -> tuple[Path, Path, Path]:
    """A paced, stamped source and a listener on /<name>: (listener file, start, done)."""
    out, start, done = tmp / f"{name}.txt", tmp / f"{name}.go", tmp / f"{name}.done"
    coord.spawn([PYTHON, example_node("listener.py"), "--out", str(out), "--topic",
                 f"/{name}", "--name", f"{name}_listener"], name=f"{name}-listener")
    argv = [PYTHON, bench_node("paced_source.py"), "--rate", str(rate), "--seconds",
            str(seconds), "--topic", f"/{name}", "--name", f"{name}_source", "--start-file",
            str(start), "--done-file", str(done)]
    if prefix:
        argv += ["--prefix", prefix]
    coord.spawn(argv, name=f"{name}-source")
    coord.wait_for([f"/{name}_listener"], 60)
    wait_for_agents(coord, [f"/{name}_source"], f"/{name}", 60)
    wait_until(lambda: len(coord.graph.subscriptions(f"/{name}")) >= 1, 30,
               f"discovery of /{name}")
    return out, start, done


def measure_rate(report: Report, quick: bool) -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name, Coordinator(in_process_agent=False) as coord:
        tmp = Path(tmp_name)
        for hz in (1.0, 10.0, 100.0, 1000.0):
            seconds = (4.0 if quick else 8.0) if hz == 1.0 else (2.0 if quick else 4.0)
            source = min(max(20 * hz, 100.0), 5000.0)
            name = f"rate{int(hz)}"
            out, start, done = stream(coord, tmp, name, source, seconds)
            with limit_rate(f"/{name}", hz) as handle:
                start.touch()
                wait_until(done.exists, seconds * 4 + 30, f"{name}'s talker to finish")
                counters = handle.read_counters()
                passed = counters.seen - counters.dropped
                wait_until(lambda out=out, passed=passed: out.exists() and len(
                    receive_times(out)) >= passed, 30, f"{passed} messages on /{name}")
            # Publish stamps: the limit decides at the publish, the listener's receive
            # times add the delivery's jitter (at a few passes over a short run, %s).
            times = [int(data.rsplit(":", 1)[1]) / 1e9 for data, _ in receive_times(out)]
            delivered = (len(times) - 1) / (times[-1] - times[0])
            published = int(done.read_text())
            error = abs(delivered - hz) / hz
            rows.append([f"{hz:g}", source, published, len(times), delivered, error * 100])
            report.target(f"limit_rate {hz:g} Hz: delivered rate error", error * 100, 2.0, "%")
            report.data.setdefault("rate", {})[f"{hz:g}"] = {
                "source_hz": source, "delivered_hz": delivered, "passed": len(times)}
    report.table("limit_rate: delivered rate (publish stamps of what was received)",
                 ["hz", "source Hz", "published", "passed", "delivered Hz", "error %"], rows)


def measure_bandwidth(report: Report, quick: bool) -> None:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    seconds = 3.0 if quick else 6.0
    prefix = "b" * 1000
    size = len(serialize_message(String(data=f"{prefix}:1000:{time.time_ns()}")))
    bytes_per_s = 100.0 * size
    with tempfile.TemporaryDirectory() as tmp_name, Coordinator(in_process_agent=False) as coord:
        out, start, done = stream(coord, Path(tmp_name), "bandwidth", 400.0, seconds,
                                  prefix=prefix)
        with limit_bandwidth("/bandwidth", bytes_per_s, queue=256) as handle:
            start.touch()
            wait_until(done.exists, seconds * 4 + 30, "the bandwidth talker to finish")
            counters = handle.read_counters()
            passed = counters.seen - counters.overflowed
            wait_until(lambda: out.exists() and len(receive_times(out)) >= passed, 60,
                       f"{passed} messages on /bandwidth")
        got = receive_times(out)
    sizes = [len(serialize_message(String(data=data))) for data, _ in got]
    measured = sum(sizes[:-1]) / (got[-1][1] - got[0][1])
    error = abs(measured - bytes_per_s) / bytes_per_s
    report.table("limit_bandwidth: delivered bytes per second (listener receive times)",
                 ["bytes_per_s", "message B", "passed", "overflowed", "delivered B/s",
                  "error %"],
                 [[bytes_per_s, size, len(got), handle.counters.overflowed, measured,
                   error * 100]])
    report.target("limit_bandwidth: delivered byte rate error", error * 100, 5.0, "%")
    report.data["bandwidth"] = {"bytes_per_s": bytes_per_s, "delivered": measured,
                                "passed": len(got), "overflowed": handle.counters.overflowed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--cost-only", action="store_true",
                        help="only the per-message cost (not the accuracy runs)")
    args = parser.parse_args()
    report = Report("limits", "12. limit_rate and limit_bandwidth", quick=args.quick)
    measure_cost(report, args.quick)
    if not args.cost_only:
        measure_rate(report, args.quick)
        measure_bandwidth(report, args.quick)
    report.save()


if __name__ == "__main__":
    main()
