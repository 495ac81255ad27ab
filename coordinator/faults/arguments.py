"""Argument checks shared by the fault context managers (clear errors, nothing installed)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from faultplane_agent.schedules import Ramp, Steps, finite_number

__all__ = ["finite_number", "number_or_schedule", "optional_int", "targets"]

def number_or_schedule(name: str, value: object) -> float | dict[str, Any]:
    """A finite number as :func:`finite_number`, or a ``ramp``/``steps`` schedule (as sent).

    The kind's rulebook checks each value a schedule takes against its bounds.
    """
    if isinstance(value, Ramp | Steps):
        return value.to_wire()
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{name} must be a number or a faultplane.ramp()/steps() schedule, "
                        f"got {type(value).__name__}")
    return finite_number(name, value)


def optional_int(name: str, value: object) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int or None, got {type(value).__name__}")
    return value


def targets(nodes: Iterable[str] | None,
            pids: Iterable[int] | None) -> tuple[list[str] | None, list[int] | None]:
    """Validate the ``nodes=`` / ``pids=`` narrowing keywords."""
    from ..names import validate_node_name

    node_list = None
    if nodes is not None:
        if isinstance(nodes, str):
            raise TypeError("nodes must be a list of fully-qualified node names, not a str")
        if not isinstance(nodes, Iterable):
            raise TypeError(f"nodes must be a list of fully-qualified node names, got "
                            f"{type(nodes).__name__}")
        node_list = [validate_node_name(n) for n in nodes]
        if not node_list:
            raise ValueError("nodes is empty: omit it to fault the whole graph")
    pid_list = None
    if pids is not None:
        if not isinstance(pids, Iterable):
            raise TypeError(f"pids must be a list of positive ints, got {type(pids).__name__}")
        pid_list = []
        for pid in pids:
            if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
                raise ValueError(f"pids must be positive ints, got {pid!r}")
            pid_list.append(pid)
        if not pid_list:
            raise ValueError("pids is empty: omit it to fault the whole graph")
    return node_list, pid_list
