"""5. Time to effect: from the barrier's return to the subscribers seeing the degraded stream.

A talker with an agent publishes stamped, numbered std_msgs/String at 1 kHz to two
listeners in two other processes. This process opens ``drop_messages(rate=1.0)`` and
closes it again, many times. From the listeners' records (publish stamp and receive
time of every message) and the barrier's timestamps:

- violations: messages published after the entry barrier returned (and before exit
  began) that a listener received. Target: none.
- last unfaulted message: its publish stamp relative to the barrier's call and return
  (where in the barrier the fault took effect), and its receive time relative to the
  return (how long the old stream still arrives: in-flight messages).
- on exit, the first message through again, relative to the exit call and return.

Timestamps are CLOCK_REALTIME (``time.time_ns``) in every process of this machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from graphs import PYTHON, example_node, wait_until
from report import Report, summarize

from faultplane import Coordinator, drop_messages

TOPIC = "/tte"
RATE_HZ = 1000.0


@dataclass
class Rep:
    enter_ns: int
    entered_ns: int
    exit_ns: int
    exited_ns: int


def read(path: Path) -> list[tuple[int, int, int]]:
    """(seq, publish ns, receive ns) of every message a listener recorded."""
    out = []
    for line in path.read_text().splitlines():
        parts = line.split(" ")
        if len(parts) != 2:
            continue
        seq, stamp = parts[0].split(":")
        out.append((int(seq), int(stamp), int(parts[1])))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    reps_wanted, hold_s = (10, 0.15) if args.quick else (40, 0.2)
    report = Report("time_to_effect", "5. Time to effect", quick=args.quick)
    reps: list[Rep] = []
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        outs = [Path(tmp) / f"listener{i}.txt" for i in range(2)]
        for i, out in enumerate(outs):
            coord.spawn([PYTHON, example_node("listener.py"), "--out", str(out), "--topic",
                         TOPIC, "--name", f"tte_listener{i}"], name=f"listener{i}", agent=False)
        coord.spawn([PYTHON, example_node("talker.py"), "--rate", str(RATE_HZ), "--topic",
                     TOPIC, "--name", "tte_talker", "--stamp", "--wait-subscribers", "2"],
                    name="talker")
        coord.wait_for(["/tte_talker"], 60)
        coord.wait_for_graph(["/tte_listener0", "/tte_listener1"], 60)
        wait_until(lambda: all(len(read(o)) > 200 for o in outs), 60, "the stream to flow")
        wait_until(lambda: any(p["topic"] == TOPIC for a in coord.agents()
                               for p in a.publishers), 30, "the talker's publisher")
        for _ in range(reps_wanted):
            time.sleep(hold_s)
            block = drop_messages(TOPIC, 1.0, coordinator=coord)
            enter_ns = time.time_ns()
            handle = block.__enter__()
            entered_ns = time.time_ns()
            if handle.placement != "publisher":
                raise RuntimeError(f"the drop sits at the {handle.placement}s")
            time.sleep(hold_s)
            exit_ns = time.time_ns()
            block.__exit__(None, None, None)
            exited_ns = time.time_ns()
            reps.append(Rep(enter_ns, entered_ns, exit_ns, exited_ns))
        time.sleep(0.3)
        records = [read(o) for o in outs]

    violations = 0
    last_pub_vs_return, last_pub_vs_call, last_recv_vs_return = [], [], []
    first_pub_vs_exit_call, first_pub_vs_exit_return, first_recv_vs_exit_return = [], [], []
    gaps = []
    for rec in records:
        for rep in reps:
            window = [m for m in rec if rep.enter_ns - 50_000_000 <= m[1] < rep.exited_ns
                      + 50_000_000]
            bad = [m for m in window if rep.entered_ns <= m[1] < rep.exit_ns]
            violations += len(bad)
            before = [m for m in window if m[1] < rep.exit_ns]
            after = [m for m in window if m[1] >= rep.exit_ns]
            if before:
                last = max(before, key=lambda m: m[1])
                last_pub_vs_return.append((last[1] - rep.entered_ns) / 1e6)
                last_pub_vs_call.append((last[1] - rep.enter_ns) / 1e6)
                last_recv_vs_return.append((last[2] - rep.entered_ns) / 1e6)
            if after:
                first = min(after, key=lambda m: m[1])
                first_pub_vs_exit_call.append((first[1] - rep.exit_ns) / 1e6)
                first_pub_vs_exit_return.append((first[1] - rep.exited_ns) / 1e6)
                first_recv_vs_exit_return.append((first[2] - rep.exited_ns) / 1e6)
                if before:
                    gaps.append(first[0] - last[0] - 1)
    entry_ms = [(r.entered_ns - r.enter_ns) / 1e6 for r in reps]
    exit_ms = [(r.exited_ns - r.exit_ns) / 1e6 for r in reps]
    rows = []
    for label, values in (
            ("entry barrier (call -> return)", entry_ms),
            ("last unfaulted publish - entry call", last_pub_vs_call),
            ("last unfaulted publish - entry return (must be < 0)", last_pub_vs_return),
            ("last unfaulted receive - entry return", last_recv_vs_return),
            ("exit barrier (call -> return)", exit_ms),
            ("first publish through - exit call", first_pub_vs_exit_call),
            ("first publish through - exit return", first_pub_vs_exit_return),
            ("first receive through - exit return", first_recv_vs_exit_return)):
        s = summarize(values)
        rows.append([label, s["n"], s["min"], s["p50"], s["p99"], s["max"]])
    report.table(f"ms, {len(reps)} blocks x 2 listeners, talker at {RATE_HZ:g} Hz "
                 "(negative: before the reference)",
                 ["interval", "n", "min", "p50", "p99", "max"], rows)
    report.note(f"messages published inside a block and received anyway: {violations}; "
                f"messages dropped per block: median {summarize(gaps)['p50']:.0f}")
    report.data.update(violations=violations, entry_ms=entry_ms, exit_ms=exit_ms,
                       last_pub_vs_return_ms=last_pub_vs_return,
                       last_recv_vs_return_ms=last_recv_vs_return,
                       first_pub_vs_exit_return_ms=first_pub_vs_exit_return,
                       first_recv_vs_exit_return_ms=first_recv_vs_exit_return,
                       reps=len(reps), rate_hz=RATE_HZ)
    report.target("unfaulted messages published after the barrier returned", violations, 0,
                  "msgs")
    report.target("latest unfaulted publish relative to the barrier's return",
                  max(last_pub_vs_return, default=float("nan")), 0.0, "ms")
    report.histogram({"last unfaulted receive - entry return": last_recv_vs_return,
                      "last unfaulted publish - entry return": last_pub_vs_return},
                     xlabel="ms relative to the entry barrier's return", log_y=False,
                     title="Where the drop takes effect", bins=40)
    report.save()


if __name__ == "__main__":
    main()
