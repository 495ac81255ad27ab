"""mcap_capture: record what the graph's subscribers saw, and the fault timeline, to MCAP.

::

    with mcap_capture() as cap:                  # cap.path: the .mcap file
        with drop_messages("/scan", 0.3, seed=7):
            ...

The file holds one ``cdr`` channel per recorded topic (``ros2msg`` schemas with the full
concatenated definition, see :mod:`faultplane.msgdefs`), the timeline channel
``/faultplane/events`` (JSON, one message per event) and a ``faultplane`` metadata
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
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import itertools
import json
import logging
import os
import queue
import re
import secrets
import socket
import tempfile
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from faultplane_agent import __version__, protocol

from .coordinator import Coordinator, resolve_coordinator
from .events import (
    EVENT_NAMES,
    AgentJoined,
    AgentPresent,
    CaptureQosMismatch,
    CaptureStarted,
    CaptureStopped,
    CaptureTap,
    CaptureTopic,
    CaptureWarning,
    Event,
    FaultActive,
)
from .msgdefs import DefinitionNotFound, message_definition, schema_name, split_type
from .names import validate_topic_name

log = logging.getLogger("faultplane.capture")

EVENTS_TOPIC = "/faultplane/events"
PUBLISHED_PREFIX = "/faultplane/published"
EVENTS_SCHEMA_NAME = "faultplane/Event"
METADATA_NAME = "faultplane"
RECORDER_NODE_PREFIX = "faultplane_capture"
JUNIT_PROPERTY = "faultplane_capture"

QOS_DEPTH = 10000  # a cap on the backlog, not an allocation: 10 s at 1 kHz
DISCOVERY_PERIOD_S = 0.1
FLUSH_PERIOD_S = 1.0
MATCH_TIMEOUT_S = 3.0
RECENT_KEYS = 10000  # per topic with several subscriptions: 10 s of keys at 1 kHz
HOLD_S = 1.0  # what only a relaxed subscription got waits this long for the primary's copy
COMPRESSIONS = ("zstd", "lz4", "none")

# The timeline's JSON schema (draft 2020-12). Every event has ``event``, ``time`` and
# ``seq``; the other properties depend on the event (see docs/capture.md).
EVENT_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "https://faultplane.dev/schemas/event.json",
    "title": "faultplane/Event",
    "description": "One event of a faultplane run's timeline.",
    "type": "object",
    "required": ["event", "time", "seq"],
    "properties": {
        "event": {"type": "string", "description": ", ".join(EVENT_NAMES) + ", ..."},
        "time": {"type": "number", "description": "unix time of the event, seconds"},
        "seq": {"type": "integer", "description": "order of the event in this capture"},
        "fault_id": {"type": "string"},
        "kind": {"type": "string", "description": "drop, delay, corrupt, kill, ..."},
        "topic": {"type": "string"},
        "params": {"type": "object"},
        "seed": {"type": ["integer", "null"]},
        "placement": {"type": "string", "enum": ["publisher", "subscriber"]},
        "agents": {"type": "array", "items": {"type": "string"}},
        "requested_at": {"type": "number"},
        "counters": {"type": "object", "additionalProperties": {"type": "integer"}},
        "agent": {"type": "string"},
        "pid": {"type": "integer"},
        "nodes": {"type": "array", "items": {"type": "string"}},
        "node": {"type": "string"},
        "name": {"type": "string"},
        "returncode": {"type": ["integer", "null"]},
        "error": {"type": "string"},
    },
    "additionalProperties": True,
}

_counter = itertools.count(1)
_registry_lock = threading.Lock()
_unreported: list[Capture] = []
_writing: dict[tuple[int, int], Path] = {}  # (st_dev, st_ino) -> path, captures open here


class CaptureError(RuntimeError):
    """The capture could not write its file: raised at entry when the file is already being
    written by another capture (of this process or another), at exit when writing failed
    (unless the block itself raised)."""


# ---------------------------------------------------------------------- one writer per file


def _claim_file(path: Path) -> IO[bytes]:
    """Open ``path`` for writing, empty, holding an exclusive ``flock`` until it is closed.

    The lock is on the file (any name or link of it), per open file description: a second
    capture to the same file is refused whether it runs in this process, in a thread or
    in another process (pytest-xdist workers, two runs); the registry of this process's
    files also covers file systems that emulate ``flock`` per process. The file is
    emptied only once the lock is held, so a refused capture leaves the other's file
    untouched.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    key: tuple[int, int] | None = None
    try:
        info = os.fstat(fd)
        with _registry_lock:
            holder = _writing.get((info.st_dev, info.st_ino))
            writer = f"the capture to {holder} in this process" if holder else None
            if writer is None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError as exc:
                    if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                        raise
                    writer = "a capture in another process"
                else:
                    key = (info.st_dev, info.st_ino)
                    _writing[key] = path
        if writer is not None:
            raise CaptureError(f"faultplane capture {path}: the file is already being "
                               f"written by {writer}; two captures cannot share a file "
                               "(give each its own path)")
        os.ftruncate(fd, 0)
        return open(fd, "wb", closefd=True)  # closed by _finish
    except BaseException:
        if key is not None:
            with _registry_lock:
                _writing.pop(key, None)
        os.close(fd)
        raise


def _release_file(fh: IO[bytes]) -> None:
    """Forget ``fh``'s file as written here (its lock goes with its descriptor)."""
    with contextlib.suppress(OSError, ValueError):
        info = os.fstat(fh.fileno())
        with _registry_lock:
            _writing.pop((info.st_dev, info.st_ino), None)


