"""FaultCounters.from_acks: the coordinator's sum of a fault's counters over the acks."""

from __future__ import annotations

from typing import Any

from faultplane import FaultCounters
from faultplane_agent.rules import COUNTER_NAMES


def removal_ack(pid: int, **counted: int) -> dict[str, Any]:
    """A removal's ack as an agent sends it: every counter, most of them 0."""
    return {"fault_id": "f1", "status": "removed", "pid": pid, "drain_s": 0.0,
            "counters": dict(dict.fromkeys(COUNTER_NAMES, 0), **counted)}


def test_sums_per_process_and_in_total() -> None:
    acks = {"a": removal_ack(11, seen=10, dropped=4), "b": removal_ack(12, seen=5, dropped=1),
            "c": removal_ack(13)}
    counters = FaultCounters.from_acks("f1", acks)
    assert counters.total["seen"] == 15 and counters.dropped == 5
    assert counters.per_process[11]["dropped"] == 4 and counters.per_process[12]["seen"] == 5
    # An agent that counted nothing is still a process of the fault, with zeros.
    assert counters.per_process[13] == dict.fromkeys(COUNTER_NAMES, 0)
    assert set(counters.total) == set(COUNTER_NAMES)


def test_counters_read_by_fault_id_and_unknown_names_left_out() -> None:
    # CMD_COUNTERS answers {fault id: counters}; a newer agent may count more names.
    acks = {"a": {"pid": 21, "counters": {"f1": {"seen": 3, "new_counter": 9},
                                          "f2": {"seen": 100}}},
            "b": {"pid": 22, "counters": {}, "drain_s": 0.25},
            "c": {"pid": 23, "counters": {"f1": {"seen": 0}}, "drain_s": 0.5}}
    counters = FaultCounters.from_acks("f1", acks)
    assert counters.seen == 3 and "new_counter" not in counters.total
    assert counters.per_process[21]["seen"] == 3 and 22 not in counters.per_process
    assert counters.per_process[23]["seen"] == 0
    assert counters.drain_s == 0.5
