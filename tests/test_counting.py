"""The chain's counting without a lock (``TopicChain.count``): why it stays exact.

(And limit_rate's bucket, changed the same way: ``faultplane_agent.atomic``.)

Under CPython's GIL (3.11+) a thread switch happens only at a call or a backward jump,
so the counting bodies keep the ``removed`` check and the increments in one
straight-line run of bytecode without either; this checks the bytecode, and that counts
taken from many threads while the fault is removed are final at the removal.
"""

from __future__ import annotations

import dis
import threading
import weakref
from collections.abc import Callable
from typing import Any

from faultplane_agent import topic_chain
from faultplane_agent.interceptors import stage_for
from faultplane_agent.interceptors.limit_rate import RateBucket
from faultplane_agent.protocol import FaultSpec
from faultplane_agent.registry import PublisherEntry
from faultplane_agent.topic_chain import InstalledFault, TopicChain
from tests.helpers import wait_until

# Where CPython may switch threads (3.11 and 3.12 opcode names).
SWITCH_POINTS = ("CALL", "JUMP_BACKWARD")


def _drop_fault() -> InstalledFault:
    spec = FaultSpec(fault_id="d", kind="drop", topic="/t",
                     params={"rate": 0.5, "seed": 1, "salt": 0})
    return InstalledFault(spec, state=stage_for("drop").build(spec, None))


def _switch_points_after(body: Any, start: Callable[[dis.Instruction], bool],
                         end: Callable[[dis.Instruction], bool] = lambda i: False) -> list[str]:
    """The switch points in ``body`` from the first instruction ``start`` matches to the
    first ``end`` matches after it."""
    ops = list(dis.get_instructions(body))
    first = next(n for n, i in enumerate(ops) if start(i))
    run = []
    for instruction in ops[first:]:
        if end(instruction):
            break
        run.append(instruction.opname)
    return [op for op in run if op.startswith(SWITCH_POINTS)]


def test_the_unlocked_counts_have_no_switch_point_after_the_removed_check() -> None:
    assert topic_chain.COUNTS_UNDER_GIL, "this CPython should count without the lock"
    for body in (TopicChain._count_unlocked, TopicChain._count_choice_unlocked):
        found = _switch_points_after(
            body, lambda i: i.opname == "LOAD_ATTR" and i.argval == "removed")
        assert not found, (f"{body.__name__} may switch threads between its removed check "
                           f"and its increments: {found}")


def test_a_rate_bucket_reads_and_writes_a_due_time_without_a_switch_point() -> None:
    found = _switch_points_after(
        RateBucket.admits, lambda i: i.opname == "CONTAINS_OP",
        lambda i: i.opname == "LOAD_METHOD" and i.argval == "_acquire")
    assert not found, f"RateBucket.admits may switch threads inside its unlocked run: {found}"


class _Publisher:
    """Stands in for an rclpy publisher (only its weak reference is taken)."""


def test_counts_from_many_threads_are_exact_and_final_at_the_removal() -> None:
    chain = TopicChain("/t", "publisher", events=lambda event: None)
    fault = _drop_fault()
    chain.faults.append(fault)
    chain.rebuild()
    publisher = _Publisher()
    entries = [PublisherEntry(node="/n", topic="/t", type="std_msgs/msg/String", index=i,
                              ref=weakref.ref(publisher)) for i in range(4)]
    plans = [chain.plan_for(entry) for entry in entries]
    published: list[list[int]] = [[] for _ in entries]
    last_seq = [0] * len(entries)
    go, stop = threading.Event(), threading.Event()

    def publish_until_stopped(i: int) -> None:
        go.wait()
        seq = 0
        while not stop.is_set():
            seq += 1
            plans[i].on_publish(entries[i], seq, seq, published[i].append)
            last_seq[i] = seq

    threads = [threading.Thread(target=publish_until_stopped, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    go.set()
    wait_until(lambda: sum(map(len, published)) >= 20_000, 60,
               "20000 messages published by four threads", interval=0.001)
    chain.mark_removed(fault)
    at_removal = dict(fault.counters)
    stop.set()
    for thread in threads:
        thread.join(10)
    assert fault.counters == at_removal, "a count landed after the removal"
    # Every message the fault saw was dropped if chosen, every later one passed: the
    # chosen messages that were published are exactly those after the removal.
    chosen = [{seq for seq in range(1, last_seq[i] + 1)
               if fault.state.chooses_published(entries[i].identity, seq)}
              for i in range(len(entries))]
    chosen_published = sum(len(chosen[i] & set(out)) for i, out in enumerate(published))
    assert sum(map(len, chosen)) - chosen_published == at_removal["dropped"]
    processed = sum(last_seq)
    assert sum(map(len, published)) == processed - at_removal["dropped"]
    assert at_removal["seen"] >= 20_000