# ---------------------------------------------------------------------- pytest glue


def current_test_id() -> str | None:
    """The pytest node id of the running test (from ``PYTEST_CURRENT_TEST``), or None."""
    value = os.environ.get("PYTEST_CURRENT_TEST")
    if not value:
        return None
    return value.rsplit(" (", 1)[0] if value.endswith(")") else value


def take_all_captures() -> list[Capture]:
    """Every capture not handed out yet (their tests never reported: an interruption)."""
    with _registry_lock:
        mine = list(_unreported)
        _unreported.clear()
    return mine


def has_captures(test_id: str) -> bool:
    """Whether captures started under ``test_id`` wait to be handed out."""
    with _registry_lock:
        return any(c.test_id == test_id for c in _unreported)


def take_captures(test_id: str) -> list[Capture]:
    """Captures started under ``test_id`` not handed out yet (for the pytest plugin)."""
    with _registry_lock:
        mine = [c for c in _unreported if c.test_id == test_id]
        _unreported[:] = [c for c in _unreported if c.test_id != test_id]
    return mine


# ---------------------------------------------------------------------- the handle


class Capture:
    """What ``with mcap_capture(...) as cap:`` binds.

    ``path`` is the MCAP file. ``counts`` (messages written per topic), ``topics``
    (recorded topic -> type) and ``events`` (the timeline so far) are live while the
    block is open and final after it; ``finished`` is True once the file is complete.
    """

    def __init__(self, path: Path, session_id: str, test_id: str | None) -> None:
        self.path = path
        self.session_id = session_id
        self.test_id = test_id
        self.started_at: float | None = None
        self.stopped_at: float | None = None
        self.finished = False
        self.error: str | None = None
        self.recorder_node = ""
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._topics: dict[str, str] = {}
        self._skipped: dict[str, str] = {}
        self._counts: dict[str, int] = {}
        self._events: list[dict[str, Any]] = []
        self._seeds: list[int] = []

    @property
    def topics(self) -> dict[str, str]:
        """Recorded topics and their types (``std_msgs/msg/String``)."""
        with self._lock:
            return dict(self._topics)

    @property
    def skipped(self) -> dict[str, str]:
        """Topics that could not be recorded, and why (e.g. no message definition)."""
        with self._lock:
            return dict(self._skipped)

    @property
    def counts(self) -> dict[str, int]:
        """Messages written to the file per topic (``/faultplane/events`` included)."""
        with self._lock:
            return dict(self._counts)

    def count(self, topic: str) -> int:
        """Messages written so far on ``topic``."""
        with self._lock:
            return self._counts.get(topic, 0)

    @property
    def events(self) -> list[dict[str, Any]]:
        """The timeline events recorded so far, as written to ``/faultplane/events``."""
        with self._lock:
            return list(self._events)

    @property
    def seeds(self) -> list[int]:
        """The seeds of the faults seen during the capture, in order of appearance."""
        with self._lock:
            return list(self._seeds)

    def wait_for(self, topic: str, count: int = 1, timeout: float = 10.0) -> bool:
        """Wait until at least ``count`` messages of ``topic`` are written; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._counts.get(topic, 0) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.finished or self.error is not None:
                    return self._counts.get(topic, 0) >= count
                self._cond.wait(remaining)
            return True

    def __repr__(self) -> str:
        state = "finished" if self.finished else "recording"
        return f"<Capture {self.path} {state} topics={sorted(self.topics)}>"

    # -- filled by the recorder
    def _fail(self, error: str) -> None:
        with self._cond:
            if self.error is None:
                self.error = error
            self._cond.notify_all()

    def _set_final_counts(self, stopped: dict[str, Any], events_topic: str) -> None:
        """Put the file's final counts, ``stopped`` itself included, into it."""
        with self._lock:
            counts = dict(self._counts)
            counts[events_topic] = counts.get(events_topic, 0) + 1
            stopped["counts"] = counts

    def _add_count(self, topic: str) -> None:
        with self._cond:
            self._counts[topic] = self._counts.get(topic, 0) + 1
            self._cond.notify_all()

    def _add_event(self, record: dict[str, Any]) -> None:
        with self._lock:
            self._events.append(record)
            seed = record.get("seed")
            if isinstance(seed, int) and not isinstance(seed, bool) and \
                    seed not in self._seeds:
                self._seeds.append(seed)


# ---------------------------------------------------------------------- the block


_STOP = object()


