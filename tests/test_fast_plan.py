"""The C plan of a publisher's common stages (``faultplane_agent.fast_plan``), in-process.

Each check runs the same fault on the same publisher sequence through the C plan and
through the Python ``PublisherPlan``, and compares what was published and counted.
(tests/system/test_fast_plan_parity.py compares both paths with real processes.)
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import weakref
from collections.abc import Callable
from typing import Any

import pytest

from faultplane_agent import fast_plan
from faultplane_agent.interceptors import reorder, stage_for
from faultplane_agent.protocol import FaultSpec
from faultplane_agent.registry import PublisherEntry
from faultplane_agent.topic_chain import InstalledFault, PublisherPlan, TopicChain, is_plan_of
from tests.helpers import reordered

# Only a forced Python path or a CPython without the GIL skips: a missing build fails.
pytestmark = pytest.mark.skipif(
    fast_plan.PATH != "c" and not fast_plan.DESCRIPTION.startswith("python (faultplane_agent"),
    reason=f"publisher plans run in Python here: {fast_plan.DESCRIPTION}")


def test_the_extension_is_built() -> None:
    assert fast_plan.PATH == "c", fast_plan.DESCRIPTION


class _Publisher:
    """Stands in for an rclpy publisher (only its weak reference is taken)."""


_PUBLISHER = _Publisher()


def _fault(kind: str, fault_id: str, **params: Any) -> InstalledFault:
    spec = FaultSpec(fault_id=fault_id, kind=kind, topic="/t", params=params)
    return InstalledFault(spec, state=stage_for(kind).build(spec, None))


def _chain(*faults: InstalledFault) -> TopicChain:
    chain = TopicChain("/t", "publisher", events=lambda event: None)
    chain.faults.extend(faults)
    chain.rebuild()
    return chain


def _entry(index: int = 0) -> PublisherEntry:
    return PublisherEntry(node="/n", topic="/t", type="std_msgs/msg/String", index=index,
                          ref=weakref.ref(_PUBLISHER))


def _python_plan(chain: TopicChain, entry: PublisherEntry) -> PublisherPlan:
    """The Python plan of ``chain`` (no stage here holds, no fault names nodes), its
    reorders' lines the Python ``HeldLine`` (not the C one every line is where it is
    built), so that what the C side holds is compared with Python."""
    for _, faults, _ in chain.stages:
        for fault in faults:
            if isinstance(fault.state, reorder.Reorderer):
                fault.state.new_line = reorder.HeldLine
    return PublisherPlan(chain, tuple((stage, faults, False) for stage, faults, _ in chain.stages))


def _run(plan: Any, entry: PublisherEntry, count: int) -> list[int]:
    out: list[int] = []
    for seq in range(1, count + 1):
        plan.on_publish(entry, seq, seq, out.append)
    return out


Make = Callable[[], list[InstalledFault]]

CASES: dict[str, Make] = {
    "drop": lambda: [_fault("drop", "a", rate=0.3, seed=7, salt=0)],
    "drop everything": lambda: [_fault("drop", "a", rate=1.0, seed=7, salt=0)],
    "drop nothing": lambda: [_fault("drop", "a", rate=0.0, seed=7, salt=0)],
    "two drops": lambda: [_fault("drop", "a", rate=0.2, seed=7, salt=0),
                          _fault("drop", "b", rate=0.4, seed=8, salt=1)],
    "burst": lambda: [_fault("drop", "a", rate=0.3, seed=3, salt=0, burst=4.0)],
    "long bursts": lambda: [_fault("drop", "a", rate=0.05, seed=3, salt=2, burst=50.0)],
    "duplicate": lambda: [_fault("duplicate", "a", rate=0.25, seed=5, salt=0)],
    "nested duplicates": lambda: [_fault("duplicate", "a", rate=0.5, seed=5, salt=0),
                                  _fault("duplicate", "b", rate=0.5, seed=6, salt=0)],
    "drop then duplicate": lambda: [_fault("drop", "a", rate=0.3, seed=1, salt=0),
                                    _fault("duplicate", "b", rate=0.3, seed=1, salt=0)],
    "reorder": lambda: [_fault("reorder", "a", rate=0.2, seed=3, salt=0, hold=2)],
    "reorder everything": lambda: [_fault("reorder", "a", rate=1.0, seed=3, salt=0, hold=1)],
    "two reorders": lambda: [_fault("reorder", "a", rate=0.2, seed=3, salt=0, hold=2),
                             _fault("reorder", "b", rate=0.1, seed=4, salt=0, hold=1)],
    "drop, duplicate, reorder": lambda: [
        _fault("drop", "a", rate=0.3, seed=1, salt=0, burst=2.0),
        _fault("duplicate", "b", rate=0.3, seed=1, salt=0),
        _fault("reorder", "c", rate=0.2, seed=1, salt=0, hold=3)],
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_c_plan_publishes_and_counts_as_the_python_plan(case: str) -> None:
    results = []
    for make_plan in (lambda c, e: c.plan_for(e), _python_plan):
        faults = CASES[case]()
        chain = _chain(*faults)
        entry = _entry()
        plan = make_plan(chain, entry)
        results.append((type(plan).__name__, _run(plan, entry, 5000),
                        [dict(f.counters) for f in faults]))
    (c_type, c_out, c_counts), (py_type, py_out, py_counts) = results
    assert (c_type, py_type) == ("Plan" if case != "two reorders" else "PublisherPlan",
                                 "PublisherPlan")
    assert c_out == py_out, f"{case}: the C plan published other messages"
    assert c_counts == py_counts, f"{case}: the C plan counted otherwise"


def test_a_burst_decided_out_of_order_is_the_python_choice() -> None:
    """A multi-threaded publisher's numbers reach the plan out of order: the cached state
    of the latest message must not leak into an earlier one's."""
    fault = _fault("drop", "a", rate=0.3, seed=9, salt=0, burst=6.0)
    chain = _chain(fault)
    entry = _entry()
    plan = chain.plan_for(entry)
    order = [s for block in range(0, 3000, 7) for s in reversed(range(block + 1, block + 8))]
    out: list[int] = []
    for seq in order:
        plan.on_publish(entry, seq, seq, out.append)
    expected = [s for s in order if not fault.state.chooses_published(entry.identity, s)]
    assert out == expected


