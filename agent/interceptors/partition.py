"""partition: the topic edges from the nodes of one side to the nodes of the other, cut.

A partition is cut where a message is taken: at the subscriptions of the receiving
side's nodes, by the GID of the publisher that sent it (``message_info.publisher_gid``),
which rmw_faultplane sees (``native/src/partition.c``). rclpy's take does not give the
publisher's GID to Python (its message info holds timestamps and sequence numbers only),
so a Python agent cannot tell one publisher of a topic from another and cuts nothing:
its ack counts the receiving nodes it hosts (``nodes``), and the coordinator refuses the
block for those that subscribe (``FaultInstallError``: run the process with
``native=True``). A receiving node created in such a process while the block is open is
said once here.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from . import BaseNodeStage, register

if TYPE_CHECKING:
    from ..node_chain import NodeChain
    from ..protocol import FaultSpec
    from ..topic_chain import InstalledFault

log = logging.getLogger("faultplane.agent.partition")


class PartitionStage(BaseNodeStage):
    kind: ClassVar[str] = "partition"
    order: ClassVar[int] = 60

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> None:
        return None

    def on_node(self, chain: NodeChain, faults: Sequence[InstalledFault], name: str,
                node: Any) -> None:
        if faults and not chain.state.get((self.kind, name)):
            chain.state[(self.kind, name)] = True
            log.warning("faultplane: partition: %s is on a receiving side, in a process "
                        "on the Python agent, whose takes do not see the publisher: its "
                        "subscriptions are not cut (run it with native=True)", name)
        elif not faults:
            chain.state.pop((self.kind, name), None)


register(PartitionStage())