@dataclass
class _TopicRecording:
    """One recorded topic and its subscriptions: the one chosen at discovery (the
    primary) and, when publishers with an incompatible QoS join, more relaxed ones next
    to it. With more than one, a message may arrive once per subscription; it is
    written once, by its key (the publisher's source timestamp and sequence number).
    What only a relaxed subscription delivered is held ``HOLD_S`` first: if the primary
    delivers it too (a reliable repair, later), the primary's copy is written, so a
    compatible publisher's messages stay in the order a subscriber with the primary's
    QoS saw them.

    Touched only by the recording thread (callbacks and discovery run there).
    """

    msg_type: Any
    remember: bool = False  # remember keys from the start (see _subscribe)
    subscriptions: list[Any] = field(default_factory=list)
    qos: list[Any] = field(default_factory=list)  # of each subscription
    incompatible: set[str] = field(default_factory=set)  # policies reported since the last
    recent: deque[tuple[int, int]] = field(default_factory=deque)
    recent_keys: set[tuple[int, int]] = field(default_factory=set)
    held: dict[tuple[int, int], tuple[float, tuple[Any, ...]]] = field(default_factory=dict)

    def deduplicating(self) -> bool:
        return self.remember or len(self.subscriptions) > 1

    def accept(self, primary: bool, key: tuple[int, int], item: tuple[Any, ...],
               put: Any) -> None:
        """Write ``item`` (via ``put``), hold it, or drop it as a copy."""
        if primary:
            if self.held.pop(key, None) is not None:
                put(item)  # a relaxed subscription had it first: this copy is written
            elif self._remember(key):
                put(item)
        elif self._remember(key):
            self.held[key] = (time.monotonic() + HOLD_S, item)

    def release(self, put: Any, everything: bool = False) -> None:
        """Write the held messages whose time is up (all of them with ``everything``)."""
        now = time.monotonic()
        while self.held:
            key, (due, item) = next(iter(self.held.items()))  # held in arrival order
            if due > now and not everything:
                return
            del self.held[key]
            put(item)

    def _remember(self, key: tuple[int, int]) -> bool:
        """False for a key seen already; else remember it (the last RECENT_KEYS)."""
        if key in self.recent_keys:
            return False
        self.recent_keys.add(key)
        self.recent.append(key)
        if len(self.recent) > RECENT_KEYS:
            self.recent_keys.discard(self.recent.popleft())
        return True


