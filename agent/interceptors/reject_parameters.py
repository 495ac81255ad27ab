"""reject_parameters: a node's parameter-set calls on some names return unsuccessful.

The seam is the node's public ``set_parameters`` and ``set_parameters_atomically``,
shadowed on the node object while a fault targets it (``instance_override``). Every set
goes through them: the node's own calls, and rclpy's parameter services (``SetParameters``
calls ``set_parameters_atomically`` once per parameter, ``SetParametersAtomically`` once
for the list), whoever the client is (``ros2 param set``, another node's
``AsyncParameterClient``). Declarations (``declare_parameter``, overrides at start) do
not: a node starting during the block starts normally. A rejected call never reaches
the node's own callbacks (``add_on_set_parameters_callback`` and friends), and its
result is ``SetParametersResult(successful=False, reason=<the fault's reason>)``.

A unit is one parameter of ``set_parameters`` or the whole list of
``set_parameters_atomically`` (rejected whole if one name is rejected). Counters per
fault: ``seen`` (parameters in the units it judged), ``rejected`` (parameters of the units
it refused), ``passed`` (parameters of the units that went on to the node).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from ..instance_override import original, override, restore
from . import BaseNodeStage, register

if TYPE_CHECKING:
    from ..node_chain import NodeChain
    from ..protocol import FaultSpec
    from ..topic_chain import InstalledFault

_SETTERS = ("set_parameters", "set_parameters_atomically")


class _Rejections:
    """The faults on one node now (replaced whole: the setters read it unlocked)."""

    def __init__(self, chain: NodeChain) -> None:
        self.chain = chain
        self.faults: tuple[InstalledFault, ...] = ()

    def judge(self, names: list[str]) -> InstalledFault | None:
        """The fault that rejects this unit (None: it goes on), each fault counted."""
        faults, count = self.faults, len(names)
        rejecting = next((f for f in faults if _rejects(f, names)), None)
        for fault in faults:
            outcome = "rejected" if fault is rejecting else "passed"
            if fault is rejecting or rejecting is None:
                self._count(fault, count, "seen", outcome)
            else:
                self._count(fault, count, "seen")
        return rejecting

    def _count(self, fault: InstalledFault, times: int, *names: str) -> None:
        for _ in range(times):
            self.chain.count(fault, *names)


def _rejects(fault: InstalledFault, names: list[str]) -> bool:
    chosen = fault.state
    return chosen is None or any(name in chosen for name in names)


def _refusal(fault: InstalledFault) -> Any:
    from rcl_interfaces.msg import SetParametersResult  # type: ignore[import-untyped]

    return SetParametersResult(successful=False, reason=str(fault.spec.params["reason"]))


def _setters(node: Any, rejections: _Rejections) -> dict[str, Any]:
    set_each = original(node, "set_parameters")
    set_atomically = original(node, "set_parameters_atomically")

    def set_parameters(parameter_list: list[Any]) -> list[Any]:
        results: list[Any] = []
        for param in parameter_list:  # one unit each, as rclpy sets them
            rejecting = rejections.judge([param.name])
            results.extend([_refusal(rejecting)] if rejecting else set_each([param]))
        return results

    def set_parameters_atomically(parameter_list: list[Any]) -> Any:
        rejecting = rejections.judge([p.name for p in parameter_list])
        return _refusal(rejecting) if rejecting else set_atomically(parameter_list)

    set_parameters.__doc__ = set_each.__doc__
    set_parameters_atomically.__doc__ = set_atomically.__doc__
    return {"set_parameters": set_parameters,
            "set_parameters_atomically": set_parameters_atomically}


class RejectParametersStage(BaseNodeStage):
    kind: ClassVar[str] = "reject_parameters"
    order: ClassVar[int] = 40

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> frozenset[str] | None:
        names = spec.params.get("names")
        return None if names is None else frozenset(names)

    def on_node(self, chain: NodeChain, faults: Sequence[InstalledFault], name: str,
                node: Any) -> None:
        key = (self.kind, name)
        if not faults:
            chain.state.pop(key, None)
            if node is not None:
                for setter in _SETTERS:
                    restore(node, setter)
            return
        rejections = chain.state.get(key)
        if rejections is None:
            rejections = chain.state[key] = _Rejections(chain)
            for setter, replacement in _setters(node, rejections).items():
                override(node, setter, replacement)
        rejections.faults = tuple(faults)


register(RejectParametersStage())
