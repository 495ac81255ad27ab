"""reject_parameters: a node's parameter-set calls on some names return unsuccessful."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules

from ..coordinator import Coordinator
from ..names import validate_node_name
from .node_fault_block import NodeFaultBlock

DEFAULT_REASON = "rejected by faultplane (reject_parameters)"


def _names(names: object) -> list[str] | None:
    if names is None:
        return None
    if isinstance(names, str):
        raise TypeError("names must be a list of parameter names (or None: all), not a str")
    if not isinstance(names, Iterable):
        raise TypeError(f"names must be a list of parameter names or None, got "
                        f"{type(names).__name__}")
    listed = list(names)
    for name in listed:
        if not isinstance(name, str) or not name:
            raise ValueError(f"names must be non-empty strs, got {name!r}")
    if not listed:
        raise ValueError("names is empty: pass None to reject every parameter")
    return listed


def reject_parameters(node: str, names: Iterable[str] | None = None,
                      reason: str = DEFAULT_REASON, *, pids: Iterable[int] | None = None,
                      coordinator: Coordinator | None = None) -> NodeFaultBlock:
    """Set-parameter calls on ``names`` of ``node`` (all when None) fail with ``reason``.

    Whoever sends them: another node's parameter client, a ``ros2 param set``-style
    client of the node's ``set_parameters`` / ``set_parameters_atomically`` services, the
    node itself (``node.set_parameters``). A rejected call gets
    ``SetParametersResult(successful=False, reason=reason)``, never reaches the node's own
    parameter callbacks and changes nothing; an atomic set that names one rejected
    parameter is rejected whole. Declarations are not affected (a node starting during
    the block declares its parameters as usual). Counters: ``rejected`` and ``passed``
    (parameters), ``seen``.

    Args:
        node: fully-qualified name of the node (``/controller``).
        names: parameter names to reject (as the node declares them, ``max_speed``,
            ``planner.tolerance``); None rejects every parameter.
        reason: the result's ``reason`` (at most 1000 characters).
        pids: narrow the fault to these processes.
        coordinator: the run (default: the current coordinator).

    Raises TypeError, ValueError (a bad name or reason) before anything is sent;
    LookupError at entry for a node not on the ROS graph (listing the nodes there) or in
    no agent's process; FaultLimitError for more than 8 blocks on the node.
    """
    validate_node_name(node)
    if not isinstance(reason, str):
        raise TypeError(f"reason must be a str, got {type(reason).__name__}")
    params = {"names": _names(names), "reason": reason}
    rules.check_params("reject_parameters", params)
    return NodeFaultBlock("reject_parameters", node, params, [node],
                          coordinator=coordinator, pids=pids)
