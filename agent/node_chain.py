"""A node fault's chain in this process: which node objects each kind acts on now.

A fault on nodes (``KindRules.endpoint == "node"``: reject_parameters, skew_clock) names
its nodes in ``target_nodes`` and acts on the node objects themselves, wherever they are
(placement ``node``: there is no other place, so the coordinator never moves it). The
chain is a topic chain whose name is the fault's label (the node's name, ``clock``) for
its counting; what it adds is :meth:`NodeChain.attach`: it tells each registered node
stage, node by node, which of its faults apply to that node now, and tells it once more
with none when a node is no longer targeted (the fault's removal, the fail-safe), so the
stage restores the node as it was.

A node created while the fault is open is attached when the registry sees it (after its
``Node.__init__``); a destroyed node's entry is forgotten at the next attach.
"""

from __future__ import annotations

import logging
import weakref
from collections.abc import Callable
from typing import Any

from . import interceptors
from .interceptors import NodeStage
from .registry import Registry
from .topic_chain import EventSink, InstalledFault, TopicChain, group_by_stage

log = logging.getLogger("faultplane.agent.node_chain")


class NodeChain(TopicChain):
    """The faults of one label (a node's name, ``clock``) on the nodes they target."""

    def __init__(self, label: str, placement: str, events: EventSink,
                 on_drained: Callable[[TopicChain], None] | None = None) -> None:
        super().__init__(label, placement, events, on_drained)
        self.node_stages: tuple[tuple[NodeStage, tuple[InstalledFault, ...]], ...] = ()
        # What each (kind, node name) was last given: its fault ids and the node.
        self.applied: dict[tuple[str, str], tuple[tuple[str, ...], weakref.ref[Any]]] = {}
        # A stage's state per (kind, node name), kept between its calls.
        self.state: dict[tuple[str, str], Any] = {}

    def rebuild(self) -> None:
        self.node_stages = group_by_stage(self.faults, interceptors.node_stages())
        self.stages = ()  # no topic stage runs here

    def attach(self, registry: Registry, active: bool) -> None:
        """Give each node stage the faults that apply to each live node now."""
        wanted: dict[tuple[str, str], tuple[NodeStage, tuple[InstalledFault, ...], Any]] = {}
        if active:
            for name, node in registry.node_objects():
                for stage, faults in self.node_stages:
                    applicable = tuple(f for f in faults if f.applies_to(name))
                    if applicable:
                        wanted[(stage.kind, name)] = (stage, applicable, node)
        for key, (_ids, ref) in list(self.applied.items()):
            if key not in wanted:
                del self.applied[key]
                self._tell(interceptors.stage_for(key[0]), (), key[1], ref())
        for key, (stage, faults, node) in wanted.items():
            ids = tuple(f.spec.fault_id for f in faults)
            if self.applied.get(key, ((), None))[0] != ids:
                self.applied[key] = (ids, weakref.ref(node))
                self._tell(stage, faults, key[1], node)

    def _tell(self, stage: Any, faults: tuple[InstalledFault, ...], name: str,
              node: Any) -> None:
        try:
            stage.on_node(self, faults, name, node)
        except Exception:  # one node's failure must not leave the others unfaulted
            log.exception("faultplane: %s on node %s failed", stage.kind, name)


def attach(registry: Registry, chain: TopicChain, active: bool) -> None:
    """Put ``chain`` on (or take it off) the nodes its faults target."""
    if isinstance(chain, NodeChain):
        chain.attach(registry, active)
