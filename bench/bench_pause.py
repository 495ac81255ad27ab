"""12. pause_node: from the pause to silence at a subscriber, from the resume to its first message.

A talker with an agent (``examples/nodes/talker.py``, 200 Hz, each message stamped with
its publish time) and a listener without one (it records each message's receive time).
Each repetition enters ``pause_node("/talker")``, holds it ``HOLD_S`` (shorter than the
agent's 1 s lease), and exits.

- pause -> silence: the last message the listener received before the resume minus the
  call of ``__enter__``; also minus its return (what still arrived after the entry said
  the process was stopped: only what was in flight);
- the entry itself: ``__enter__``'s return minus its call (lookup, guardian, SIGSTOP,
  every thread stopped);
- resume -> first message: the first message received after the resume minus the call
  of ``__exit__`` (the SIGCONT is its first step); also the exit's own duration (SIGCONT
  plus the agent's resync).

The talker's own period (5 ms) bounds the resolution. No target: figures for the docs.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from graphs import PYTHON, example_node, wait_until
from report import Report

from faultplane import Coordinator, pause_node

HOLD_S = 0.3
RATE_HZ = 200


def receipts(path: Path) -> list[tuple[int, int]]:
    """(publish ns, receive ns) of every message the listener recorded."""
    out = []
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        data, _, received = line.partition(" ")
        _, _, published = data.partition(":")
        if published.isdigit() and received.strip().isdigit():
            out.append((int(published), int(received)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    reps = 5 if args.quick else 30
    report = Report("pause", "12. pause_node latency", quick=args.quick)
    samples: dict[str, list[float]] = {k: [] for k in (
        "silence_after_call_ms", "silence_after_entry_ms", "entry_ms",
        "first_after_resume_ms", "exit_ms")}
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        out = Path(tmp) / "listener.txt"
        coord.spawn([PYTHON, example_node("listener.py"), "--out", str(out)], agent=False)
        coord.spawn([PYTHON, example_node("talker.py"), "--rate", str(RATE_HZ), "--stamp",
                     "--wait-subscribers", "1"])
        coord.wait_for(["/talker"], 60)
        wait_until(lambda: len(receipts(out)) > 50, 60, "messages at the listener")
        for _ in range(reps):
            block = pause_node("/talker", coordinator=coord)
            called = time.time()
            block.__enter__()
            entered = time.time()
            time.sleep(HOLD_S)
            resuming = time.time()
            block.__exit__(None, None, None)
            exited = time.time()
            wait_until(lambda r=resuming: any(rx > r * 1e9 for _, rx in receipts(out)), 10,
                       "a message after the resume")
            got = receipts(out)
            last = max(rx for _, rx in got if rx < resuming * 1e9) / 1e9
            first = min(rx for _, rx in got if rx > resuming * 1e9) / 1e9
            samples["silence_after_call_ms"].append((last - called) * 1000)
            samples["silence_after_entry_ms"].append((last - entered) * 1000)
            samples["entry_ms"].append((entered - called) * 1000)
            samples["first_after_resume_ms"].append((first - resuming) * 1000)
            samples["exit_ms"].append((exited - resuming) * 1000)
            time.sleep(0.2)  # let the talker's timer settle after the resume
    labels = {
        "silence_after_call_ms": "pause -> last message received (from the call)",
        "silence_after_entry_ms": "entry returned -> last message received",
        "entry_ms": "pause_node entry (lookup, SIGSTOP, every thread stopped)",
        "first_after_resume_ms": "resume (exit called) -> first message received",
        "exit_ms": "pause_node exit (SIGCONT, resync)",
    }
    report.distribution_table(f"ms, {reps} pauses of {HOLD_S:g} s, talker at {RATE_HZ} Hz",
                              labels, samples)
    report.note("negative 'entry returned -> last message' values: the last message "
                "arrived before the entry returned (nothing was in flight)")
    report.data.update(samples=samples, reps=reps)
    report.save()


if __name__ == "__main__":
    main()
