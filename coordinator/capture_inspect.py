"""Read a capture file: ``faultplane capture info|cat|recover FILE``.

The ``mcap`` command line the MCAP project ships is a Go program that no package registry
faultplane installs from carries, so these commands do what a person needs from it with
the ``mcap`` and ``mcap-ros2-support`` packages faultplane depends on anyway:

- :func:`inspect_capture`: channels, message counts, schemas, time range, metadata and
  the fault timeline (``/faultplane/events``), also of a file whose writer died;
- :func:`iter_capture_messages` and :class:`MessageDecoder`: the messages, decoded
  (``mcap-ros2-support`` for ``cdr`` channels; the timeline's events as their JSON
  objects, :func:`faultplane.capture.event_from_message`), as JSON values;
- :func:`recover_capture`: a finished copy of a file whose writer was killed, with
  every record up to the first damaged one (the capture flushes a chunk every second).

A finished file is read through its summary and indexes; an unfinished one (no footer)
is read record by record from the start, every chunk checked against its CRC, up to the
first record that cannot be read: the *damage*. See docs/capture.md.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from faultplane_agent import protocol

from .capture import EVENTS_TOPIC, METADATA_NAME, event_from_message
from .cli import UsageError

RECOVERY_METADATA_NAME = "faultplane_recovery"
_MAGIC = b"\x89MCAP0\r\n"


class CaptureFileError(ValueError):
    """The file cannot be read as an MCAP capture at all (missing, not MCAP, no header)."""


# ---------------------------------------------------------------------- reading


@dataclass
class ChannelInfo:
    """One channel of a capture."""

    topic: str
    message_encoding: str
    schema: str  # the schema's name (``std_msgs/msg/String``), "" for schemaless channels
    schema_encoding: str
    messages: int
    metadata: dict[str, str]


@dataclass
class CaptureInfo:
    """What :func:`inspect_capture` reads from a capture file."""

    path: Path
    size: int
    finished: bool  # the writer closed it: summary, indexes and footer are there
    profile: str
    library: str
    channels: list[ChannelInfo]
    messages: int
    start_ns: int | None  # log time of the first and last message (None: no message)
    end_ns: int | None
    metadata: dict[str, dict[str, str]]
    attachments: list[str]
    events: list[dict[str, Any]]  # the timeline, in log time order
    readable_bytes: int  # all of them for a finished file
    damage: str | None = None  # why reading an unfinished file stopped where it did

    def channel(self, topic: str) -> ChannelInfo | None:
        return next((c for c in self.channels if c.topic == topic), None)

    def to_json(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "size": self.size, "finished": self.finished,
            "readable_bytes": self.readable_bytes, "damage": self.damage,
            "profile": self.profile, "library": self.library, "messages": self.messages,
            "start_ns": self.start_ns, "end_ns": self.end_ns,
            "channels": [vars(c) for c in self.channels], "metadata": self.metadata,
            "attachments": self.attachments, "events": self.events,
        }


@dataclass
class _Salvaged:
    """What a record-by-record read of a file got, and where it stopped."""

    header: Any = None
    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)
    readable_bytes: int = 0
    damage: str | None = None


def _open(path: str | os.PathLike[str]) -> IO[bytes]:
    target = Path(path)
    if not target.is_file():
        raise CaptureFileError(f"no such capture file: {target}")
    fh = open(target, "rb")  # noqa: SIM115 (the caller closes it)
    if fh.read(len(_MAGIC)) != _MAGIC:
        fh.close()
        raise CaptureFileError(f"{target} is not an MCAP file (no MCAP magic at its start)")
    fh.seek(0)
    return fh


def _summary(fh: IO[bytes]) -> Any:
    """The file's summary, or None when the writer did not finish it (or wrote none)."""
    from mcap.reader import SeekingReader

    size = fh.seek(0, os.SEEK_END)
    if size < 2 * len(_MAGIC):
        return None
    fh.seek(size - len(_MAGIC))
    if fh.read(len(_MAGIC)) != _MAGIC:
        return None
    try:
        fh.seek(0)
        return SeekingReader(fh).get_summary()
    except Exception:  # a footer-like tail that is not one: read it as unfinished
        return None