def test_limit_rate_admits_one_per_period_and_counts_the_rest() -> None:
    fault = _fault("limit_rate", "r", hz=0.001)  # one message, then none for 1000 s
    chain = _chain(fault)
    entry = _entry()
    plan = chain.plan_for(entry)
    assert type(plan).__name__ == "Plan"
    assert _run(plan, entry, 100) == [1]
    assert (fault.counters["seen"], fault.counters["dropped"]) == (100, 99)
    # The bucket is the fault's: a plan rebuilt at another install keeps its due time.
    assert _run(chain.plan_for(entry), entry, 10) == []
    fast = _fault("limit_rate", "f", hz=1e12)
    chain = _chain(fast)
    assert _run(chain.plan_for(entry), entry, 100) == list(range(1, 101))
    assert (fast.counters["seen"], fast.counters["dropped"]) == (100, 0)


def test_a_removed_fault_is_neither_applied_nor_counted() -> None:
    fault = _fault("drop", "a", rate=1.0, seed=1, salt=0)
    chain = _chain(fault)
    entry = _entry()
    plan = chain.plan_for(entry)
    assert _run(plan, entry, 10) == []
    chain.mark_removed(fault)
    counted = dict(fault.counters)
    assert _run(plan, entry, 10) == list(range(1, 11))
    assert fault.counters == counted


def test_later_stages_run_in_python_behind_the_c_ones() -> None:
    drop = _fault("drop", "a", rate=0.5, seed=1, salt=0)
    rate = _fault("drop", "s", rate={"schedule": "steps", "points": [[0.0, 0.5]]}, seed=2,
                  salt=0)
    chain = _chain(drop, rate)
    entry = _entry()
    plan = chain.plan_for(entry)
    # Both are drop faults: a scheduled one has no form, so the whole drop stage stays in
    # Python (one stage is never split).
    assert isinstance(plan, PublisherPlan)
    dup = _fault("duplicate", "d", rate=0.5, seed=1, salt=0)
    corrupt_free = _chain(_fault("drop", "a", rate=0.5, seed=1, salt=0), dup)
    plan = corrupt_free.plan_for(entry)
    assert [s.kind for s, _, _ in plan.stages] == ["drop", "duplicate"] and plan.rest is None


def test_a_delay_after_the_c_stages_runs_in_python() -> None:
    """Delay holds on the chain's line (its stage holds): it, and what follows, is Python."""
    chain = _chain(_fault("drop", "a", rate=0.5, seed=1, salt=0),
                   _fault("reorder", "b", rate=0.5, seed=1, salt=0, hold=1),
                   _fault("delay", "c", ms=10.0, jitter_ms=0.0))
    plan = chain.plan_for(_entry())
    assert [s.kind for s, _, _ in plan.stages] == ["drop", "reorder"]
    assert plan.rest is not None


