"""The per-message hot path, taken apart: what each step of a faulted publish costs.

In one process with an in-process agent (a Coordinator's), a std_msgs/String publisher
without subscribers is faulted with each kind in turn. For each, the whole
``on_publish`` of the publisher's plan (its view of the topic's chain, what its hook
calls: in C where ``faultplane_agent.fast_plan`` made it so, ``FAULTPLANE_FASTPATH=0``
for the Python one) is timed with a publish that does nothing (the chain's own cost, without rcl's),
and so are its parts, each alone (``timeit``, best of 5 runs).
Then a pyinstrument profile of a publish loop under each fault goes to
``bench/results/hot_path_<fault>.txt`` (the call tree, for docs/performance.md; skipped
when pyinstrument is not installed).

This reads agent internals on purpose (the chain, the fault table, the delay line): it
describes how the code spends its time, not an API.
"""

from __future__ import annotations

import argparse
import time
import timeit
from collections.abc import Callable
from typing import Any

from report import RESULTS_DIR, Report

import faultplane_agent
from faultplane import (
    Coordinator,
    corrupt_topic,
    delay_messages,
    drop_messages,
    duplicate_messages,
    reorder_messages,
)

TOPIC = "/hot"


def best_us(fn: Callable[[], Any], number: int, pause_s: float = 0.0) -> float:
    """µs per call: the best of 5 timeit runs (noise on a shared machine only adds).

    With ``pause_s``, the runs are split in chunks of 200 calls with a pause between
    (a delay line must get to release what was held, or it overflows).
    """
    if not pause_s:
        return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6
    best = float("inf")
    for _ in range(5):
        total = 0.0
        for _ in range(max(1, number // 200)):
            total += timeit.timeit(fn, number=200)
            time.sleep(pause_s)
        best = min(best, total / (max(1, number // 200) * 200))
    return best * 1e6


def _identity(msg: Any) -> Any:
    return msg


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    number = 5_000 if args.quick else 20_000
    profile_s = 1.0 if args.quick else 3.0
    report = Report("hot_path", "Hot path per message (profile)", quick=args.quick)
    import rclpy
    from rclpy.node import Node
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    rows: list[list[Any]] = []
    with Coordinator() as coord:
        rclpy.init()
        try:
            node = Node("hot_path")
            pub = node.create_publisher(String, TOPIC, 10)
            agent = faultplane_agent.current()
            assert agent is not None
            agent.synced.wait(10)
            entry = agent.registry.publisher_entry(pub)
            assert entry is not None
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not any(
                    p["topic"] == TOPIC for a in coord.agents() for p in a.publishers):
                time.sleep(0.02)
            msg = String(data="faultplane benchmark message")
            bare = type(pub).publish.__get__(pub)

            def nothing(_m: Any) -> None:
                return None

            rows.append(["bare publish (rclpy, no subscriber)", best_us(lambda: bare(msg),
                                                                         number)])
            rows.append(["hooked publish, no fault", best_us(lambda: pub.publish(msg), number)])
            rows.append(["  of which entry.next_seq()", best_us(entry.next_seq, number)])
            blocks = {
                "drop 0.5": lambda: drop_messages(TOPIC, 0.5, seed=1),
                "drop 0.5 burst 4": lambda: drop_messages(TOPIC, 0.5, seed=1, burst=4.0),
                "duplicate 0.1": lambda: duplicate_messages(TOPIC, 0.1, seed=1),
                "reorder 0.1": lambda: reorder_messages(TOPIC, 0.1, seed=1),
                "corrupt (identity mutator)": lambda: corrupt_topic(TOPIC, _identity),
                "delay 0 ms": lambda: delay_messages(TOPIC, 0),
            }
            for label, make in blocks.items():
                with make():
                    chain = agent.faults._chains[(TOPIC, "publisher")]
                    fault = chain.faults[0]
                    seq = iter(range(10**9))

                    plan = entry.interceptor  # the publisher's plan (C or Python)

                    def whole(plan: Any = plan, seq: Any = seq) -> None:
                        plan.on_publish(entry, next(seq), msg, nothing)

                    pause = 0.01 if "delay" in label else 0.0
                    rows.append([f"{label}: the plan's on_publish, no-op publish",
                                 best_us(whole, number, pause)])
                    rows.append([f"  {label}: hooked publish, real", best_us(
                        lambda: pub.publish(msg), number, pause)])
                    rows.append(["  count (no lock under the GIL)",
                                 best_us(lambda f=fault, c=chain: c.count(f, "seen"), number)])
                    rows.append(["  applies_to(node)", best_us(
                        lambda f=fault: f.applies_to(entry.node), number)])
                    if fault.spec.kind in ("drop", "duplicate"):
                        rows.append(["  entry.identity (an attribute)",
                                     best_us(lambda: entry.identity, number)])
                        ident = entry.identity
                        rows.append(["  SeededChoice.chooses_published", best_us(
                            lambda f=fault, i=ident: f.state.chooses_published(i, 12345), number)])
                    if fault.spec.kind == "corrupt":
                        rows.append(["  Corruptor.apply (type check)", best_us(
                            lambda f=fault: f.state.apply(msg), number)])
                    if "delay" in label:
                        rows.append(["  serialize_message(String)", best_us(
                            lambda: serialize_message(msg), number)])
                    try:
                        from pyinstrument import Profiler
                    except ImportError:  # optional: the call trees need pyinstrument
                        continue
                    profiler = Profiler(interval=0.0001)
                    profiler.start()
                    end = time.monotonic() + profile_s
                    while time.monotonic() < end:
                        for _ in range(200):
                            pub.publish(msg)
                        if "delay" in label:
                            time.sleep(0.002)  # let the scheduler release them
                    profiler.stop()
                    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
                    name = "_".join(label.split(" ")[:1] + label.split(" ")[2:3])
                    path = RESULTS_DIR / f"hot_path_{name}.txt"
                    path.write_text(profiler.output_text(unicode=True, color=False))
                    report.plots.append(str(path))
            node.destroy_node()
        finally:
            rclpy.try_shutdown()
    report.table("µs per call (best of 5 timeit runs); indented rows are parts, each timed alone",
                 ["step", "µs"], rows)
    report.data.update(rows=rows, number=number)
    report.save()


if __name__ == "__main__":
    main()