def _salvage(fh: IO[bytes], state: _Salvaged) -> Iterator[Any]:
    """Every Header, Schema, Channel, Message, Metadata and Attachment record in file
    order, up to the first one that cannot be read (``state`` says where and why)."""
    from mcap.records import (
        Attachment,
        Channel,
        Chunk,
        DataEnd,
        Footer,
        Header,
        Message,
        Metadata,
        Schema,
    )
    from mcap.stream_reader import StreamReader, breakup_chunk

    size = fh.seek(0, os.SEEK_END)
    fh.seek(0)
    records = iter(StreamReader(fh, emit_chunks=True).records)
    while True:
        cut = _cut_record(fh, size)
        if cut is not None:
            state.damage = cut
            return
        try:
            record = next(records)
        except StopIteration:
            return
        except Exception as exc:  # a truncated or garbled record: the damage starts here
            state.damage = _damage(exc, max(state.readable_bytes, len(_MAGIC)))
            return
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except Exception as exc:
                state.damage = _damage(exc, state.readable_bytes, "chunk")
                return
        elif isinstance(record, DataEnd | Footer):
            state.readable_bytes = fh.tell()
            return  # the summary section follows: everything was read
        else:
            inner = [record]
        state.readable_bytes = fh.tell()
        for item in inner:
            _note_definition(state, item)
            if isinstance(item, Header | Schema | Channel | Message | Metadata | Attachment):
                yield item


def _note_definition(state: _Salvaged, item: Any) -> None:
    """Keep the header, and the first of each schema and channel id, in ``state``."""
    from mcap.records import Channel, Header, Schema

    if isinstance(item, Header):
        state.header = item
    elif isinstance(item, Schema):
        state.schemas.setdefault(item.id, item)
    elif isinstance(item, Channel):
        state.channels.setdefault(item.id, item)


def _cut_record(fh: IO[bytes], size: int) -> str | None:
    """Why the next record cannot be read whole (it runs past the end), or None.

    Checked before the mcap reader reads it: a short read is not an error to it.
    """
    position = fh.tell()
    start = len(_MAGIC) if position == 0 else position
    fh.seek(start)
    frame = fh.read(9)  # opcode (1 byte), length (8 bytes)
    fh.seek(position)
    if not frame:
        return f"the file ends at byte {start}, without the summary and footer of a " \
               f"finished file"
    if len(frame) < 9:
        return f"the record at byte {start} is cut: the file ends inside its header"
    length = int.from_bytes(frame[1:], "little")
    if start + 9 + length > size:
        return f"the record at byte {start} is cut: {size - start} of its {9 + length} " \
               f"bytes are in the file"
    return None


def _damage(exc: Exception, offset: int, what: str = "record") -> str:
    reason = type(exc).__name__ + (f": {exc}" if str(exc) else "")
    if type(exc).__name__ == "EndOfFile":
        reason = "the file ends inside it"
    return f"the {what} at byte {offset} cannot be read ({reason})"


def inspect_capture(path: str | os.PathLike[str]) -> CaptureInfo:
    """Channels, counts, schemas, time range, metadata and timeline of a capture file.

    Raises :class:`CaptureFileError` if the file is missing or not MCAP.
    """
    from mcap.reader import SeekingReader

    with _open(path) as fh:
        size = fh.seek(0, os.SEEK_END)
        summary = _summary(fh)
        if summary is None or summary.statistics is None:
            return _inspect_unfinished(Path(path), fh, size, finished=summary is not None)
        fh.seek(0)
        reader = SeekingReader(fh)
        header = reader.get_header()
        stats = summary.statistics
        channels = [_channel_info(c, summary.schemas.get(c.schema_id),
                                  stats.channel_message_counts.get(c.id, 0))
                    for c in sorted(summary.channels.values(), key=lambda c: c.id)]
        metadata: dict[str, dict[str, str]] = {}
        for record in reader.iter_metadata():
            _add_metadata(metadata, record.name, record.metadata)
        events = [event_from_message(c.message_encoding, m.data)
                  for _, c, m in reader.iter_messages(topics=[EVENTS_TOPIC])]
        return CaptureInfo(
            path=Path(path), size=size, finished=True, profile=header.profile,
            library=header.library, channels=channels, messages=stats.message_count,
            start_ns=stats.message_start_time if stats.message_count else None,
            end_ns=stats.message_end_time if stats.message_count else None,
            metadata=metadata, attachments=[a.name for a in summary.attachment_indexes],
            events=events, readable_bytes=size)


