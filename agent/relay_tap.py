"""The relay's side of a native process's publish tap (``mcap_capture(include_published=True)``).

A Python agent taps its own publishes (``tap.py``); a native process's shim taps them in C
(``native/src/tap.c``) and writes each message, before any fault, on a second connection to
the relay's socket, its tap channel (hello ``tap <pid>``, then per message a header line
``<topic> <type> <identity> <seq> <time_ns> <length>`` and the CDR bytes). ``NativeTap``
turns the process's taps on and off in the shim (``tap <*|-|topics>``) and forwards every
message of a wanted topic to the coordinator exactly as a Python agent's tap does: the
same signed frame on ``agent_tap_key`` under the process's agent id, the same header, its
frames numbered from 1, with blocking congestion control. The shim's queue is bounded
(publish never waits): what it could not queue is counted, and the ack that turns a tap off
says how many (``dropped``).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import logging
import socket
import threading
import time
from collections.abc import Callable
from typing import Any, BinaryIO

from .tap import put_tap_frame, wanted_topics

log = logging.getLogger("faultplane.agent.relay")

# A frame's header line (tap.c: three names and three numbers) and its payload (the shim's
# queue holds at most FP_TAP_QUEUE_BYTES, 64 MiB) at most.
MAX_HEADER = 2048
MAX_PAYLOAD = 64 * 1024 * 1024
# A topic list longer than this goes to the shim as "*" (a control line is 2048 bytes);
# the relay then forwards only the wanted topics.
MAX_TOPIC_WORD = 900
# How long turning a tap off waits for the frames the shim wrote to be forwarded.
FORWARD_WAIT_S = 2.0


class _ChannelReader(io.RawIOBase):
    """The tap channel's bytes: what the relay read past the hello, then the socket's."""

    def __init__(self, conn: socket.socket, first: bytes) -> None:
        super().__init__()
        self._conn, self._first = conn, first

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        if self._first:
            n = min(len(buffer), len(self._first))
            buffer[:n] = self._first[:n]
            self._first = self._first[n:]
            return n
        return self._conn.recv_into(buffer)


def _shim_topics(wanted: frozenset[str] | None, tapping: bool) -> str:
    """The shim's word for the wanted topics: ``-`` (off), ``*`` (all) or ``/a,/b``."""
    if not tapping or wanted == frozenset():
        return "-"
    if wanted is None:
        return "*"
    word = ",".join(sorted(wanted))
    return word if len(word) <= MAX_TOPIC_WORD else "*"


