"""The faults of a run's status (``Coordinator.status``, ``faultplane status``).

Each fault is shown with the parameters the user gave (``FaultSpec.public_params``: no
internal salt) and counters read from every agent when the status is asked for: the
counters in an agent's last state message are as old as that message.
"""

from __future__ import annotations

from typing import Any

from faultplane_agent import protocol

from .control import AgentInfo, ControlPlane
from .faults.counters import FaultCounters

# Bound of the counter read: a status must answer within the CLI's default 5 s.
COUNTERS_TIMEOUT_S = 2.0


def read_counters(control: ControlPlane, agents: list[AgentInfo],
                  active: list[protocol.FaultSpec]) -> dict[str, dict[str, Any]]:
    """Every answering agent's counters ack (``{agent_id: ack}``); none asked if no fault."""
    if not active and not any(a.faults for a in agents):
        return {}
    result = control.command(protocol.CMD_COUNTERS, {}, {a.agent_id for a in agents},
                             COUNTERS_TIMEOUT_S)
    return result.acks


def active_fault(spec: protocol.FaultSpec, acks: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """An active fault: its spec with public parameters and counters summed over agents."""
    return dict(spec.to_wire(), params=spec.public_params(),
                counters=FaultCounters.from_acks(spec.fault_id, acks).total)


def installed_fault(entry: dict[str, Any], ack: dict[str, Any] | None) -> dict[str, Any]:
    """A fault as one agent reported it installed, with that agent's live counters.

    ``counters`` is None if the agent did not answer the counter read in time.
    """
    spec = protocol.FaultSpec.from_wire(entry)
    live = (ack or {}).get("counters", {}).get(spec.fault_id)
    return dict(entry, params=spec.public_params(),
                counters=dict(live) if isinstance(live, dict) else None)
