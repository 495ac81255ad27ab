"""19. partition: its barriers, and what it costs the edges it leaves alone.

A C talker (``native/nodes/talker.c``) publishes at 500 Hz to two C listeners on
rmw_faultplane: ``/la`` on the talker's side, ``/lb`` on the other. Repeatedly, a
``partition(["/ta", "/la"], ["/lb"], direction="a_to_b")`` block is entered, held
``hold_s`` and left, with as long a pause between blocks. Measured:

- the entry and exit barriers (call to return), over the four agents;
- the same-side edge's rate inside the blocks against outside them (``/la`` takes every
  message through the partition's check, a cached GID: the check's cost shows here as
  a lower rate, if any);
- messages across the cut inside the blocks (``/lb``, after the entry returned; 0 is the
  only right answer) and the ``cut`` counter.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from graphs import wait_until
from report import Report

from faultplane import Coordinator, partition
from faultplane_agent import native

C_NODES = Path(__file__).resolve().parent.parent / "native" / "nodes"


def c_node(name: str, build: Path) -> str:
    """The C test node ``name`` (native/nodes), compiled into ``build`` once."""
    output = build / name
    if not output.exists():
        native.compile_c_node(C_NODES / f"{name}.c", output, ("std_msgs",))
    return str(output)


def arrivals(path: Path) -> list[float]:
    """Arrival times (s) of what a C listener recorded."""
    if not path.exists():
        return []
    rows = [line.split(" ") for line in path.read_text().splitlines() if line.strip()]
    return [int(row[1]) / 1e9 for row in rows if len(row) == 2]


def within(times: list[float], spans: list[tuple[float, float]]) -> int:
    return sum(1 for t in times if any(a < t < b for a, b in spans))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    rounds, hold_s = (3, 0.5) if args.quick else (20, 1.0)
    report = Report("partition", "19. partition: barriers and the edges it leaves alone",
                    quick=args.quick)
    entries: list[float] = []
    exits: list[float] = []
    inside: list[tuple[float, float]] = []
    outside: list[tuple[float, float]] = []
    cut_total = 0
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        build = Path(tmp)
        same, other = build / "la.txt", build / "lb.txt"
        for name, out in (("la", same), ("lb", other)):
            coord.spawn([c_node("listener", build), name, "/bench_cut", str(out)], native=True)
        coord.spawn([c_node("talker", build), "ta", "/bench_cut", "0", "2"], native=True)
        coord.wait_for(["/ta", "/la", "/lb"], 60)
        wait_until(lambda: len(arrivals(other)) > 100, 60, "/lb hearing /ta")
        for i in range(rounds):
            before = time.time()
            time.sleep(hold_s)
            outside.append((before, time.time()))
            called = time.perf_counter()
            with partition(["/ta", "/la"], ["/lb"], direction="a_to_b") as cut:
                entries.append(time.perf_counter() - called)
                opened = time.time()
                time.sleep(hold_s)
                closing = time.time()
                called = time.perf_counter()
            exits.append(time.perf_counter() - called)
            inside.append((opened + 0.1, closing))
            cut_total += cut.counters.cut
            report.note(f"round {i + 1}/{rounds}")
        same_times, other_times = arrivals(same), arrivals(other)
    span = sum(b - a for a, b in inside)
    rate_in = within(same_times, inside) / span
    rate_out = within(same_times, outside) / sum(b - a for a, b in outside)
    crossed = within(other_times, inside)
    report.table(f"{rounds} partitions of {hold_s:g} s, a C talker at 500 Hz",
                 ["figure", "value"],
                 [["entry barrier, median (ms)", 1000 * statistics.median(entries)],
                  ["exit barrier, median (ms)", 1000 * statistics.median(exits)],
                  ["same-side rate inside / outside (Hz)", f"{rate_in:.0f} / {rate_out:.0f}"],
                  ["messages across the cut inside", crossed],
                  ["cut (counter, all blocks)", cut_total]])
    report.data.update(entries=entries, exits=exits, rate_in=rate_in, rate_out=rate_out,
                       crossed=crossed, cut=cut_total, load=os.getloadavg())
    report.target("messages across the cut inside the blocks", crossed, 0, "")
    report.target("same-side rate inside vs outside", 100 * (rate_out - rate_in) / rate_out,
                  1.0, "% lower")
    report.save()


if __name__ == "__main__":
    native.library_path()  # NativeLayerError (how to build it) before anything starts
    main()
