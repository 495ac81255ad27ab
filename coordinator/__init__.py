"""faultplane: deterministic fault injection across a whole ROS 2 launch graph.

A test-side :class:`Coordinator` sends fault commands over Zenoh to an agent inside every
node process; the faults are scoped ``with`` blocks that return only once every agent
has acknowledged them.
"""

from __future__ import annotations

from faultplane_agent import __version__
from faultplane_agent.schedules import Ramp, Steps, ramp, steps

from .assertions import (
    AssertionTimeout,
    assert_action_result,
    assert_param_equals,
    assert_service_response,
    assert_topic_published,
)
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
from .faults.abort_goals import abort_goals
from .faults.action_block import ActionFaultHandle, UnknownActionError
from .faults.block import FaultHandle, UnknownTopicError
from .faults.corrupt import corrupt_topic
from .faults.corrupt_fields import NAN, noise
from .faults.corrupt_responses import corrupt_responses
from .faults.counters import FaultCounters
from .faults.delay import delay_messages
from .faults.delay_responses import delay_responses
from .faults.delay_results import delay_results
from .faults.drop import drop_messages
from .faults.drop_feedback import drop_feedback
from .faults.drop_requests import drop_requests
from .faults.duplicate import duplicate_messages
from .faults.kill import NodeKilledHandle, kill_node
from .faults.limit_bandwidth import limit_bandwidth
from .faults.limit_rate import limit_rate
from .faults.node_fault_block import NodeFaultHandle
from .faults.partition import PartitionHandle, partition
from .faults.pause import NodePausedHandle, pause_node
from .faults.reject_goals import reject_goals
from .faults.reject_parameters import reject_parameters
from .faults.reorder import reorder_messages
from .faults.service_block import ServiceFaultHandle, UnknownServiceError
from .faults.skew_clock import jump_clock, skew_clock
from .judging import reaction, recovery
from .launch import NodeProcess, launch
from .launcher import ChildProcess, ProcessRun
from .names import validate_node_name, validate_service_name, validate_topic_name
from .topic_watch import Sample, TopicWatch, watch

__all__ = [
    "NAN",
    "ActionFaultHandle",
    "AgentInfo",
    "AssertionTimeout",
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
    "PartitionHandle",
    "ProcessRun",
    "Ramp",
    "RemoteMutatorError",
    "Sample",
    "ServiceFaultHandle",
    "Steps",
    "TopicWatch",
    "UnknownActionError",
    "UnknownServiceError",
    "UnknownTopicError",
    "__version__",
    "abort_goals",
    "assert_action_result",
    "assert_param_equals",
    "assert_service_response",
    "assert_topic_published",
    "corrupt_responses",
    "corrupt_topic",
    "current_coordinator",
    "delay_messages",
    "delay_responses",
    "delay_results",
    "drop_feedback",
    "drop_messages",
    "drop_requests",
    "duplicate_messages",
    "jump_clock",
    "kill_node",
    "launch",
    "limit_bandwidth",
    "limit_rate",
    "mcap_capture",
    "noise",
    "partition",
    "pause_node",
    "ramp",
    "reaction",
    "recovery",
    "reject_goals",
    "reject_parameters",
    "reorder_messages",
    "skew_clock",
    "steps",
    "validate_node_name",
    "validate_service_name",
    "validate_topic_name",
    "watch",
]