def test_a_plan_without_later_stages_queues_behind_a_draining_line() -> None:
    fault = _fault("drop", "a", rate=0.0, seed=1, salt=0)
    chain = _chain(fault)
    entry = _entry()
    plan = chain.plan_for(entry)
    behind: list[int] = []
    chain.line.draining = True
    try:
        original = chain.on_publish
        chain.on_publish = (  # type: ignore[method-assign]
            lambda e, s, m, p, stages=None: behind.append(m))
        out = _run(plan, entry, 3)
    finally:
        chain.line.draining = False
        chain.on_publish = original  # type: ignore[method-assign]
    assert (out, behind) == ([], [1, 2, 3])


def test_the_fault_table_knows_a_c_plan_as_the_chains() -> None:
    chain = _chain(_fault("drop", "a", rate=0.5, seed=1, salt=0))
    plan = chain.plan_for(_entry())
    assert is_plan_of(plan, chain)
    assert not is_plan_of(plan, _chain(_fault("drop", "b", rate=0.5, seed=1, salt=0)))


def test_counts_from_many_threads_through_one_c_plan_are_exact() -> None:
    fault = _fault("duplicate", "a", rate=0.5, seed=4, salt=0)
    chain = _chain(fault)
    entries = [_entry(i) for i in range(4)]
    plans = [chain.plan_for(entry) for entry in entries]
    outs: list[list[int]] = [[] for _ in entries]

    def publish(i: int) -> None:
        for seq in range(1, 20_001):
            plans[i].on_publish(entries[i], seq, seq, outs[i].append)

    threads = [threading.Thread(target=publish, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    chosen = sum(fault.state.chooses_published(e.identity, s)
                 for e in entries for s in range(1, 20_001))
    assert fault.counters["seen"] == 80_000
    assert fault.counters["duplicated"] == chosen
    assert sum(map(len, outs)) == 80_000 + chosen


def test_the_python_path_is_forced_by_the_environment() -> None:
    code = ("from faultplane_agent import fast_plan; "
            "print(fast_plan.PATH, fast_plan.DESCRIPTION)")
    env = dict(os.environ, **{fast_plan.ENV_FASTPATH: "0"})
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=60, check=True).stdout
    assert out.startswith("python "), out


def test_without_the_extension_publishers_get_the_python_plan() -> None:
    """An install where the extension could not be built runs the same stages in Python."""
    code = textwrap.dedent("""
        import sys, weakref
        sys.modules["faultplane_agent._fastpath"] = None  # its import now fails
        from faultplane_agent import fast_plan
        from faultplane_agent.interceptors import reorder, stage_for
        from faultplane_agent.protocol import FaultSpec
        from faultplane_agent.registry import PublisherEntry
        from faultplane_agent.topic_chain import InstalledFault, PublisherPlan, TopicChain
        spec = FaultSpec(fault_id="a", kind="drop", topic="/t",
                         params={"rate": 0.5, "seed": 1, "salt": 0})
        chain = TopicChain("/t", "publisher", events=lambda event: None)
        chain.faults.append(InstalledFault(spec, state=stage_for("drop").build(spec, None)))
        chain.rebuild()
        entry = PublisherEntry(node="/n", topic="/t", type="std_msgs/msg/String", index=0,
                               ref=weakref.ref(chain))
        print(fast_plan.PATH, type(chain.plan_for(entry)) is PublisherPlan)
        print(fast_plan.DESCRIPTION)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.splitlines()
    assert out[0] == "python True", out
    assert "_fastpath not built" in out[1], out


# -- a reorder's held messages, held and released in C


def _reorder(rate: float = 0.3, hold: int = 2, fault_id: str = "r") -> InstalledFault:
    return _fault("reorder", fault_id, rate=rate, seed=11, salt=0, hold=hold)


def test_a_reorder_holds_and_releases_in_c_as_the_python_plan() -> None:
    """Every message goes out once, the chosen ones behind the ``hold`` next, and the
    Python stage is never called on the C path."""
    outs, counts = [], []
    for make_plan in (lambda c, e: c.plan_for(e), _python_plan):
        fault = _reorder()
        chain = _chain(fault)
        entry = _entry()
        plan = make_plan(chain, entry)
        if type(plan).__name__ == "Plan":
            stage = type(stage_for("reorder"))
            original = stage.on_publish
            stage.on_publish = None  # type: ignore[assignment,method-assign]
            try:
                outs.append(_run(plan, entry, 3000))
            finally:
                stage.on_publish = original  # type: ignore[method-assign]
        else:
            outs.append(_run(plan, entry, 3000))
        counts.append((dict(fault.counters), fault.state.held_count))
    assert outs[0] == outs[1]
    assert counts[0] == counts[1]
    assert counts[0][0]["reordered"] > 800 and outs[0] != sorted(outs[0])
    choice = _reorder().state.choice
    model = reordered(lambda n: choice.chooses_published(_entry().identity, n),
                      range(1, 3001), 2)
    assert outs[0] == model[:len(outs[0])] and len(outs[0]) + counts[0][1] == 3000


class _Mutable:
    """A message object its publisher changes after publishing it (deep-copied)."""

    def __init__(self, value: int) -> None:
        self.value = value


def test_a_message_held_in_c_is_a_snapshot_of_the_published_object() -> None:
    """The publisher reuses one object: what is released is each message as published."""
    values = []
    for make_plan in (lambda c, e: c.plan_for(e), _python_plan):
        chain = _chain(_reorder(rate=0.3, hold=2))
        entry = _entry()
        plan = make_plan(chain, entry)
        out: list[int] = []
        message = _Mutable(0)

        def publish(msg: _Mutable, out: list[int] = out) -> None:
            out.append(msg.value)

        for seq in range(1, 501):
            message.value = seq
            plan.on_publish(entry, seq, message, publish)
        values.append(out)
    assert values[0] == values[1]
    assert sorted(values[0]) == sorted(set(values[0])), "a held message changed after"


def test_the_removal_drains_what_the_c_plan_holds_in_order_once() -> None:
    fault = _reorder(rate=0.8, hold=5)
    chain = _chain(fault)
    entry = _entry()
    plan = chain.plan_for(entry)
    out: list[int] = []
    for seq in range(1, 201):
        plan.on_publish(entry, seq, seq, out.append)
    held = fault.state.held_count
    assert held > 0
    chain.mark_removed(fault)
    counted = dict(fault.counters)
    drained = stage_for("reorder").removed(chain, fault, [])
    assert drained == held and fault.counters["drained"] == held
    assert sorted(out) == list(range(1, 201)), "a held message lost or sent twice"
    for seq in range(201, 211):  # after the removal: straight through, not counted
        plan.on_publish(entry, seq, seq, out.append)
    assert out[-10:] == list(range(201, 211))
    assert {k: v for k, v in fault.counters.items() if k != "drained"} == \
        {k: v for k, v in counted.items() if k != "drained"}


def test_held_messages_survive_a_rebuild_from_the_c_plan_to_the_python_one() -> None:
    """A second reorder makes the plan Python: what the C plan held is released there."""
    first = _reorder(rate=0.5, hold=3)
    chain = _chain(first)
    entry = _entry()
    out: list[int] = []
    plan = chain.plan_for(entry)
    for seq in range(1, 101):
        plan.on_publish(entry, seq, seq, out.append)
    assert type(plan).__name__ == "Plan" and first.state.held_count > 0
    chain.faults.append(_reorder(rate=0.0, hold=1, fault_id="second"))
    chain.rebuild()
    plan = chain.plan_for(entry)
    assert isinstance(plan, PublisherPlan)
    for seq in range(101, 201):
        plan.on_publish(entry, seq, seq, out.append)
    assert first.state.held_count == 0
    assert sorted(out) == list(range(1, 201))


def test_a_reorder_in_c_releases_through_a_delay_after_it() -> None:
    reorder = _reorder(rate=0.5, hold=1)
    delay = _fault("delay", "d", ms=60_000.0, jitter_ms=0.0)
    chain = _chain(reorder, delay)
    entry = _entry()
    plan = chain.plan_for(entry)
    assert plan.rest is not None
    out: list[int] = []
    for seq in range(1, 101):
        plan.on_publish(entry, seq, seq, out.append)
    released = 100 - reorder.state.held_count
    assert out == [] and delay.counters["delayed"] == released, \
        "a message the reorder passed or released skipped the delay"
    assert chain.line.flush() == released
    assert len(out) == len(set(out)) == released


def test_many_threads_through_one_c_reorder_send_every_message_once() -> None:
    fault = _reorder(rate=0.3, hold=2)
    chain = _chain(fault)
    entries = [_entry(i) for i in range(4)]
    plans = [chain.plan_for(entry) for entry in entries]
    out: list[tuple[int, int]] = []

    def publish(i: int) -> None:
        for seq in range(1, 10_001):
            plans[i].on_publish(entries[i], seq, (i, seq), out.append)

    threads = [threading.Thread(target=publish, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    chain.mark_removed(fault)
    stage_for("reorder").removed(chain, fault, [])
    chosen = sum(fault.state.choice.chooses_published(e.identity, s)
                 for e in entries for s in range(1, 10_001))
    assert fault.counters["seen"] == 40_000 and fault.counters["reordered"] == chosen
    assert sorted(out) == sorted((i, s) for i in range(4) for s in range(1, 10_001))


# -- limit_bandwidth: the size and the link's reservation in C


def _bandwidth(bytes_per_s: float, queue: int = 8) -> InstalledFault:
    return _fault("limit_bandwidth", "b", bytes_per_s=bytes_per_s, queue=queue)


def _messages() -> list[Any]:
    from geometry_msgs.msg import Vector3
    from std_msgs.msg import Bool, Header, Int32, MultiArrayDimension, String

    return [String(data="hello"), String(data="héllo wörld ✓"), String(data=""),
            Int32(data=7), Vector3(x=1.0), Header(frame_id="map"), b"\x00\x01raw",
            Bool(data=True), MultiArrayDimension(label="x", size=3, stride=3)]


@pytest.mark.parametrize("index", range(9))
def test_the_c_size_of_a_message_is_cdr_size(index: int) -> None:
    """A rate of 1e-6 B/s makes the link busy for size * 1e6 s: the size C reserved."""
    import time

    from faultplane_agent.interceptors.limit_bandwidth import serialized_size

    msg = _messages()[index]
    fault = _bandwidth(1e-6)
    chain = _chain(fault)
    entry = _entry()
    plan = chain.plan_for(entry)
    assert type(plan).__name__ == "Plan"
    out: list[Any] = []
    plan.on_publish(entry, 1, msg, out.append)
    link = fault.state.link(entry.identity)
    reserved = (link.free_at - time.monotonic()) * 1e-6
    assert out == [msg] and round(reserved) == serialized_size(msg), type(msg).__name__


def test_limit_bandwidth_in_c_passes_queues_and_overflows_as_the_python_plan() -> None:
    """1 B/s: the first message goes, ``queue`` wait on the link, the rest overflow; the
    removal releases the waiting ones in order."""
    from std_msgs.msg import String

    results = []
    for make_plan in (lambda c, e: c.plan_for(e), _python_plan):
        fault = _bandwidth(1.0, queue=5)
        chain = _chain(fault)
        entry = _entry()
        plan = make_plan(chain, entry)
        out: list[str] = []
        message = String()
        for seq in range(1, 21):
            message.data = f"m{seq}"  # one object, reused: the held ones are snapshots
            plan.on_publish(entry, seq, message, lambda m, out=out: out.append(m.data))
        chain.mark_removed(fault)
        drained = stage_for("limit_bandwidth").removed(chain, fault, [])
        results.append((type(plan).__name__, out, dict(fault.counters), drained))
    (c_type, c_out, c_counts, c_drained), (_, py_out, py_counts, py_drained) = results
    assert c_type == "Plan"
    assert c_out == py_out == [f"m{s}" for s in range(1, 7)]
    assert c_counts == py_counts and (c_drained, py_drained) == (5, 5)
    assert (c_counts["seen"], c_counts["delayed"], c_counts["overflowed"]) == (20, 5, 14)


def test_a_scheduled_bandwidth_stays_in_python() -> None:
    fault = _fault("limit_bandwidth", "b", queue=4,
                   bytes_per_s={"schedule": "steps", "points": [[0.0, 1e9]]})
    assert isinstance(_chain(fault).plan_for(_entry()), PublisherPlan)


def test_a_bandwidth_with_a_delay_after_it_stays_in_python_behind_the_c_stages() -> None:
    chain = _chain(_fault("drop", "a", rate=0.5, seed=1, salt=0), _bandwidth(1e9),
                   _fault("delay", "d", ms=10.0, jitter_ms=0.0))
    plan = chain.plan_for(_entry())
    assert [s.kind for s, _, _ in plan.stages] == ["drop"] and plan.rest is not None


def test_an_extension_older_than_its_source_falls_back_to_python(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A stale editable build (no HeldQueue, no reserve) is the Python path, with the
    reason, not an AttributeError in every importing process."""
    import sys
    import types

    import faultplane_agent
    from faultplane_agent import fast_plan

    stale = types.ModuleType("faultplane_agent._fastpath")
    stale.Plan = object  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "faultplane_agent._fastpath", stale)
    monkeypatch.setattr(faultplane_agent, "_fastpath", stale, raising=False)
    monkeypatch.delenv("FAULTPLANE_FASTPATH", raising=False)
    module, description = fast_plan._load()
    assert module is None
    assert "missing HeldQueue, reserve" in description