class CaptureBlock:
    """The ``with`` block :func:`mcap_capture` returns (entered once)."""

    def __init__(self, path: str | os.PathLike[str] | None, topics: Iterable[str] | None, *,
                 coordinator: Coordinator | None, include_published: bool, qos_depth: int,
                 compression: str, event_schema: bool, match_timeout: float) -> None:
        if isinstance(topics, str):
            raise TypeError("topics must be a list of topic names, not a str")
        self._topics = None if topics is None else [validate_topic_name(t) for t in topics]
        if isinstance(qos_depth, bool) or not isinstance(qos_depth, int) or qos_depth < 1:
            raise ValueError(f"qos_depth must be a positive int, got {qos_depth!r}")
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        if not match_timeout >= 0:
            raise ValueError(f"match_timeout must be >= 0, got {match_timeout!r}")
        if not isinstance(include_published, bool):
            raise TypeError("include_published must be a bool")
        self._include_published = include_published
        self._tap_id = secrets.token_hex(8)
        self._tap_subscriber: Any = None
        self._tap_thread: threading.Thread | None = None
        self._tap_frames: dict[str, int] = {}
        self._tap_channels: set[str] = set()
        self._tap_last = 0.0
        self._tap_joiners: list[threading.Thread] = []
        self._requested_path = Path(path) if path is not None else None
        self._requested_coordinator = coordinator
        self._qos_depth = qos_depth
        self._compression = compression
        self._event_schema = event_schema
        self._match_timeout = match_timeout
        self._entered = False
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._recordings: dict[str, _TopicRecording] = {}
        self._held: list[_TopicRecording] = []  # those with relaxed subscriptions
        self._fault_info: dict[str, dict[str, Any]] = {}
        self._event_seq = itertools.count(1)
        self._seq_lock = threading.Lock()
        self._timeline_closed = False
        self._node: Any = None
        self._executor: Any = None
        self._spin_thread: threading.Thread | None = None
        self._writer_thread: threading.Thread | None = None
        self._file: IO[bytes] | None = None
        self._writer: Any = None
        self.capture: Capture | None = None

    # ------------------------------------------------------------------ entry
    def __enter__(self) -> Capture:
        if self._entered:
            raise RuntimeError("a capture block can be entered only once")
        self._entered = True
        coord = self._coord = resolve_coordinator(self._requested_coordinator)
        test_id = current_test_id()
        path = self._requested_path or _default_path(coord, test_id)
        path.parent.mkdir(parents=True, exist_ok=True)
        cap = self.capture = Capture(path, coord.session_id, test_id)
        try:
            self._open_writer(path)
            cap.started_at = time.time()
            coord.events.subscribe(self._on_event)
            self._write_start_events(coord)
            self._writer_thread = threading.Thread(target=self._write_loop,
                                                   name="faultplane-capture-writer",
                                                   daemon=True)
            self._writer_thread.start()
            self._start_recorder(coord)
            if self._include_published:
                self._start_tap(coord)
        except BaseException:
            self._close(None)
            raise
        if test_id is not None:
            with _registry_lock:
                _unreported.append(cap)
        log.info("faultplane: capturing to %s", path)
        return cap

    def _open_writer(self, path: Path) -> None:
        from mcap.writer import CompressionType, Writer

        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}[self._compression]
        self._file = _claim_file(path)
        self._writer = Writer(self._file, compression=compression)
        self._writer.start(profile="ros2", library=f"faultplane/{__version__}")
        schema_id = 0
        metadata = {"faultplane_schema": EVENTS_SCHEMA_NAME,
                    "jsonschema": json.dumps(EVENT_JSON_SCHEMA, separators=(",", ":"))}
        if self._event_schema:
            schema_id = self._writer.register_schema(
                EVENTS_SCHEMA_NAME, "jsonschema", json.dumps(EVENT_JSON_SCHEMA).encode())
        self._events_channel = self._writer.register_channel(EVENTS_TOPIC, "json", schema_id,
                                                             metadata)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}

    def _write_start_events(self, coord: Coordinator) -> None:
        assert self.capture is not None
        now = time.time()
        active = coord.active_faults()
        self._record(CaptureStarted(time=now, path=str(self.capture.path),
                                    session=coord.session_id, test_id=self.capture.test_id,
                                    topics=self._topics, active_faults=len(active)))
        for spec in active:  # faults opened before the capture: their seeds matter too
            self._record(FaultActive(time=now, fault_id=spec.fault_id, kind=spec.kind,
                                     topic=spec.topic, params=dict(spec.params),
                                     placement=spec.placement))
        for agent in coord.agents():
            self._record(AgentPresent(time=now, agent=agent.agent_id, pid=agent.pid,
                                      nodes=list(agent.nodes)))

    # ------------------------------------------------------------------ recorder node
    def _start_recorder(self, coord: Coordinator) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        assert self.capture is not None
        graph_node = coord.graph.node
        context = graph_node.context
        name = f"{RECORDER_NODE_PREFIX}_{coord.session_id}_{next(_counter)}"
        self._node = rclpy.create_node(name, context=context, enable_rosout=False,
                                       start_parameter_services=False)
        self.capture.recorder_node = "/" + name
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self._node)
        self._discover()
        self._wait_matched(list(self._recordings))
        self._spin_thread = threading.Thread(target=self._spin_loop,
                                             name="faultplane-capture-spin", daemon=True)
        self._spin_thread.start()

    def _spin_loop(self) -> None:
        try:
            self._spin()
        finally:  # what relaxed subscriptions hold goes in before capture_stopped
            for recording in list(self._recordings.values()):
                recording.release(self._queue.put, everything=True)

    def _spin(self) -> None:
        next_discovery = time.monotonic() + DISCOVERY_PERIOD_S
        while not self._stop.is_set():
            try:
                self._executor.spin_once(timeout_sec=0.05)
            except Exception:
                if self._stop.is_set():
                    return
                if not self._node.context.ok():  # the coordinator stopped under us
                    log.warning("faultplane capture: the coordinator stopped while "
                                "%s was recording", self.capture.path if self.capture else "")
                    return
                log.exception("faultplane capture: a recording callback failed")
            for recording in self._held:
                recording.release(self._queue.put)
            now = time.monotonic()
            if now >= next_discovery:
                next_discovery = now + DISCOVERY_PERIOD_S
                try:
                    self._discover()
                    self._review_subscriptions()
                except Exception:
                    if not self._stop.is_set():
                        log.exception("faultplane capture: topic discovery failed")

    def _own_publisher(self, info: Any) -> bool:
        name = str(info.node_name)
        return name.startswith("_faultplane") or name.startswith(RECORDER_NODE_PREFIX)

    def _discover(self) -> None:
        """Subscribe to every wanted topic that has a publisher and is not recorded yet."""
        assert self.capture is not None
        node = self._node
        skipped = self.capture.skipped
        for topic, types in node.get_topic_names_and_types():
            if topic in self._recordings or topic in skipped:
                continue
            if self._topics is not None:
                if topic not in self._topics:
                    continue
            elif _hidden(topic) or topic.startswith("/faultplane/"):
                continue
            publishers = self._publishers(topic)
            if not publishers:
                continue
            self._subscribe(topic, list(types), publishers)

    def _subscribe(self, topic: str, types: list[str], publishers: list[Any]) -> None:
        import importlib

        assert self.capture is not None
        type_name = types[0]
        if len(types) > 1:
            self._warn(topic, f"{topic} has several types {types}: recording {type_name}")
        try:
            package, name = split_type(type_name)
            definition = message_definition(type_name)
            msg_type = getattr(importlib.import_module(f"{package}.msg"), name)
        except (DefinitionNotFound, ValueError, ImportError, AttributeError) as exc:
            self._skip(topic, f"{type_name}: {exc}")
            return
        qos = self._qos_for(publishers)
        self._queue.put(("channel", topic, schema_name(type_name), definition, qos))
        from rclpy.qos import DurabilityPolicy

        # A latched topic's stored history comes again to any later latched subscription:
        # remember its keys from the start, to write each message once (such topics are
        # rarely fast).
        recording = self._recordings[topic] = _TopicRecording(
            msg_type, remember=qos.durability == DurabilityPolicy.TRANSIENT_LOCAL)
        self._open_subscription(topic, recording, qos)
        with self.capture._lock:
            self.capture._topics[topic] = schema_name(type_name)
        self._record(CaptureTopic(topic=topic, type=schema_name(type_name),
                                  publishers=len(publishers),
                                  reliability=qos.reliability.name.lower(),
                                  durability=qos.durability.name.lower()))

    def _open_subscription(self, topic: str, recording: _TopicRecording, qos: Any) -> None:
        """Add a subscription with ``qos`` to ``recording`` (the others stay)."""
        from rclpy.event_handler import SubscriptionEventCallbacks
        from rclpy.qos import QoSPolicyKind

        def on_incompatible(event: Any) -> None:
            # Instead of rclpy's default (a console warning): record that publisher too.
            recording.incompatible.add(QoSPolicyKind(event.last_policy_kind).name)

        callback = self._make_callback(topic, recording, not recording.subscriptions)
        recording.subscriptions.append(self._node.create_subscription(
            recording.msg_type, topic, callback, qos, raw=True,
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=on_incompatible)))
        recording.qos.append(qos)
        if len(recording.subscriptions) == 2:
            self._held.append(recording)

    def _review_subscriptions(self) -> None:
        """Record publishers that joined with a QoS a recording subscription does not
        match (a BEST_EFFORT one on a RELIABLE recording, a VOLATILE one on a
        TRANSIENT_LOCAL one) with a second, relaxed subscription next to the first: the
        publishers matched so far keep the QoS chosen for them."""
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        for topic, recording in self._recordings.items():
            if not recording.incompatible:
                continue
            policies, recording.incompatible = sorted(recording.incompatible), set()
            last = recording.qos[-1]
            publishers = self._publishers(topic)
            wanted = self._qos_for(publishers)
            # Relax the most relaxed subscription on what the event names (the graph may
            # not list the new publisher yet) and on what the graph says.
            best_effort = "RELIABILITY" in policies or \
                ReliabilityPolicy.BEST_EFFORT in (last.reliability, wanted.reliability)
            volatile = "DURABILITY" in policies or \
                DurabilityPolicy.VOLATILE in (last.durability, wanted.durability)
            reliability = ReliabilityPolicy.BEST_EFFORT if best_effort \
                else ReliabilityPolicy.RELIABLE
            durability = DurabilityPolicy.VOLATILE if volatile \
                else DurabilityPolicy.TRANSIENT_LOCAL
            if any((q.reliability, q.durability) == (reliability, durability)
                   for q in recording.qos):
                if (last.reliability, last.durability) == \
                        (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE):
                    self._warn(topic, f"a publisher of {topic} offers a QoS incompatible "
                               f"even with best_effort/volatile ({', '.join(policies)}): "
                               "its messages are not recorded")
                continue  # covered already (a late event of an older subscription)
            qos = QoSProfile(history=last.history, depth=last.depth,
                             reliability=reliability,
                             durability=durability)  # type: ignore[no-untyped-call]
            self._open_subscription(topic, recording, qos)
            log.info("faultplane capture: %s: a publisher with an incompatible QoS (%s) "
                     "joined; also recording it %s/%s", topic, ", ".join(policies),
                     reliability.name.lower(), durability.name.lower())
            self._record(CaptureQosMismatch(topic=topic, policies=policies,
                                            publishers=len(publishers),
                                            reliability=reliability.name.lower(),
                                            durability=durability.name.lower(),
                                            subscriptions=len(recording.subscriptions)))

    def _publishers(self, topic: str) -> list[Any]:
        """The graph's publishers of ``topic``, faultplane's and the recorder's excepted."""
        return [i for i in self._node.get_publishers_info_by_topic(topic)
                if not self._own_publisher(i)]

    def _qos_for(self, publishers: list[Any]) -> Any:
        from rclpy.qos import (
            DurabilityPolicy,
            HistoryPolicy,
            QoSProfile,
            ReliabilityPolicy,
        )

        # As rosbag2 does: reliable/transient-local only if every publisher offers it,
        # so the subscription is compatible with all of them.
        profiles = [i.qos_profile for i in publishers]
        reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
        latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self._qos_depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable
            else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
            else DurabilityPolicy.VOLATILE)  # type: ignore[no-untyped-call]

    def _make_callback(self, topic: str, recording: _TopicRecording, primary: bool) -> Any:
        put = self._queue.put
        time_ns = time.time_ns

        def on_message(data: bytes, info: Any) -> None:
            stamp = time_ns()
            source = info.get("source_timestamp") if isinstance(info, dict) else None
            seq = info.get("publication_sequence_number") if isinstance(info, dict) else None
            item = ("msg", topic, data, stamp, int(source) if source else stamp,
                    int(seq) & 0xFFFFFFFF if seq else 0)
            # Several subscriptions (mixed QoS) may each deliver one message: a
            # publisher's (source timestamp, sequence number) identifies it.
            if source and seq and recording.deduplicating():
                recording.accept(primary, (int(source), int(seq)), item, put)
            else:
                put(item)

        return on_message

    def _wait_matched(self, topics: list[str]) -> None:
        """Wait (bounded) until each new subscription matched the graph's publishers."""
        if not topics or self._match_timeout == 0:
            return
        deadline = time.monotonic() + self._match_timeout
        pending = list(topics)
        while pending and time.monotonic() < deadline:
            pending = [t for t in pending
                       if self._recordings[t].subscriptions[0].get_publisher_count() <
                       len(self._publishers(t))]
            if pending:
                self._stop.wait(0.01)
        if pending:
            log.warning("faultplane capture: not matched with every publisher of %s after "
                        "%.1f s; recording anyway", ", ".join(pending), self._match_timeout)

    def _skip(self, topic: str, reason: str) -> None:
        assert self.capture is not None
        with self.capture._lock:
            self.capture._skipped[topic] = reason
        self._warn(topic, f"not recording {topic}: {reason}")

    def _warn(self, topic: str, message: str) -> None:
        log.warning("faultplane capture: %s", message)
        self._record(CaptureWarning(topic=topic, error=message))

    # ------------------------------------------------------------------ published stream
    def _tap_body(self, enable: bool) -> dict[str, Any]:
        return {"tap_id": self._tap_id, "enable": enable, "topics": self._topics}

    def _start_tap(self, coord: Coordinator) -> None:
        """Ask every agent to forward what it publishes (before the faults) to us."""
        import zenoh

        session = coord.control._session
        if session is None:
            raise RuntimeError("the coordinator's control plane is closed")
        self._tap_subscriber = session.declare_subscriber(
            protocol.agent_tap_key(coord.session_id), zenoh.handlers.FifoChannel(8192))
        self._tap_thread = threading.Thread(target=self._tap_loop, args=(coord,),
                                            name="faultplane-capture-tap", daemon=True)
        self._tap_thread.start()
        self._send_tap(coord, True, coord.control.agent_ids())

    def _send_tap(self, coord: Coordinator, enable: bool, agents: set[str]) -> None:
        result = coord.control.command(protocol.CMD_TAP, self._tap_body(enable), agents,
                                       coord.ack_timeout)
        refused = sorted(a for a, ack in result.acks.items() if not ack.get("ok", False))
        self._record(CaptureTap(enable=enable,
                                agents=sorted(a for a in result.acks if a not in refused),
                                missing=sorted(result.missing), refused=refused))
        if enable and (refused or result.missing):
            log.warning("faultplane capture: no published stream from agents %s",
                        ", ".join(refused + sorted(result.missing)))

    def _tap_joiner(self, agent_id: str) -> None:
        coord = self._coord
        if self._stop.is_set() or not coord.started:
            return
        try:
            self._send_tap(coord, True, {agent_id})
        except Exception:
            log.debug("faultplane capture: tap for %s failed", agent_id, exc_info=True)

    def _tap_loop(self, coord: Coordinator) -> None:
        secret, sid = coord._secret, coord.session_id
        receiver = self._tap_subscriber
        warned = False
        while True:
            try:
                sample = receiver.recv()
            except Exception:  # undeclared: the capture is over
                return
            try:
                header, data = protocol.verify_frame(secret, sid, sample.payload.to_bytes())
                agent, number = str(header["agent"]), int(header["n"])
                if number <= self._tap_frames.get(agent, 0):
                    raise protocol.ProtocolError(f"replayed frame {number} of {agent}")
                self._tap_frames[agent] = number
                self._tap_last = time.monotonic()
                self._tap_message(header, data)
            except Exception as exc:
                if not warned:
                    warned = True
                    log.warning("faultplane capture: tapped message refused: %s", exc)

    def _tap_message(self, header: dict[str, Any], data: bytes) -> None:
        topic, type_name = str(header["topic"]), str(header["type"])
        if self._topics is None and (_hidden(topic) or topic.startswith("/faultplane/")):
            return
        channel = PUBLISHED_PREFIX + topic
        if channel not in self._tap_channels:
            try:
                definition = message_definition(type_name)
            except (DefinitionNotFound, ValueError) as exc:
                self._tap_channels.add(channel)
                self._skip(channel, f"{type_name}: {exc}")
                return
            self._tap_channels.add(channel)
            self._queue.put(("channel", channel, schema_name(type_name), definition, None))
        if self.capture is not None and channel in self.capture._skipped:
            return
        stamp = int(header["time_ns"])
        self._queue.put(("msg", channel, data, stamp, stamp, int(header["seq"]) & 0xFFFFFFFF))

    def _stop_tap(self) -> None:
        coord = getattr(self, "_coord", None)
        if self._tap_subscriber is None or coord is None:
            return
        try:
            for joiner in list(self._tap_joiners):  # none may enable after the disable
                joiner.join(coord.ack_timeout + 1.0)
            if coord.started:
                self._send_tap(coord, False, coord.control.agent_ids())
                # The agents flushed before acking; let what is in flight arrive.
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline and \
                        time.monotonic() - self._tap_last < 0.1:
                    self._stop.wait(0.02)
        finally:
            subscriber, self._tap_subscriber = self._tap_subscriber, None
            with contextlib.suppress(Exception):
                subscriber.undeclare()
            if self._tap_thread is not None:
                self._tap_thread.join(2.0)

    # ------------------------------------------------------------------ timeline
    def _on_event(self, event: Event) -> None:
        self._record(event)
        if self._include_published and isinstance(event, AgentJoined) and \
                not self._stop.is_set():
            # A process that joins during the capture gets the tap too (off the
            # control plane's thread, which must not wait for its own answers).
            joiner = threading.Thread(target=self._tap_joiner,
                                      args=(event.agent,),
                                      name="faultplane-capture-tap-join", daemon=True)
            self._tap_joiners.append(joiner)
            joiner.start()

    def _record(self, event: Event) -> None:
        assert self.capture is not None
        with self._seq_lock:  # queued in seq order; nothing after capture_stopped
            if self._timeline_closed:
                log.debug("faultplane capture: %s after capture_stopped, not recorded",
                          event.event_name)
                return
            self._timeline_closed = isinstance(event, CaptureStopped)
            seq = next(self._event_seq)
            record = self._enrich(event.to_dict(), seq)
            self.capture._add_event(record)
            self._queue.put(("event", record))

    def _enrich(self, event: dict[str, Any], seq: int) -> dict[str, Any]:
        record = event
        if not isinstance(record.get("time"), int | float):
            record["time"] = time.time()
        record["seq"] = seq
        fault_id = record.get("fault_id")
        params = record.get("params")
        if isinstance(fault_id, str):
            known = self._fault_info.setdefault(fault_id, {})
            if isinstance(params, dict):
                known["params"] = params
            for key in ("kind", "topic", "placement"):
                if key in record:
                    known[key] = record[key]
            for key, value in known.items():  # e.g. fault_removed lacks params and seed
                record.setdefault(key, value)
        params = record.get("params")
        if "seed" not in record and isinstance(params, dict) and "seed" in params:
            record["seed"] = params["seed"]
        return record

    # ------------------------------------------------------------------ writer thread
    def _write_loop(self) -> None:
        assert self.capture is not None
        cap = self.capture
        writer = self._writer
        last_flush = time.monotonic()
        failed = ended = False
        while True:
            try:
                item = self._queue.get(timeout=FLUSH_PERIOD_S)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            if failed or ended:
                continue  # keep draining, so memory does not grow
            try:
                if item is not None:
                    ended = self._write(writer, cap, item)
                now = time.monotonic()
                if now - last_flush >= FLUSH_PERIOD_S:
                    writer.flush()  # a crash leaves at most a second unrecoverable
                    last_flush = now
            except Exception as exc:
                failed = True
                cap._fail(f"{type(exc).__name__}: {exc}")
                if isinstance(exc, OSError):  # disk full, quota, file size limit: no bug
                    log.error("faultplane capture: writing %s failed: %s; recording "
                              "stopped, the file is incomplete (%d messages written)",
                              cap.path, exc, sum(cap.counts.values()))
                else:
                    log.exception("faultplane capture: writing %s failed", cap.path)

    def _write(self, writer: Any, cap: Capture, item: tuple[Any, ...]) -> bool:
        """Write one queued item; True once it was the last (``capture_stopped``)."""
        kind = item[0]
        if kind == "msg":
            _, topic, data, log_time, publish_time, seq = item
            writer.add_message(self._channels[topic], log_time=log_time, data=data,
                               publish_time=publish_time, sequence=seq)
            cap._add_count(topic)
        elif kind == "event":
            record = item[1]
            last = bool(record.get("event") == CaptureStopped.NAME)
            if last:  # the file's final counts: everything queued before it is written
                cap._set_final_counts(record, EVENTS_TOPIC)
            stamp = int(float(record["time"]) * 1e9)
            data = json.dumps(record, default=str, sort_keys=True).encode()
            writer.add_message(self._events_channel, log_time=stamp, data=data,
                               publish_time=stamp, sequence=int(record["seq"]) & 0xFFFFFFFF)
            cap._add_count(EVENTS_TOPIC)
            return last
        elif kind == "channel":
            _, topic, name, definition, qos = item
            schema_id = self._schemas.get(name)
            if schema_id is None:
                schema_id = self._schemas[name] = writer.register_schema(
                    name, "ros2msg", definition.encode())
            metadata = {"offered_qos_profiles": _qos_yaml(qos)} if qos is not None else {
                "faultplane_published": "true"}
            self._channels[topic] = writer.register_channel(topic, "cdr", schema_id, metadata)
        return False

    # ------------------------------------------------------------------ exit
    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        error = self._close(exc)
        if error is not None and exc_type is None:
            raise CaptureError(f"faultplane capture {self.capture.path if self.capture else ''}"
                               f": {error}")

    def _close(self, exc: BaseException | None) -> str | None:
        """Stop recording, finish the file; the first error, if any (never raises)."""
        cap = self.capture
        errors: list[str] = []
        self._stop.set()
        if self._spin_thread is not None:
            self._spin_thread.join(5.0)
            if self._spin_thread.is_alive():
                errors.append("the recording thread did not stop")
        for step in (self._destroy_recorder, self._stop_tap):
            try:
                step()
            except Exception as e:
                log.debug("faultplane capture: cleanup failed", exc_info=True)
                errors.append(f"{type(e).__name__}: {e}")
        coord = getattr(self, "_coord", None)
        if coord is not None:
            coord.events.unsubscribe(self._on_event)
        opened = self._writer is not None
        stopped_counts: dict[str, int] = {}  # filled in when it is written
        if cap is not None and opened:
            cap.stopped_at = time.time()
            self._record(CaptureStopped(
                time=cap.stopped_at, counts=stopped_counts,
                exception=None if exc is None else f"{type(exc).__name__}: {exc}"[:2000]))
        self._queue.put(_STOP)
        if self._writer_thread is not None:
            self._writer_thread.join()
        if cap is not None and cap.error:
            errors.append(cap.error)
            with cap._lock:  # not written: the handle still says what the file holds
                stopped_counts.update(cap._counts)
        finish_error = self._finish(exc, write=cap is None or cap.error is None)
        if finish_error is not None:
            errors.append(finish_error)
        if cap is not None and opened:
            with cap._cond:
                cap.finished = not errors
                if errors and cap.error is None:
                    cap.error = errors[0]
                cap._cond.notify_all()
            log.info("faultplane: capture %s: %s", cap.path, cap.counts)
        return errors[0] if errors else None

    def _destroy_recorder(self) -> None:
        executor, node = self._executor, self._node
        self._executor = self._node = None
        if node is not None:
            for recording in self._recordings.values():
                for subscription in recording.subscriptions:
                    with contextlib.suppress(Exception):
                        node.destroy_subscription(subscription)
            self._recordings.clear()
        if executor is not None:
            with contextlib.suppress(Exception):
                executor.remove_node(node)
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()

    def _finish(self, exc: BaseException | None, *, write: bool) -> str | None:
        """Write the summary and close the file (only close it when ``write`` is False:
        the writer failed already); the error, logged once, or None."""
        cap, writer, fh = self.capture, self._writer, self._file
        self._writer = self._file = None
        if fh is None:
            return None
        where = cap.path if cap is not None else "the file"
        error: str | None = None
        try:
            if write and writer is not None and cap is not None:
                self._write_summary(writer, cap, exc)
        except OSError as e:  # disk full, quota, file size limit: no bug
            error = f"{type(e).__name__}: {e}"
            log.error("faultplane capture: could not finish %s: %s; the file is incomplete",
                      where, e)
        except Exception as e:
            error = f"{type(e).__name__}: {e}"
            log.exception("faultplane capture: could not finish %s", where)
        finally:
            _release_file(fh)
            try:
                fh.close()  # flushes: a full disk may show only here
            except OSError as e:
                # After an error, what is still buffered cannot be written either.
                if write and error is None:
                    error = f"{type(e).__name__}: {e}"
                    log.error("faultplane capture: could not finish %s: %s; the file is "
                              "incomplete", where, e)
        return error

    def _write_summary(self, writer: Any, cap: Capture, exc: BaseException | None) -> None:
        coord = getattr(self, "_coord", None)
        writer.add_metadata(METADATA_NAME, {
            "faultplane_version": __version__,
            "session_id": cap.session_id,
            "test_id": cap.test_id or "",
            "seeds": json.dumps(cap.seeds),
            "started_at": _iso(cap.started_at),
            "stopped_at": _iso(cap.stopped_at),
            "topics": json.dumps(cap.topics, sort_keys=True),
            "skipped_topics": json.dumps(cap.skipped, sort_keys=True),
            "domain_id": str(getattr(coord, "domain_id", "")),
            "recorder_node": cap.recorder_node,
            "include_published": json.dumps(self._include_published),
            "host": socket.gethostname(),
            "pid": str(os.getpid()),
            "outcome": "ok" if exc is None else f"{type(exc).__name__}: {exc}"[:2000],
        })
        writer.finish()


