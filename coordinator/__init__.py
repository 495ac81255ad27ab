"""faultplane: deterministic fault injection across a whole ROS 2 launch graph.

A test-side :class:`Coordinator` sends fault commands over Zenoh to an agent inside every
node process; the faults are scoped ``with`` blocks that return only once every agent
has acknowledged them.
"""

from __future__ import annotations

from faultplane_agent import __version__
from faultplane_agent.schedules import Ramp, Steps, ramp, steps

from .capture import Capture, mcap_capture
from .control import AgentInfo
from .coordinator import Coordinator, current_coordinator
from .errors import (
    BarrierTimeout,
    ChildExitedError,
    FaultInstallError,
    FaultLimitError,
    MutatorError,
    RemoteMutatorError,
)
from .faults.block import FaultHandle
from .faults.corrupt import corrupt_topic
from .faults.corrupt_responses import corrupt_responses
from .faults.counters import FaultCounters
from .faults.delay import delay_messages
from .faults.delay_responses import delay_responses
from .faults.drop import drop_messages
from .faults.drop_requests import drop_requests
from .faults.duplicate import duplicate_messages
from .faults.kill import NodeKilledHandle, kill_node
from .faults.limit_bandwidth import limit_bandwidth
from .faults.limit_rate import limit_rate
from .faults.node_fault_block import NodeFaultHandle
from .faults.pause import NodePausedHandle, pause_node
from .faults.reject_parameters import reject_parameters
from .faults.reorder import reorder_messages
from .faults.service_block import ServiceFaultHandle, UnknownServiceError
from .faults.skew_clock import jump_clock, skew_clock
from .launch import NodeProcess, launch
from .launcher import ChildProcess, ProcessRun
from .names import validate_node_name, validate_service_name, validate_topic_name

__all__ = [
    "AgentInfo",
    "BarrierTimeout",
    "Capture",
    "ChildExitedError",
    "ChildProcess",
    "Coordinator",
    "FaultCounters",
    "FaultHandle",
    "FaultInstallError",
    "FaultLimitError",
    "MutatorError",
    "NodeFaultHandle",
    "NodeKilledHandle",
    "NodePausedHandle",
    "NodeProcess",
    "ProcessRun",
    "Ramp",
    "RemoteMutatorError",
    "ServiceFaultHandle",
    "Steps",
    "UnknownServiceError",
    "__version__",
    "corrupt_responses",
    "corrupt_topic",
    "current_coordinator",
    "delay_messages",
    "delay_responses",
    "drop_messages",
    "drop_requests",
    "duplicate_messages",
    "jump_clock",
    "kill_node",
    "launch",
    "limit_bandwidth",
    "limit_rate",
    "mcap_capture",
    "pause_node",
    "ramp",
    "reject_parameters",
    "reorder_messages",
    "skew_clock",
    "steps",
    "validate_node_name",
    "validate_service_name",
    "validate_topic_name",
]