def _inspect_unfinished(path: Path, fh: IO[bytes], size: int, *, finished: bool) -> CaptureInfo:
    from mcap.records import Attachment, Message, Metadata

    state = _Salvaged()
    counts: dict[int, int] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: list[str] = []
    events: list[tuple[int, dict[str, Any]]] = []
    start: int | None = None
    end: int | None = None
    for record in _salvage(fh, state):
        if isinstance(record, Message):
            channel = state.channels.get(record.channel_id)
            if channel is None:
                continue  # its channel record was lost: it cannot be read either
            counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
            start = record.log_time if start is None else min(start, record.log_time)
            end = record.log_time if end is None else max(end, record.log_time)
            if channel.topic == EVENTS_TOPIC:
                events.append((record.log_time,
                               event_from_message(channel.message_encoding, record.data)))
        elif isinstance(record, Metadata):
            _add_metadata(metadata, record.name, record.metadata)
        elif isinstance(record, Attachment):
            attachments.append(record.name)
    if state.header is None:
        raise CaptureFileError(f"{path} has no readable MCAP header")
    channels = [_channel_info(c, state.schemas.get(c.schema_id), counts.get(c.id, 0))
                for c in sorted(state.channels.values(), key=lambda c: c.id)]
    return CaptureInfo(
        path=path, size=size, finished=finished, profile=state.header.profile,
        library=state.header.library, channels=channels, messages=sum(counts.values()),
        start_ns=start, end_ns=end, metadata=metadata, attachments=attachments,
        events=[e for _, e in sorted(events, key=lambda item: item[0])],
        readable_bytes=state.readable_bytes, damage=state.damage)


def _channel_info(channel: Any, schema: Any, messages: int) -> ChannelInfo:
    return ChannelInfo(topic=channel.topic, message_encoding=channel.message_encoding,
                       schema=schema.name if schema is not None else "",
                       schema_encoding=schema.encoding if schema is not None else "",
                       messages=messages, metadata=dict(channel.metadata))


def _add_metadata(into: dict[str, dict[str, str]], name: str, values: dict[str, str]) -> None:
    key, n = name, 1
    while key in into:  # MCAP allows several records of one name
        n += 1
        key = f"{name}#{n}"
    into[key] = dict(values)


@dataclass
class CapturedMessage:
    """One message of a capture, with its channel and schema records."""

    topic: str
    schema: Any
    channel: Any
    message: Any


def iter_capture_messages(path: str | os.PathLike[str], topics: Iterable[str] | None = None,
                          *, state: dict[str, Any] | None = None) -> Iterator[CapturedMessage]:
    """The messages of ``topics`` (default: all), in log time order for a finished file,
    in file order for an unfinished one. ``state``, if given, gets ``finished`` and, for
    an unfinished file once iterated, ``damage`` and ``readable_bytes``."""
    from mcap.reader import SeekingReader
    from mcap.records import Message

    wanted = None if topics is None else set(topics)
    info = state if state is not None else {}
    with _open(path) as fh:
        summary = _summary(fh)
        info["finished"] = summary is not None
        if summary is not None and summary.chunk_indexes:
            fh.seek(0)
            reader = SeekingReader(fh)
            for schema, channel, message in reader.iter_messages(topics=wanted):
                yield CapturedMessage(channel.topic, schema, channel, message)
            return
        salvaged = _Salvaged()
        for record in _salvage(fh, salvaged):
            if not isinstance(record, Message):
                continue
            known = salvaged.channels.get(record.channel_id)
            if known is None or (wanted is not None and known.topic not in wanted):
                continue
            yield CapturedMessage(known.topic, salvaged.schemas.get(known.schema_id), known,
                                  record)
        info["damage"], info["readable_bytes"] = salvaged.damage, salvaged.readable_bytes


