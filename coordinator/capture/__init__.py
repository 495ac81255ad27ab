"""mcap_capture: record what the graph's subscribers saw, and the fault timeline, to MCAP.

::

    with mcap_capture() as cap:                  # cap.path: the .mcap file
        with drop_messages("/scan", 0.3, seed=7):
            ...

The file holds one ``cdr`` channel per recorded topic (``ros2msg`` schemas with the full
concatenated definition, see :mod:`faultplane.msgdefs`), the timeline channel
``/faultplane/events`` (one ``faultplane_msgs/msg/FaultEvent`` per event, its definition
embedded like the others: see :mod:`.event_msg`) and a ``faultplane`` metadata
record. It is finished (summary, indexes, footer) whenever the block exits, also by an
exception, so a failed test leaves a file Foxglove, the ``mcap`` CLI,
``mcap-ros2-support`` and ``rosbags`` open as is. See docs/capture.md.

How it records: a node of its own (``faultplane_capture_<session>_<n>``) in the
coordinator's private rclpy context, with raw subscriptions (nothing is deserialised),
spun by an executor thread of the capture; a writer thread owns the MCAP writer and
takes messages and events from a queue. The file is claimed with an exclusive ``flock``
at entry (one capture per file, across processes); a publisher joining with a QoS the
recording subscription does not match gets a second, relaxed subscription (messages
deduplicated by key); ``capture_stopped``, the last event, carries the finished file's
counts; a write failure is one error line and ``CaptureError`` at exit.

The node's name deliberately does not start with ``_faultplane``: the in-process agent
registers its subscriptions like any other, so when a topic's faults sit at the
subscriptions (a publisher without an agent), the recorder is faulted like every other
subscriber and records the degraded stream.

The package: ``block`` (the ``with`` block, ``mcap_capture``), ``writer`` (the file and
its writer thread), ``timeline`` (``/faultplane/events`` and its schema), ``recorder``
(the recording node), ``tap`` (the published stream), ``handle`` (``Capture``),
``event_msg`` (the timeline's message type and its one reader).
"""

from __future__ import annotations

from .block import CaptureBlock, mcap_capture
from .event_msg import EVENT_MSG_DEFINITION, EVENT_MSG_TYPE, event_from_message
from .handle import (
    Capture,
    CaptureError,
    current_test_id,
    has_captures,
    take_all_captures,
    take_captures,
)
from .recorder import MATCH_TIMEOUT_S, QOS_DEPTH, RECORDER_NODE_PREFIX
from .tap import PUBLISHED_PREFIX
from .timeline import EVENT_JSON_SCHEMA, EVENTS_TOPIC
from .writer import COMPRESSIONS, METADATA_NAME

JUNIT_PROPERTY = "faultplane_capture"

__all__ = [
    "COMPRESSIONS", "EVENTS_TOPIC", "EVENT_JSON_SCHEMA", "EVENT_MSG_DEFINITION",
    "EVENT_MSG_TYPE",
    "JUNIT_PROPERTY", "MATCH_TIMEOUT_S", "METADATA_NAME", "PUBLISHED_PREFIX", "QOS_DEPTH",
    "RECORDER_NODE_PREFIX", "Capture", "CaptureBlock", "CaptureError", "current_test_id",
    "event_from_message", "has_captures", "mcap_capture", "take_all_captures",
    "take_captures",
]
