"""The capture's recorder: a node of its own with raw subscriptions (nothing is
deserialised), spun by a thread of the capture; it finds the topics to record, matches
their publishers' QoS, and adds a relaxed subscription when an incompatible one joins."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..events import CaptureQosMismatch, CaptureTopic, CaptureWarning, Event
from ..msgdefs import DefinitionNotFound, message_class, message_definition, schema_name
from .handle import Capture

log = logging.getLogger("faultplane.capture")

RECORDER_NODE_PREFIX = "faultplane_capture"
QOS_DEPTH = 10000  # a cap on the backlog, not an allocation: 10 s at 1 kHz
DISCOVERY_PERIOD_S = 0.1
MATCH_TIMEOUT_S = 3.0
RECENT_KEYS = 10000  # per topic with several subscriptions: 10 s of keys at 1 kHz
HOLD_S = 1.0  # what only a relaxed subscription got waits this long for the primary's copy


def hidden_topic(topic: str) -> bool:
    return any(part.startswith("_") for part in topic.split("/") if part)


@dataclass
class TopicRecording:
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



def qos_matching(publishers: list[Any], depth: int) -> Any:
    """A KEEP_LAST ``depth`` subscription QoS compatible with every one of ``publishers``
    (their graph infos): as rosbag2 does, reliable/transient-local only if every
    publisher offers it."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    profiles = [i.qos_profile for i in publishers]
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
    latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
        else DurabilityPolicy.VOLATILE)  # type: ignore[no-untyped-call]


class Recorder:
    """The recording node and its subscriptions. ``put`` queues for the writer, ``record``
    adds to the timeline; ``stop`` ends the spinning. Touched by the spin thread only,
    once started (callbacks and discovery run there)."""

    def __init__(self, capture: Capture, *, topics: list[str] | None, qos_depth: int,
                 match_timeout: float, put: Callable[[tuple[Any, ...]], None],
                 record: Callable[[Event], None], stop: threading.Event) -> None:
        self._capture = capture
        self._topics = topics
        self._qos_depth = qos_depth
        self._match_timeout = match_timeout
        self._put = put
        self._record = record
        self._stop = stop
        self._recordings: dict[str, TopicRecording] = {}
        self._held: list[TopicRecording] = []  # those with relaxed subscriptions
        self._node: Any = None
        self._executor: Any = None
        self._spin_thread: threading.Thread | None = None

    def start(self, context: Any, name: str) -> None:
        """Create the node ``name`` in ``context`` (the coordinator's private rclpy one),
        subscribe to what is there, wait (bounded) for the matches, start spinning."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self._node = rclpy.create_node(name, context=context, enable_rosout=False,
                                       start_parameter_services=False)
        self._capture.recorder_node = "/" + name
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self._node)
        self._discover()
        self._wait_matched(list(self._recordings))
        self._spin_thread = threading.Thread(target=self._spin_loop,
                                             name="faultplane-capture-spin", daemon=True)
        self._spin_thread.start()

    def join(self, timeout: float) -> bool:
        """Wait for the spin thread (once ``stop`` is set); False if it is still running."""
        if self._spin_thread is not None:
            self._spin_thread.join(timeout)
            return not self._spin_thread.is_alive()
        return True

    def _spin_loop(self) -> None:
        try:
            self._spin()
        finally:  # what relaxed subscriptions hold goes in before capture_stopped
            for recording in list(self._recordings.values()):
                recording.release(self._put, everything=True)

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
                                "%s was recording", self._capture.path)
                    return
                log.exception("faultplane capture: a recording callback failed")
            for recording in self._held:
                recording.release(self._put)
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
        node = self._node
        skipped = self._capture.skipped
        for topic, types in node.get_topic_names_and_types():
            if topic in self._recordings or topic in skipped:
                continue
            if self._topics is not None:
                if topic not in self._topics:
                    continue
            elif hidden_topic(topic) or topic.startswith("/faultplane/"):
                continue
            publishers = self._publishers(topic)
            if not publishers:
                continue
            self._subscribe(topic, list(types), publishers)

    def _subscribe(self, topic: str, types: list[str], publishers: list[Any]) -> None:
        type_name = types[0]
        if len(types) > 1:
            self.warn(topic, f"{topic} has several types {types}: recording {type_name}")
        try:
            definition = message_definition(type_name)
            msg_type = message_class(type_name)
        except (DefinitionNotFound, ValueError, ImportError, AttributeError) as exc:
            self.skip(topic, f"{type_name}: {exc}")
            return
        qos = self._qos_for(publishers)
        self._put(("channel", topic, schema_name(type_name), definition, qos))
        from rclpy.qos import DurabilityPolicy

        # A latched topic's stored history comes again to any later latched subscription:
        # remember its keys from the start, to write each message once (such topics are
        # rarely fast).
        recording = self._recordings[topic] = TopicRecording(
            msg_type, remember=qos.durability == DurabilityPolicy.TRANSIENT_LOCAL)
        self._open_subscription(topic, recording, qos)
        self._capture.note_topic(topic, schema_name(type_name))
        self._record(CaptureTopic(topic=topic, type=schema_name(type_name),
                                  publishers=len(publishers),
                                  reliability=qos.reliability.name.lower(),
                                  durability=qos.durability.name.lower()))

    def _open_subscription(self, topic: str, recording: TopicRecording, qos: Any) -> None:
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
                    self.warn(topic, f"a publisher of {topic} offers a QoS incompatible "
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
        return qos_matching(publishers, self._qos_depth)

    def _make_callback(self, topic: str, recording: TopicRecording, primary: bool) -> Any:
        put = self._put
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

    def skip(self, topic: str, reason: str) -> None:
        self._capture.note_skipped(topic, reason)
        self.warn(topic, f"not recording {topic}: {reason}")

    def warn(self, topic: str, message: str) -> None:
        log.warning("faultplane capture: %s", message)
        self._record(CaptureWarning(topic=topic, error=message))

    def destroy(self) -> None:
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