class MessageDecoder:
    """Decodes captured messages to JSON values (one decoder per schema, cached)."""

    def __init__(self) -> None:
        from mcap_ros2.decoder import DecoderFactory

        self._factory = DecoderFactory()
        self._decoders: dict[tuple[int, str], Callable[[bytes], Any] | None] = {}

    def record(self, captured: CapturedMessage) -> dict[str, Any]:
        """``topic``, ``log_time``, ``publish_time`` (ns), ``sequence``, ``type`` and the
        decoded ``message``; ``data_base64`` and ``decode_error`` when it cannot be decoded."""
        channel, schema, message = captured.channel, captured.schema, captured.message
        out: dict[str, Any] = {
            "topic": captured.topic, "log_time": message.log_time,
            "publish_time": message.publish_time, "sequence": message.sequence,
            "type": schema.name if schema is not None else None,
        }
        try:
            if captured.topic == EVENTS_TOPIC:  # the timeline: its events as recorded
                out["message"] = json_value(event_from_message(channel.message_encoding,
                                                               message.data))
                return out
            decode = self._decoder(channel.message_encoding, schema)
            if decode is None:
                raise ValueError(f"no decoder for encoding {channel.message_encoding!r}"
                                 f" with schema encoding "
                                 f"{schema.encoding if schema is not None else None!r}")
            out["message"] = json_value(decode(message.data))
        except Exception as exc:
            out["data_base64"] = base64.b64encode(message.data).decode()
            out["decode_error"] = f"{type(exc).__name__}: {exc}"
        return out

    def _decoder(self, encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        key = (schema.id if schema is not None else 0, encoding)
        if key not in self._decoders:
            self._decoders[key] = self._factory.decoder_for(encoding, schema)
        return self._decoders[key]


def json_value(value: Any) -> Any:
    """A decoded message as JSON: messages are objects of their fields, ``uint8[]``
    (bytes) is base64, and non-finite floats are the strings ``"NaN"``, ``"Infinity"``,
    ``"-Infinity"`` (as in the protobuf JSON mapping), so every line is strict JSON."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    if isinstance(value, bytes | bytearray | memoryview):
        return base64.b64encode(bytes(value)).decode()
    if isinstance(value, dict):
        return {str(k): json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_value(v) for v in value]
    slots = getattr(type(value), "__slots__", None)
    if slots is not None:  # an mcap-ros2-support message: its slots are the fields
        return {name: json_value(getattr(value, name, None)) for name in slots}
    tolist = getattr(value, "tolist", None)
    if callable(tolist):  # array.array, numpy
        return json_value(tolist())
    return str(value)


# ---------------------------------------------------------------------- recovery


@dataclass
class RecoveryResult:
    """What :func:`recover_capture` wrote."""

    source_finished: bool
    messages: int
    channels: int
    source_bytes: int
    readable_bytes: int
    damage: str | None


def recover_capture(source: str | os.PathLike[str],
                    target: str | os.PathLike[str]) -> RecoveryResult:
    """Write to ``target`` a finished MCAP file holding every readable record of ``source``.

    For a file whose writer was killed: every complete, CRC-valid chunk up to the first
    damaged record (at most the last second of a capture is lost). A metadata record
    ``faultplane_recovery`` says what was read. ``target`` must not exist.
    """
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    source, target = Path(source), Path(target)
    if target.exists() or target.is_symlink():
        raise CaptureFileError(f"{target} exists: give a new file to write the recovered "
                               f"capture to")
    with _open(source) as fh:
        size = fh.seek(0, os.SEEK_END)
        finished = _summary(fh) is not None
        state = _Salvaged()
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        messages = 0
        written = False
        try:
            with open(target, "xb") as out:
                writer: Any = Writer(out, compression=CompressionType.ZSTD)
                for record in _salvage(fh, state):
                    if not written:
                        header = state.header
                        writer.start(profile=header.profile if header else "",
                                     library=header.library if header else "")
                        written = True
                    if isinstance(record, Schema) and record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data)
                    elif isinstance(record, Channel) and record.id not in channel_ids:
                        if record.schema_id != 0 and record.schema_id not in schema_ids:
                            continue  # its schema was lost
                        channel_ids[record.id] = writer.register_channel(
                            record.topic, record.message_encoding,
                            schema_ids.get(record.schema_id, 0), dict(record.metadata))
                    elif isinstance(record, Message) and record.channel_id in channel_ids:
                        writer.add_message(channel_ids[record.channel_id],
                                           log_time=record.log_time, data=record.data,
                                           publish_time=record.publish_time,
                                           sequence=record.sequence)
                        messages += 1
                    elif isinstance(record, Metadata):
                        writer.add_metadata(record.name, dict(record.metadata))
                    elif isinstance(record, Attachment):
                        writer.add_attachment(record.create_time, record.log_time,
                                              record.name, record.media_type, record.data)
                if state.header is None:
                    raise CaptureFileError(f"{source} has no readable MCAP header")
                writer.add_metadata(RECOVERY_METADATA_NAME, {
                    "source": str(source), "source_bytes": str(size),
                    "readable_bytes": str(state.readable_bytes),
                    "source_finished": json.dumps(finished),
                    "damage": state.damage or "",
                })
                writer.finish()
        except BaseException:
            with contextlib.suppress(OSError):
                target.unlink()
            raise
    return RecoveryResult(source_finished=finished, messages=messages,
                          channels=len(channel_ids), source_bytes=size,
                          readable_bytes=state.readable_bytes, damage=state.damage)


# ---------------------------------------------------------------------- the timeline


def describe_event(event: dict[str, Any]) -> str:
    """One line saying what a timeline event (``/faultplane/events``) records."""
    kind = str(event.get("event", "?"))
    describe = EVENT_DESCRIPTIONS.get(kind)
    if describe is not None:
        try:
            return describe(event)
        except (KeyError, TypeError, ValueError, AttributeError):
            pass  # an event of an unexpected shape: show its fields as they are
    rest = {k: v for k, v in event.items() if k not in ("event", "time", "seq")}
    return " ".join(f"{k}={_short(v)}" for k, v in sorted(rest.items()))


def _short(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True)


def fault_text(event: dict[str, Any]) -> str:
    """``drop /scan rate=0.3 seed=7``: a fault's kind, topic and public parameters."""
    params = {k: v for k, v in (event.get("params") or {}).items()
              if k not in protocol.INTERNAL_PARAMS}
    if event.get("seed") is not None and "seed" not in params:
        params["seed"] = event["seed"]
    text = f"{event.get('kind', '?')} {event.get('topic', '?')}"
    if params:
        text += " " + " ".join(f"{k}={_short(v)}" for k, v in params.items())
    return text


def _placement(event: dict[str, Any]) -> str:
    placement = event.get("placement")
    return {"publisher": " at the publishers", "subscriber": " at the subscribers",
            "server": " at the servers", "client": " at the clients"}.get(
        str(placement), "")


def _agents(event: dict[str, Any]) -> str:
    agents = event.get("agents")
    return f", {len(agents)} agent(s)" if isinstance(agents, list) else ""


def _counters(event: dict[str, Any]) -> str:
    counters = event.get("counters") or {}
    shown = [f"{k} {v}" for k, v in counters.items() if v or k == "seen"]
    return ": " + ", ".join(shown) if shown else ""


def _nodes(event: dict[str, Any]) -> str:
    nodes = event.get("nodes") or []
    return " " + " ".join(nodes) if nodes else ""


def _exit(event: dict[str, Any]) -> str:
    if event.get("signal") is not None:
        how = f"killed by signal {event['signal']}"
    else:
        how = f"exit status {event.get('returncode')}"
    return f"{event['name']} exited: pid {event['pid']}, {how}" + (
        " (escalated to SIGKILL)" if event.get("escalated") else "")


# One line per event kind for `capture info` (a kind not here: its fields as they are).
EVENT_DESCRIPTIONS: dict[str, Callable[[dict[str, Any]], str]] = {
    "capture_started": lambda e: (
        f"capture started: "
        f"{'all topics' if e.get('topics') is None else ' '.join(e['topics']) or 'no topic'}"
        f", {e.get('active_faults', 0)} fault(s) already active"),
    "fault_active": lambda e: f"{fault_text(e)} already active{_placement(e)}",
    "agent_present": lambda e: f"agent {e['agent']} (pid {e['pid']}){_nodes(e)}",
    "capture_topic": lambda e: (
        f"recording {e['topic']} ({e.get('type')}, {e.get('reliability')}, "
        f"{e.get('durability')}, {e.get('publishers')} publisher(s))"),
    "fault_installed": lambda e: f"{fault_text(e)} installed{_placement(e)}{_agents(e)}",
    "fault_moved": lambda e: (f"{fault_text(e)} moved{_placement(e)} "
                              f"(generation {e.get('generation')})"),
    "fault_removed": lambda e: f"{fault_text(e)} removed{_counters(e)}",
    "node_kill": lambda e: (f"kill {e['name']}: {e.get('signal_name') or e.get('signal')} "
                            f"to pid {e['pid']} (found by {e.get('source')})"),
    "node_exit": _exit,
    "node_respawn": lambda e: (
        f"{e['name']} respawned: pid {e['pid']} (was {e.get('old_pid')}), "
        f"{float(e['latency']):.3f} s after the exit"),
    "agent_joined": lambda e: f"agent joined: {e['agent']} (pid {e['pid']}){_nodes(e)}",
    "agent_lost": lambda e: f"agent lost: {e['agent']} (pid {e['pid']}){_nodes(e)}",
    "process_started": lambda e: (f"process {e['name']} started: pid {e['pid']}"
                                  f" (run {e.get('run')})"),
    "process_exited": lambda e: (f"process {e['name']} exited: pid {e['pid']}, "
                                 f"exit status {e.get('returncode')}"),
    "delay_overflow": lambda e: (f"delay overflow on {e['topic']} in pid {e.get('pid')}: "
                                 f"held messages dropped"),
    "mutator_error": lambda e: (f"mutator error on {e['topic']} in pid {e.get('pid')}: "
                                f"{e.get('error')}"),
    "capture_tap": lambda e: (
        f"published-stream tap {'on' if e.get('enable') else 'off'}: "
        f"{len(e.get('agents') or [])} agent(s)"
        + (f", missing {e['missing']}" if e.get("missing") else "")
        + (f", refused {e['refused']}" if e.get("refused") else "")
        + (f", dropped {e['dropped']}" if e.get("dropped") else "")),
    "capture_warning": lambda e: f"warning: {e.get('topic')}: {e.get('error')}",
    "capture_stopped": lambda e: (
        "capture stopped" + (f" by {e['exception']}" if e.get("exception") else "")),
}


# ---------------------------------------------------------------------- command line


def add_capture_parser(add_parser: Any) -> None:
    """Add ``capture info|cat|recover`` with the ``faultplane`` subparsers' ``add_parser``."""
    capture = add_parser("capture", help="read a capture (.mcap) file: info, cat, "
                                                  "recover")
    capture.set_defaults(func=_needs_action)
    actions = capture.add_subparsers(dest="capture_action", parser_class=type(capture))
    info = actions.add_parser("info", help="channels, counts, metadata and the fault timeline")
    info.add_argument("file", help="the .mcap file")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(func=cmd_info)
    cat = actions.add_parser("cat", help="the messages, decoded, as JSON lines")
    cat.add_argument("file", help="the .mcap file")
    cat.add_argument("--topic", action="append", metavar="TOPIC",
                     help="only this channel (repeatable; /faultplane/events: the timeline)")
    cat.add_argument("--limit", type=int, metavar="N", help="at most N messages")
    cat.set_defaults(func=cmd_cat)
    recover = actions.add_parser("recover", help="a finished copy of a file whose writer "
                                                 "was killed")
    recover.add_argument("file", help="the damaged .mcap file")
    recover.add_argument("output", help="the file to write (must not exist)")
    recover.set_defaults(func=cmd_recover)


def _needs_action(args: argparse.Namespace) -> int:
    raise UsageError("capture needs an action: info, cat or recover (see capture --help)")


def _iso(ns: int | None) -> str:
    if ns is None:
        return "-"
    seconds = ns / 1e9
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(seconds)) + \
        f".{int(ns % 1_000_000_000) // 1_000_000:03d}Z"


