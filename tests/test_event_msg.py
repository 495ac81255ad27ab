"""The timeline's message type (faultplane_msgs/msg/FaultEvent): its CDR, and every stock
reader decoding it from the definition the file embeds (no processes: the capture's own
writer writes the file)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from faultplane.capture import (
    EVENT_MSG_DEFINITION,
    EVENT_MSG_TYPE,
    EVENTS_TOPIC,
    event_from_message,
)
from faultplane.capture.event_msg import encode_event, event_stamp_ns
from faultplane.capture.handle import Capture
from faultplane.capture.writer import CaptureWriter

RECORDS: list[dict[str, Any]] = [
    {"event": "capture_started", "time": 1797432062.25, "seq": 1, "path": "/x.mcap",
     "topics": None, "active_faults": 0},
    {"event": "fault_installed", "time": 1797432062.9158334, "seq": 2, "kind": "drop",
     "fault_id": "f-1", "topic": "/scan", "seed": 7,
     "params": {"rate": 0.3, "seed": 7, "mutator": "nan_ranges", "nodes": ["/a"]}},
    {"event": "node_kill", "time": 1797432063.5, "seq": 3, "name": "/lidar_driver",
     "pid": 4242, "signal": 15, "signal_name": "SIGTERM", "source": "graph",
     "text": "ünïcødé"},
    {"event": "capture_stopped", "time": 1797432064.0, "seq": 4, "counts": {}},
]


def write_timeline(path: Path, records: list[dict[str, Any]]) -> None:
    """A capture file holding only ``records`` on the timeline, by the capture's writer."""
    cap = Capture(path, "session", None)
    writer = CaptureWriter(cap, compression="zstd")
    writer.open()
    writer.start()
    for record in records:
        writer.put(("event", dict(record)))
    writer.stop()
    assert writer.finish({"faultplane_version": "test"}) is None
    assert cap.error is None


@pytest.fixture(scope="module")
def timeline_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("timeline") / "timeline.mcap"
    write_timeline(path, RECORDS)
    return path


def expected(record: dict[str, Any]) -> dict[str, Any]:
    """The record as the file holds it (capture_stopped gets the file's counts)."""
    if record["event"] == "capture_stopped":
        return {**record, "counts": {EVENTS_TOPIC: len(RECORDS)}}
    return record


def test_the_cdr_is_what_mcap_ros2_support_encodes_from_the_definition() -> None:
    from mcap_ros2._dynamic import serialize_dynamic

    encode = serialize_dynamic(EVENT_MSG_TYPE, EVENT_MSG_DEFINITION)[EVENT_MSG_TYPE]
    for record in RECORDS:
        stamp = event_stamp_ns(record)
        params = record.get("params") or {}
        reference = encode({
            "stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9},
            "event": record["event"], "seq": record["seq"],
            "kind": record.get("kind", ""), "fault_id": record.get("fault_id", ""),
            "topic": record.get("topic", ""),
            "parameters": [{"key": k, "value": v if isinstance(v, str) else json.dumps(v)}
                           for k, v in sorted(params.items())],
            "json": json.dumps(record, sort_keys=True)})
        assert encode_event(record) == bytes(reference), record["event"]


def test_mcap_ros2_support_decodes_every_channel_of_the_file(timeline_file: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(timeline_file, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages())  # the whole file, no topics=
    assert [channel.topic for _, channel, _, _ in decoded] == [EVENTS_TOPIC] * len(RECORDS)
    for (schema, _, message, msg), record in zip(decoded, RECORDS, strict=True):
        assert (schema.name, schema.encoding) == (EVENT_MSG_TYPE, "ros2msg")
        assert json.loads(msg.json) == expected(record)
        assert (msg.event, msg.seq) == (record["event"], record["seq"])
        assert msg.stamp.sec * 10**9 + msg.stamp.nanosec == message.log_time == \
            message.publish_time == event_stamp_ns(record)
        assert msg.kind == record.get("kind", "") and msg.topic == record.get("topic", "")
    params = {kv.key: kv.value for kv in decoded[1][3].parameters}
    assert params == {"rate": "0.3", "seed": "7", "mutator": "nan_ranges", "nodes": '["/a"]'}


def test_rosbags_anyreader_decodes_the_timeline(timeline_file: Path) -> None:
    from rosbags.highlevel import AnyReader

    with AnyReader([timeline_file]) as reader:
        assert [(c.topic, c.msgtype) for c in reader.connections] == \
            [(EVENTS_TOPIC, EVENT_MSG_TYPE)]
        messages = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert [json.loads(m.json) for m in messages] == [expected(r) for r in RECORDS]
    assert [kv.key for kv in messages[1].parameters] == ["mutator", "nodes", "rate", "seed"]


def test_a_rosbags_typestore_takes_the_embedded_definition(timeline_file: Path) -> None:
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.EMPTY)  # knows no type: all from the file
    with open(timeline_file, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        (schema,) = summary.schemas.values()
        typestore.register(get_types_from_msg(schema.data.decode(), schema.name))
        messages = [typestore.deserialize_cdr(m.data, schema.name)
                    for _, _, m in reader.iter_messages()]
    assert [json.loads(m.json) for m in messages] == [expected(r) for r in RECORDS]


def test_plain_mcap_sees_a_ros2msg_schema_on_every_channel(timeline_file: Path) -> None:
    from mcap.reader import make_reader

    with open(timeline_file, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert (channel.message_encoding, schema.encoding) == ("cdr", "ros2msg")
            assert schema.data.decode() == EVENT_MSG_DEFINITION
        events = [event_from_message(c.message_encoding, m.data)
                  for _, c, m in reader.iter_messages()]
    assert events == [expected(r) for r in RECORDS]


def test_the_reader_reads_the_json_timeline_of_earlier_captures_and_says_what_it_cannot(
        ) -> None:
    record = RECORDS[1]
    assert event_from_message("json", json.dumps(record).encode()) == record
    assert event_from_message("cdr", encode_event(record)) == record
    assert event_from_message("cdr", b"\x00\x01\x00\x00junk")["event"] == "unreadable"
    assert event_from_message("json", b"[1]") == {"event": "unreadable", "value": [1]}
    assert "protobuf" in event_from_message("protobuf", b"")["error"]
