"""faultplane: deterministic fault injection across a whole ROS 2 launch graph.

A test-side :class:`Coordinator` sends fault commands over Zenoh to an agent inside every
node process; the faults are scoped ``with`` blocks that return only once every agent
has acknowledged them.
"""

from __future__ import annotations

from faultplane_agent import __version__

from .control import AgentInfo
from .coordinator import Coordinator, current_coordinator
from .launcher import ChildProcess, ProcessRun
from .names import validate_node_name, validate_topic_name

__all__ = [
    "AgentInfo",
    "ChildProcess",
    "Coordinator",
    "ProcessRun",
    "__version__",
    "current_coordinator",
    "validate_node_name",
    "validate_topic_name",
]
