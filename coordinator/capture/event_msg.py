"""The timeline's ROS 2 message type, ``faultplane_msgs/msg/FaultEvent``: its ``ros2msg``
definition (embedded in every capture), its CDR encoding, and the one reader of a
recorded timeline message (:func:`event_from_message`).

The type exists only as this definition text: no ROS package is built or installed.
Every reader that takes the definition from the file (``mcap-ros2-support``, rosbags,
Foxglove) decodes it with its stock CDR decoder.

The CDR is written here, not by ``mcap-ros2-support``'s dynamic encoder: that encoder is
only public through its ``mcap_ros2.writer.Writer``, which owns its own MCAP writer and
cannot share the capture's file with the raw CDR channels. The type has only strings,
32-bit integers and a sequence of string pairs (every field 4-byte aligned), and
``tests/test_event_msg.py`` checks the bytes against that encoder and three decoders.
"""

from __future__ import annotations

import functools
import json
import struct
from collections.abc import Callable
from typing import Any

EVENT_MSG_TYPE = "faultplane_msgs/msg/FaultEvent"

_RULE = "=" * 80
# The concatenated definition rosbag2 writes: the type's text, then each dependency
# after a line of 80 '=' and ``MSG: pkg/Name``.
EVENT_MSG_DEFINITION = f"""\
# One event of a faultplane run's timeline (/faultplane/events).
builtin_interfaces/Time stamp  # when it happened (the event's `time`)
string event                   # its kind: fault_installed, fault_removed, node_kill, ...
uint32 seq                     # 1, 2, ... in the order the capture received the events
string kind                    # the fault's kind (drop, delay, ...), empty if none
string fault_id                # empty if the event is not about one fault
string topic                   # empty if the event is not about one topic
faultplane_msgs/KeyValue[] parameters  # the fault's parameters (`params`)
string json                    # the whole event as a JSON object (every field)
{_RULE}
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
{_RULE}
MSG: faultplane_msgs/KeyValue
string key
string value                   # a string as it is; any other value as JSON text
"""

_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: plain CDR, little endian


def _param_text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True, default=str)


def event_stamp_ns(record: dict[str, Any]) -> int:
    """The event's ``time`` in ns: its message's stamp, log time and publish time."""
    return int(float(record["time"]) * 1e9)


def encode_event(record: dict[str, Any]) -> bytes:
    """The CDR of the ``FaultEvent`` of one timeline record (``event``, ``time``, ``seq``,
    the rest as the event has it)."""
    out = bytearray(_CDR_LE)

    def align4() -> None:
        out.extend(b"\x00" * (-(len(out) - len(_CDR_LE)) % 4))

    def uint32(value: int) -> None:
        align4()
        out.extend(struct.pack("<I", value))

    def string(value: str) -> None:
        data = value.encode()
        uint32(len(data) + 1)
        out.extend(data)
        out.append(0)

    def text(key: str) -> str:
        value = record.get(key)
        return value if isinstance(value, str) else ""

    stamp = event_stamp_ns(record)
    align4()
    out.extend(struct.pack("<iI", stamp // 1_000_000_000, stamp % 1_000_000_000))
    string(str(record.get("event", "")))
    uint32(int(record.get("seq", 0)) & 0xFFFFFFFF)
    string(text("kind"))
    string(text("fault_id"))
    string(text("topic"))
    params = record.get("params")
    items = sorted(params.items()) if isinstance(params, dict) else []
    uint32(len(items))
    for key, value in items:
        string(str(key))
        string(_param_text(value))
    string(json.dumps(record, default=str, sort_keys=True))
    return bytes(out)


@functools.cache
def _decoder() -> Callable[[bytes], Any]:
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    schema = Schema(id=1, name=EVENT_MSG_TYPE, encoding="ros2msg",
                    data=EVENT_MSG_DEFINITION.encode())
    decode = DecoderFactory().decoder_for("cdr", schema)
    assert decode is not None
    return decode


def event_from_message(message_encoding: str, data: bytes) -> dict[str, Any]:
    """The timeline record a ``/faultplane/events`` message holds, as a dict (``event``,
    ``time``, ``seq``, ...): a ``FaultEvent`` (``cdr``), or the JSON object files
    written before faultplane 0.2 hold (``json``). ``{"event": "unreadable", "error":
    ...}`` for a message that is neither."""
    try:
        if message_encoding == "cdr":
            text: str | bytes = _decoder()(data).json
        elif message_encoding == "json":
            text = data
        else:
            return {"event": "unreadable", "error": f"message encoding {message_encoding!r}"}
        value = json.loads(text)
    except Exception as exc:  # a damaged or foreign message: say so, keep reading
        return {"event": "unreadable", "error": f"{type(exc).__name__}: {exc}"}
    return value if isinstance(value, dict) else {"event": "unreadable", "value": value}
