"""17. faultplane.watch: what a watch costs the test process per message, and its queries.

A talker (``examples/nodes/talker.py``, std_msgs/String at ``RATE_HZ``) in its own process;
the test process holds a coordinator (with its in-process agent) and, in turn, no watch,
an unfaulted watch and a ``faulted=True`` one (the in-process agent's subscription
patches in its path) of the talker's topic. For each, over ``WINDOW_S`` seconds: the
test process's CPU time (user + system, every thread: the watch's spin thread, rclpy,
Zenoh) per message received; the per-message cost is the difference to no watch.

Then the queries over the history the last watch holds: ``rate``, ``gap_max``,
``all(predicate)``, ``first(predicate, timeout=0)`` of the last message (a full scan),
in ms per call for that many samples. No target: figures for the docs.
"""

from __future__ import annotations

import argparse
import resource
import time

from graphs import PYTHON, example_node, wait_until
from report import Report

from faultplane import Coordinator, watch

RATE_HZ = 1000


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    window = 3.0 if args.quick else 20.0
    report = Report("watch", "17. watch: cost per message", quick=args.quick)
    rows = []
    data: dict[str, dict[str, float]] = {}
    with Coordinator() as coord:
        coord.spawn([PYTHON, example_node("talker.py"), "--topic", "/bench_watch",
                     "--rate", str(RATE_HZ)])
        coord.wait_for(["/talker"], 60)
        idle_start = cpu_seconds()
        time.sleep(window)  # the baseline: the same process with no watch
        idle_cpu = (cpu_seconds() - idle_start) / window
        data["none"] = {"cpu_s_per_s": idle_cpu}
        rows.append(["no watch", 0, idle_cpu * 100, "-"])
        last = None
        for label, faulted in (("watch", False), ("watch, faulted=True", True)):
            with watch("/bench_watch", faulted=faulted) as watched:
                watched.first(timeout=30)
                count, cpu, start = watched.count, cpu_seconds(), time.monotonic()
                wait_until(lambda s=start: time.monotonic() - s >= window, window + 5,
                           "the window")
                received = watched.count - count
                elapsed = time.monotonic() - start
                used = (cpu_seconds() - cpu) / elapsed
                per_msg_us = (used - idle_cpu) * elapsed / max(received, 1) * 1e6
                data[label] = {"cpu_s_per_s": used, "messages": received,
                               "per_message_us": per_msg_us}
                rows.append([label, received / elapsed, used * 100, per_msg_us])
                last = watched
        assert last is not None
        samples = last.samples()
        start, end = samples[0].time, samples[-1].time
        final = samples[-1].message.data
        queries = {
            "rate(start, end)": lambda: last.rate(start, end),
            "gap_max(start, end)": lambda: last.gap_max(start, end),
            "all(predicate)": lambda: last.all(lambda m: m.data.endswith("7")),
            "first(predicate, timeout=0), the last message": lambda: last.first(
                lambda m: m.data == final, after=start, timeout=0),
        }
        query_rows = []
        for name, query in queries.items():
            began = time.perf_counter()
            reps = 5
            for _ in range(reps):
                query()
            ms = (time.perf_counter() - began) / reps * 1000
            data[name] = {"ms": ms, "samples": len(samples)}
            query_rows.append([name, len(samples), ms])
    report.table(f"test process CPU, talker at {RATE_HZ} Hz, {window:g} s windows",
                 ["watch", "msgs/s received", "CPU %", "µs CPU per message"], rows)
    report.table("queries over the history", ["query", "samples", "ms per call"], query_rows)
    report.note("per message: (CPU with the watch - CPU with none) / messages; it includes "
                "deserialising each message (a watch keeps them as messages)")
    report.data.update(results=data, rate_hz=RATE_HZ, window_s=window)
    report.save()


if __name__ == "__main__":
    main()
