"""A fault's counters as the coordinator reports them: summed over agents, per process."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from faultplane_agent.rules import COUNTER_NAMES


@dataclass
class FaultCounters:
    """Counters of one fault: ``total`` over all agents, and per process (by pid).

    ``drained`` counts the messages a delay still held at exit (released paced);
    ``drain_s`` is the longest such drain of one process (0 while the block is open).
    """

    total: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTER_NAMES, 0))
    per_process: dict[int, dict[str, int]] = field(default_factory=dict)
    drain_s: float = 0.0

    def __getattr__(self, name: str) -> int:
        if name in COUNTER_NAMES:
            return self.total.get(name, 0)
        raise AttributeError(name)

    @classmethod
    def from_acks(cls, fault_id: str, acks: dict[str, dict[str, Any]]) -> FaultCounters:
        out = cls()
        for ack in acks.values():
            out.drain_s = max(out.drain_s, float(ack.get("drain_s", 0.0)))
            counters = ack.get("counters", {})
            if fault_id in counters and isinstance(counters[fault_id], dict):
                counters = counters[fault_id]
            if not isinstance(counters, dict) or not counters:
                continue
            pid = int(ack.get("pid", 0))
            row = out.per_process.setdefault(pid, dict.fromkeys(COUNTER_NAMES, 0))
            # The usual ack counted nothing: adding its zeros one by one was a tenth of
            # a removal's coordinator CPU at 16 agents.
            if not any(counters.values()):
                continue
            total = out.total
            for name, value in counters.items():
                if value and name in row:  # a counter this version does not know is left out
                    row[name] += int(value)
                    total[name] += int(value)
        return out