def _size(count: int) -> str:
    value = float(count)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")  # pragma: no cover


def _inspect_or_usage(path: str) -> CaptureInfo:
    try:
        return inspect_capture(path)
    except CaptureFileError as exc:
        raise UsageError(str(exc)) from None


def _reader_may_stop(command: Callable[[argparse.Namespace], int]
                     ) -> Callable[[argparse.Namespace], int]:
    """``| head``: a reader that closed the pipe has what it wanted (exit status 0)."""
    def run(args: argparse.Namespace) -> int:
        try:
            status = command(args)
            sys.stdout.flush()
            return status
        except BrokenPipeError:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())  # the interpreter's last flush is moot
            return 0
    return run


@_reader_may_stop
def cmd_info(args: argparse.Namespace) -> int:
    info = _inspect_or_usage(args.file)
    if args.json:
        print(json.dumps(info.to_json(), indent=2, sort_keys=True))
        return 0
    state = "finished" if info.finished else "NOT finished (the writer did not close it)"
    print(f"{info.path}: {_size(info.size)}, {state}; profile {info.profile or '-'}, "
          f"library {info.library or '-'}")
    if not info.finished:
        print(f"  readable: the first {info.readable_bytes} of {info.size} bytes"
              + (f"; {info.damage}" if info.damage else ""))
        print(f"  `faultplane capture recover {info.path} OUT` writes a finished copy")
    span = "" if info.start_ns is None or info.end_ns is None else \
        f" ({(info.end_ns - info.start_ns) / 1e9:.3f} s)"
    print(f"time:     {_iso(info.start_ns)} .. {_iso(info.end_ns)}{span}")
    print(f"messages: {info.messages} on {len(info.channels)} channels")
    width = max([len(c.topic) for c in info.channels] + [5])
    print(f"  {'topic':<{width}}  {'messages':>8}  {'encoding':<8}  schema")
    for c in info.channels:
        schema = f"{c.schema} ({c.schema_encoding})" if c.schema else "- (schemaless)"
        print(f"  {c.topic:<{width}}  {c.messages:>8}  {c.message_encoding:<8}  {schema}")
    for name, values in info.metadata.items():
        print(f"metadata {name}:")
        key_width = max([len(k) for k in values] + [1])
        for key, value in values.items():
            print(f"  {key:<{key_width}}  {value}")
    if info.attachments:
        print(f"attachments: {', '.join(info.attachments)}")
    if METADATA_NAME not in info.metadata and not info.finished:
        print(f"metadata {METADATA_NAME}: none (it is written when the capture finishes)")
    origin = next((float(e["time"]) for e in info.events
                   if isinstance(e.get("time"), int | float)), 0.0)
    print(f"timeline ({len(info.events)} events on {EVENTS_TOPIC}):")
    kind_width = max([len(str(e.get("event", ""))) for e in info.events] + [5])
    for event in info.events:
        stamp = event.get("time")
        offset = f"{float(stamp) - origin:+9.3f} s" if isinstance(stamp, int | float) \
            else " " * 11
        print(f"  {offset}  {event.get('event', '?')!s:<{kind_width}}  "
              f"{describe_event(event)}")
    return 0