def mcap_capture(path: str | os.PathLike[str] | None = None,
                 topics: Iterable[str] | None = None, *,
                 coordinator: Coordinator | None = None, include_published: bool = False,
                 qos_depth: int = QOS_DEPTH,
                 compression: str = "zstd", event_schema: bool = False,
                 match_timeout: float = MATCH_TIMEOUT_S) -> CaptureBlock:
    """Record what the graph's subscribers see, and the fault timeline, to an MCAP file.

    Args:
        path: the ``.mcap`` file to write (parents are created). Default: a new file
            under ``<run_dir>/captures/`` when the coordinator keeps its run directory
            (the pytest fixtures do), else under ``<tmp>/faultplane-captures/<session>/``,
            named after the test.
        topics: the topics to record (fully qualified). Default: every topic with a
            publisher on the graph at entry, and every one that gets one during the
            block (hidden topics and faultplane's own excepted). A listed topic that has
            no publisher yet is subscribed to as soon as one appears.
        coordinator: the run (default: the current coordinator).
        include_published: also record the undegraded stream, as published (before any
            fault), forwarded by the publishing processes' agents, on parallel channels
            ``/faultplane/published/<topic>``. Publishers without an agent are not
            forwarded; a process joining during the capture is tapped once it joins.
        qos_depth: history depth of the recording subscriptions (KEEP_LAST).
        compression: MCAP chunk compression, ``zstd`` (default), ``lz4`` or ``none``.
        event_schema: also embed the events' JSON schema as a ``jsonschema`` schema
            record. Off by default: rosbags (0.11) refuses to open a file with a schema
            encoding other than ros2msg/ros2idl, so the channel is schemaless JSON and
            the schema travels in the channel's metadata (``jsonschema`` key).
        match_timeout: at entry, wait at most this long for the recording subscriptions
            to match the publishers the graph lists, so recording starts at entry.

    The messages are recorded as received by the capture's own subscriptions (raw CDR,
    log time = reception, publish time = the publisher's source timestamp): when a
    topic's faults sit at the publishers, the recorder sees the degraded stream every
    subscriber sees; when they sit at the subscriptions, the in-process agent faults the
    recorder's subscriptions too. The file is finished when the block exits, however
    it exits. Raises ValueError/TypeError for bad arguments, at creation; CaptureError at
    entry if another capture (of this process or another) is writing the file, and at
    exit if the file could not be written (unless the block itself raised).
    """
    return CaptureBlock(path, topics, coordinator=coordinator,
                        include_published=include_published, qos_depth=qos_depth,
                        compression=compression, event_schema=event_schema,
                        match_timeout=match_timeout)