class NativeTap:
    """The taps open on one native process (several captures may tap at once, by tap id)
    and its tap channel."""

    def __init__(self, session: Any, secret: bytes, pid: int,
                 request: Callable[[str], list[str]]) -> None:
        self._session = session  # the process's AgentSession
        self._secret = secret
        self._pid = pid
        self._request = request  # NativeProcess.request: a shim command, its answer
        self._lock = threading.Lock()
        self._taps: dict[str, frozenset[str] | None] = {}
        self._wanted: frozenset[str] | None = frozenset()
        self._dropped_at: dict[str, int] = {}  # tap id -> the shim's drops at its enable
        self._frames = itertools.count(1)
        self._received = 0  # frames read from the channel (forwarded or not wanted)
        self._received_cond = threading.Condition(self._lock)
        self._channel: socket.socket | None = None

    # ------------------------------------------------------------------ commands
    def command(self, body: dict[str, Any]) -> dict[str, Any]:
        """``{"tap_id", "enable", "topics"}``, as a Python agent's ``Tap.command``; the ack
        of a disable adds ``dropped``: the messages the shim could not queue meanwhile."""
        tap_id, enable = str(body["tap_id"]), bool(body.get("enable", True))
        with self._lock:
            previous = dict(self._taps)
            if enable:
                topics = body.get("topics")
                self._taps[tap_id] = None if topics is None else frozenset(map(str, topics))
            else:
                self._taps.pop(tap_id, None)
            self._wanted = wanted_topics(self._taps.values())
            word = _shim_topics(self._wanted, bool(self._taps))
        try:
            sent, dropped = self._counts(self._request(f"tap {word}"))
        except Exception:
            with self._lock:  # not tapped: the capture says so (a refused agent)
                self._taps = previous
                self._wanted = wanted_topics(previous.values())
            raise
        with self._lock:
            answer: dict[str, Any] = {"tap_id": tap_id, "taps": len(self._taps)}
            if enable:
                self._dropped_at[tap_id] = dropped
            else:
                answer["dropped"] = dropped - self._dropped_at.pop(tap_id, dropped)
        if not enable:
            self._wait_forwarded(sent)  # what was published before the ack goes out before it
        return answer

    @staticmethod
    def _counts(words: list[str]) -> tuple[int, int]:
        if len(words) != 2 or not all(w.isdigit() for w in words):
            raise ValueError(f"the shim's tap answer {' '.join(words)!r} is not "
                             f"<sent> <dropped>: a shim of another build than the relay's")
        return int(words[0]), int(words[1])

    def clear(self) -> None:
        """The coordinator is gone (the shim's fail-safe turns its tap off)."""
        with self._lock:
            self._taps.clear()
            self._wanted = frozenset()
            self._dropped_at.clear()

    def _wait_forwarded(self, sent: int) -> None:
        deadline = time.monotonic() + FORWARD_WAIT_S
        with self._received_cond:
            while self._received < sent and self._channel is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    log.warning("native process %d: %d tapped message(s) not forwarded in "
                                "%.0f s", self._pid, sent - self._received, FORWARD_WAIT_S)
                    return
                self._received_cond.wait(left)

    # ------------------------------------------------------------------ the channel
    def attach(self, conn: socket.socket, first: bytes) -> None:
        """The shim opened its tap channel (``first``: what was read past its hello)."""
        with self._lock:
            old, self._channel = self._channel, conn
        if old is not None:
            with contextlib.suppress(OSError):
                old.close()
        threading.Thread(target=self._read, args=(conn, first), daemon=True,
                         name=f"faultplane-relay-tap-{self._pid}").start()

    def close(self) -> None:
        with self._lock:
            conn, self._channel = self._channel, None
            self._received_cond.notify_all()
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()

    def _read(self, conn: socket.socket, first: bytes) -> None:
        stream = io.BufferedReader(_ChannelReader(conn, first), 1 << 16)
        try:
            while True:
                frame = self._next_frame(stream)
                if frame is None:
                    break
                with self._received_cond:
                    self._received += 1
                    wanted = self._wanted
                    self._received_cond.notify_all()
                if wanted is None or frame[0]["topic"] in wanted:
                    self._forward(*frame)
        except (OSError, ValueError) as exc:
            log.warning("native process %d: tap channel closed: %s", self._pid, exc)
        finally:
            with contextlib.suppress(OSError):
                stream.close()
            with self._lock:
                if self._channel is conn:
                    self._channel = None
                self._received_cond.notify_all()

    def _next_frame(self, stream: BinaryIO) -> tuple[dict[str, Any], bytes] | None:
        """The next message on the channel (its header as a Python tap's), or None at its
        end; ValueError for anything but tap.c's form (the channel is then closed)."""
        line = stream.readline(MAX_HEADER)
        if not line:
            return None
        words = line.rstrip(b"\n").decode(errors="replace").split(" ")
        if not line.endswith(b"\n") or len(words) != 6 or \
                not all(w.isdigit() for w in words[3:]):
            raise ValueError(f"not a tap frame header: {line[:80]!r}")
        topic, type_name, publisher, seq, stamp, length = words
        if int(length) > MAX_PAYLOAD:
            raise ValueError(f"a tapped message of {length} bytes (at most {MAX_PAYLOAD})")
        data = stream.read(int(length))
        if len(data) != int(length):
            return None  # the process ended mid-frame
        header = {"agent": self._session.agent_id, "pid": self._pid, "topic": topic,
                  "type": type_name, "publisher": publisher, "seq": int(seq),
                  "time_ns": int(stamp)}
        return header, data

    def _forward(self, header: dict[str, Any], data: bytes) -> None:
        if self._session.zenoh_session is None or self._session.dormant:
            return
        header["n"] = next(self._frames)
        put_tap_frame(self._session, self._secret, header, data)
