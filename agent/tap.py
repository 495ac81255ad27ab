"""The publish tap: forward what this process publishes, before any fault, to a capture.

``mcap_capture(include_published=True)`` sends ``CMD_TAP`` to every agent; while a tap is
on, each ``publish`` of a matching topic is serialised in the publishing thread (the
message object may be reused and mutated right after) and queued; a daemon thread
sends it to the coordinator as a signed binary frame on ``agent_tap_key``, with
blocking congestion control (lossless; a slow coordinator slows this thread, never the
publisher). The hook (``PublishHooks.tap``, read by every publish hook) is None
whenever no tap is on: then the publish path pays one attribute lookup.

Taps are cleared when the coordinator is lost and when the agent stops.
"""

from __future__ import annotations

import itertools
import logging
import os
import queue
import threading
import time
from collections.abc import Iterable
from typing import Any

from . import protocol
from .publish_hook import PublishHooks
from .registry import PublisherEntry

log = logging.getLogger("faultplane.agent.tap")

_STOP = object()


def wanted_topics(taps: Iterable[frozenset[str] | None]) -> frozenset[str] | None:
    """The topics a process's open taps want (each: its topics, None for every topic):
    None when one wants every topic. Python agents and the native relay both use it."""
    values = list(taps)
    if any(v is None for v in values):
        return None
    return frozenset().union(*[v for v in values if v is not None])


def put_tap_frame(agent_session: Any, secret: bytes, header: dict[str, Any],
                  data: bytes) -> None:
    """Send one tapped message to the coordinator: a signed frame on the agent's tap key,
    with blocking congestion control (lossless: a slow coordinator slows the sending
    thread, never the publisher). Python agents and the native relay both send so."""
    import zenoh

    session_id = agent_session.session_id
    key = protocol.agent_tap_key(session_id, agent_session.agent_id)
    try:
        agent_session.zenoh_session.put(
            key, protocol.sign_frame(secret, session_id, header, data),
            congestion_control=zenoh.CongestionControl.BLOCK)
    except Exception:
        log.debug("faultplane: tap frame not sent", exc_info=True)


class Tap:
    """The taps of one agent (several captures may tap at once, by tap id)."""

    def __init__(self, session: Any, secret: bytes, hooks: PublishHooks) -> None:
        self._session = session  # the AgentSession
        self._hooks = hooks
        self._secret = secret
        self._lock = threading.Lock()
        self._taps: dict[str, frozenset[str] | None] = {}  # tap id -> topics (None: all)
        self._wanted: frozenset[str] | None = frozenset()
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._frames = itertools.count(1)
        self._warned = False
        os.register_at_fork(after_in_child=self._after_fork_in_child)

    def _after_fork_in_child(self) -> None:
        # A forked child's agent is dormant and its sender thread is gone: tap nothing.
        # No locks here: threads that held them did not survive the fork.
        self._taps = {}
        self._wanted = frozenset()
        self._thread = None
        self._queue = queue.SimpleQueue()
        self._hooks.tap = None

    # ------------------------------------------------------------------ commands
    def command(self, body: dict[str, Any]) -> dict[str, Any]:
        """``{"tap_id", "enable", "topics"}``: turn a tap on (topics None: all) or off."""
        tap_id = str(body["tap_id"])
        with self._lock:
            if body.get("enable", True):
                topics = body.get("topics")
                self._taps[tap_id] = None if topics is None else frozenset(map(str, topics))
            else:
                self._taps.pop(tap_id, None)
            self._rebuild()
            active = bool(self._taps)
            if active and (self._thread is None or not self._thread.is_alive()):
                self._thread = threading.Thread(target=self._send_loop,
                                                name="faultplane-agent-tap", daemon=True)
                self._thread.start()
        if not body.get("enable", True):
            self._drain(2.0)  # what was published before the ack goes out before it
        return {"tap_id": tap_id, "taps": len(self._taps)}

    def clear(self) -> int:
        """Turn every tap off (coordinator lost, agent stopped); how many were on."""
        with self._lock:
            count = len(self._taps)
            self._taps.clear()
            self._rebuild()
        return count

    def stop(self) -> None:
        self.clear()
        thread = self._thread
        if thread is not None:
            self._queue.put(_STOP)
            thread.join(2.0)

    def _rebuild(self) -> None:
        values = list(self._taps.values())
        if not values:
            self._wanted = frozenset()
            self._hooks.tap = None
            return
        self._wanted = wanted_topics(values)
        self._hooks.tap = self.on_publish

    # ------------------------------------------------------------------ publish path
    def on_publish(self, entry: PublisherEntry, seq: int, msg: Any) -> None:
        """The hook: queue a copy of ``msg`` if its topic is tapped. Never raises."""
        wanted = self._wanted
        if wanted is not None and entry.topic not in wanted:
            return
        try:
            data = msg
            if not isinstance(msg, bytes):
                from rclpy.serialization import serialize_message

                data = serialize_message(msg)
            self._queue.put((entry.topic, entry.type, entry.identity, seq, time.time_ns(),
                             data))
        except Exception:
            if not self._warned:
                self._warned = True
                log.warning("faultplane: could not tap a message on %s", entry.topic,
                            exc_info=True)

    # ------------------------------------------------------------------ sending
    def _send_loop(self) -> None:
        pid = os.getpid()
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            session = self._session.zenoh_session
            if session is None or self._session.dormant:
                continue
            topic, type_name, publisher, seq, stamp, data = item
            header = {"agent": self._session.agent_id, "pid": pid, "n": next(self._frames),
                      "topic": topic, "type": type_name, "publisher": publisher, "seq": seq,
                      "time_ns": stamp}
            put_tap_frame(self._session, self._secret, header, data)

    def _drain(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self._queue.empty() and time.monotonic() < deadline:
            time.sleep(0.005)