@_reader_may_stop
def cmd_cat(args: argparse.Namespace) -> int:
    if args.limit is not None and args.limit < 1:
        raise UsageError(f"--limit must be at least 1, got {args.limit}")
    if args.topic:
        known = [c.topic for c in _inspect_or_usage(args.file).channels]
        unknown = [t for t in args.topic if t not in known]
        if unknown:
            raise UsageError(f"{args.file} has no channel {', '.join(unknown)}; its channels: "
                             f"{', '.join(known) or 'none'}")
    decoder = MessageDecoder()
    state: dict[str, Any] = {}
    printed = 0
    try:
        for captured in iter_capture_messages(args.file, args.topic, state=state):
            if args.limit is not None and printed >= args.limit:
                break
            print(json.dumps(decoder.record(captured), allow_nan=False, ensure_ascii=False))
            printed += 1
    except CaptureFileError as exc:
        raise UsageError(str(exc)) from None
    if state.get("damage") and (args.limit is None or printed < args.limit):
        print(f"faultplane: {args.file} is not finished: {state['damage']}; messages after "
              f"byte {state.get('readable_bytes')} are lost", file=sys.stderr)
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    if Path(args.file).resolve() == Path(args.output).resolve():
        raise UsageError("recover writes a new file: give an output other than the input")
    try:
        result = recover_capture(args.file, args.output)
    except CaptureFileError as exc:
        raise UsageError(str(exc)) from None
    if result.source_finished:
        print(f"{args.file} was finished: {args.output} is a copy of it "
              f"({result.messages} messages on {result.channels} channels)")
    else:
        lost = result.source_bytes - result.readable_bytes
        print(f"recovered {result.messages} messages on {result.channels} channels from "
              f"the first {result.readable_bytes} of {result.source_bytes} bytes of "
              f"{args.file} into {args.output}"
              + (f"; lost {lost} bytes: {result.damage}" if result.damage else ""))
    return 0
