"""The agent's fault table and topic chain without processes: the rulebook on install,
stages looked up by kind, counters."""

from __future__ import annotations

import weakref
from typing import Any

import pytest

from faultplane_agent.fault_table import FaultTable
from faultplane_agent.interceptors import stage_for
from faultplane_agent.protocol import FaultSpec
from faultplane_agent.registry import PublisherEntry, Registry
from faultplane_agent.rules import FaultLimitError, MutatorError
from faultplane_agent.topic_chain import InstalledFault, TopicChain


def _table() -> FaultTable:
    return FaultTable(Registry(), events=lambda event: None)


def _drop(fault_id: str, rate: float = 1.0) -> FaultSpec:
    return FaultSpec(fault_id=fault_id, kind="drop", topic="/t",
                     params={"rate": rate, "seed": 1, "salt": int(fault_id[1:] or 0)})


def test_an_install_the_rulebook_refuses_leaves_nothing_installed() -> None:
    table = _table()
    with pytest.raises(ValueError, match="rate must be within"):
        table.install(_drop("d0", rate=2.0))
    with pytest.raises(ValueError, match="unknown fault kind 'pause'"):
        table.install(FaultSpec(fault_id="p", kind="pause", topic="/t"))
    with pytest.raises(MutatorError, match="no mutator"):  # refused by the kind's stage
        table.install(FaultSpec(fault_id="c", kind="corrupt", topic="/t",
                                params={"mutator": "m", "on_error": "drop"}))
    assert table.active_ids() == []
    for n in range(8):
        assert table.install(_drop(f"d{n}"))["status"] == "installed"
    with pytest.raises(FaultLimitError, match="at most 8"):
        table.install(_drop("d8"))
    assert len(table.active_ids()) == 8
    assert table.clear() == 8 and table.active_ids() == []


class _Publisher:
    """Stands in for an rclpy publisher (only its weak reference is taken)."""


def test_a_chain_runs_the_registered_stage_of_each_fault() -> None:
    publisher = _Publisher()
    entry = PublisherEntry(node="/n", topic="/t", type="std_msgs/msg/String", index=0,
                           ref=weakref.ref(publisher))
    chain = TopicChain("/t", "publisher", events=lambda event: None)
    sent: list[Any] = []
    everything, nothing = _drop("d0", rate=1.0), _drop("d1", rate=0.0)
    for spec in (everything, nothing):
        chain.faults.append(InstalledFault(spec, state=stage_for("drop").build(spec, None)))
    chain.rebuild()
    assert [stage.kind for stage, _, _ in chain.stages] == ["drop"]
    for seq in range(1, 11):
        chain.on_publish(entry, seq, f"m{seq}", sent.append)
    assert sent == []
    counters = {f.spec.fault_id: f.counters for f in chain.faults}
    assert counters["d0"]["dropped"] == 10
    chain.faults = [f for f in chain.faults if f.spec.fault_id == "d1"]
    chain.rebuild()
    for seq in range(11, 21):
        chain.on_publish(entry, seq, f"m{seq}", sent.append)
    assert sent == [f"m{seq}" for seq in range(11, 21)]
    # The first drop took the first ten before the second saw them.
    assert chain.faults[0].counters["seen"] == 10 and chain.faults[0].counters["dropped"] == 0
