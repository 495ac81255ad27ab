"""Where a topic's faults sit: at the publishers, or at the subscriptions.

If every publisher the ROS graph lists for the topic is covered by an agent (same node,
at least as many publishers on the topic), the faults sit at the publishers: one place,
every subscriber sees the same degraded stream, agent or not. Otherwise they sit at every
agent-equipped subscription and covered publishers pass through, so each message is still
faulted exactly once (drop decisions are keyed on what every subscriber sees alike).

``PlacementWatch`` re-decides while faults are open (every ``PERIOD_S``): a publisher
without an agent that appears mid-block moves the topic's faults to the subscriptions.
The window: messages of such a publisher published before its discovery by the
coordinator's graph node plus one period pass unfaulted.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from typing import TYPE_CHECKING

from faultplane_agent import protocol

from ..events import FaultMoved

if TYPE_CHECKING:
    from ..coordinator import Coordinator

log = logging.getLogger("faultplane.placement")

PERIOD_S = 0.1
# An agent that is cut off still applies its faults until it notices (after its 1 s
# lease, later if its process is starved): its publishers count as covered this long
# after its loss, so the faults do not also move to the subscribers (faulted twice).
LOST_AGENT_GRACE_S = 3.0


def placement_for(coord: Coordinator, topic: str) -> str:
    """``publisher`` when every graph publisher of ``topic`` has an agent, else ``subscriber``."""
    graph = Counter(p["node"] for p in coord.graph.publishers(topic))
    announced: Counter[str] = Counter()
    now = time.monotonic()
    recently_lost = [a for a in coord.control.lost_agents().values()
                     if now - a.lost_at < LOST_AGENT_GRACE_S]
    for agent in [*coord.agents(), *recently_lost]:
        for pub in agent.publishers:
            if pub.get("topic") == topic:
                announced[pub["node"]] += 1
    uncovered = [node for node, count in graph.items() if announced[node] < count]
    return "subscriber" if uncovered else "publisher"


class PlacementWatch:
    """Re-decides the placement of every topic with open faults, while there are any."""

    def __init__(self, coord: Coordinator) -> None:
        self._coord = coord
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="faultplane-placement",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        while not self._stop.wait(PERIOD_S):
            try:
                self.check_once()
            except Exception:
                if not self._stop.is_set() and self._coord.started:
                    log.exception("faultplane placement check failed")

    def check_once(self) -> None:
        coord = self._coord
        if not coord.started:
            return
        by_topic: dict[str, list[tuple[protocol.FaultSpec, str | None]]] = {}
        for spec, blob in coord._active_fault_entries():
            by_topic.setdefault(spec.topic, []).append((spec, blob))
        for topic, entries in by_topic.items():
            wanted = placement_for(coord, topic)
            moved = [(s, b) for s, b in entries if s.placement != wanted]
            if not moved:
                continue
            log.info("faultplane: moving %d fault(s) on %s to the %ss", len(moved), topic,
                     wanted)
            for spec, blob in moved:
                # Atomic with a block's exit (same lock): a fault whose block ended is
                # never moved (re-registered or re-installed with a newer generation).
                with coord._faults_lock:
                    if spec.fault_id not in {s.fault_id for s in coord.active_faults()}:
                        continue
                    spec.placement = wanted
                    spec.generation += 1
                    coord._register_fault(spec, blob)
                    body = {"fault": spec.to_wire(), "mutator": blob}
                coord.control.command(protocol.CMD_INSTALL, body, coord.control.agent_ids(),
                                      coord.ack_timeout)
                coord.events.emit(FaultMoved(fault_id=spec.fault_id, topic=topic,
                                             placement=wanted, generation=spec.generation))