# ---------------------------------------------------------------------- helpers


def _hidden(topic: str) -> bool:
    return any(part.startswith("_") for part in topic.split("/") if part)


def _iso(stamp: float | None) -> str:
    if stamp is None:
        return ""
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(stamp)) + \
        f".{int((stamp % 1) * 1e6):06d}Z"


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")[:100] or "capture"


def _default_path(coord: Coordinator, test_id: str | None) -> Path:
    if coord._keep_run_dir:
        base = coord.run_dir / "captures"
    else:  # the run directory goes at stop: the evidence must outlive it
        base = Path(tempfile.gettempdir()) / "faultplane-captures" / coord.session_id
    stem = _safe_name(test_id.split("::")[-1]) if test_id else "capture"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for n in itertools.count(1):
        path = base / f"{stem}-{stamp}-{n}.mcap"
        if not path.exists():
            return path
    raise AssertionError("unreachable")  # pragma: no cover


def _qos_yaml(qos: Any) -> str:
    """The channel metadata rosbag2 writes (``offered_qos_profiles``), for its readers."""
    return (
        f"- history: keep_last\n  depth: {qos.depth}\n"
        f"  reliability: {qos.reliability.name.lower()}\n"
        f"  durability: {qos.durability.name.lower()}\n"
        "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  liveliness: automatic\n"
        "  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  avoid_ros_namespace_conventions: false\n")
