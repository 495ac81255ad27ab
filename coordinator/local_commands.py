"""The coordinator's local command socket: commands to the agents on this host.

A Unix stream socket in the run directory (0700, the user's). An agent of this host
connects once it has joined over Zenoh and says who it is (``hello``: session, agent id,
pid); the kernel says who is really there (``SO_PEERCRED``). A connection from another
uid is closed at once; one whose claimed pid is not the peer's is closed after its
hello, unless the peer is the run's relay (:meth:`LocalCommands.trust_relay`: the
coordinator started it), which speaks for the native processes it serves, one connection
each, naming each one's pid. The control plane routes a command to an agent here only
while the agent's announced pid (its state over Zenoh) is the pid the connection speaks
for, so a process of the same uid that connects naming another agent is never sent
anything and changes nothing (docs/security.md). Frames are
:func:`protocol.encode_local_frame`'s; nothing on this socket is signed.

One thread serves the socket: accepts, hellos and acks. An ack goes to the
:class:`LocalBatch` of the command it answers (``re``); a connection that closes wakes
the batches still waiting for its agent, so the control plane retries those over Zenoh.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import struct
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from faultplane_agent import protocol

log = logging.getLogger("faultplane.local_commands")

SOCKET_NAME = "commands.sock"
# A send that cannot complete in this time (an agent that stopped reading): the
# connection is dropped and the command goes over Zenoh.
SEND_TIMEOUT_S = 1.0
# A connection must say hello within this time, and there are at most this many.
HELLO_TIMEOUT_S = 5.0
MAX_CONNECTIONS = 4096
_UCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid


def enabled(environ: dict[str, str] | os._Environ[str] | None = None) -> bool:
    """Whether local commands are on (``FAULTPLANE_LOCAL_COMMANDS`` is not ``0``)."""
    env = os.environ if environ is None else environ
    return env.get(protocol.ENV_LOCAL_COMMANDS, "1").strip() != "0"


def peer_credentials(sock: socket.socket) -> tuple[int, int]:
    """The (pid, uid) of the process at the other end of a Unix socket (the kernel's)."""
    pid, uid, _gid = _UCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                   _UCRED.size))
    return pid, uid


class LocalConnection:
    """One accepted connection: the kernel's ``peer_pid``; ``agent_id`` and ``pid`` (the
    process it speaks for: the peer's, or a native process the relay serves) once its
    hello was valid."""

    def __init__(self, sock: socket.socket, peer_pid: int) -> None:
        self.sock = sock
        self.peer_pid = peer_pid
        self.pid = 0
        self.agent_id = ""
        self.accepted_at = time.monotonic()
        self.reader = protocol.LocalFrameReader()
        self.send_lock = threading.Lock()
        self.open = True


class LocalBatch:
    """The local part of one :meth:`ControlPlane.command` call: what was sent to whom,
    and the acks and broken connections since."""

    def __init__(self, owner: LocalCommands) -> None:
        self._owner = owner
        self._cond = owner.cond
        # Sent, neither answered nor broken yet: agent id -> the connection it went on.
        self.awaiting: dict[str, LocalConnection] = {}
        # Answered: the connection and its ack's payload, decoded by the waiter (take).
        self._acks: list[tuple[LocalConnection, memoryview | bytes]] = []
        self._broken: set[str] = set()
        self._ids: set[str] = set()

    def send(self, connections: dict[str, LocalConnection], message: dict[str, Any]) -> None:
        """Send ``message`` (its ``id`` answered by the acks) on each connection; an agent
        whose send fails is reported broken at once."""
        frame = protocol.encode_local_frame(message)
        with self._cond:
            self._ids.add(str(message["id"]))
            self._owner.batches[str(message["id"])] = self
            self.awaiting.update(connections)
        failed = self._owner.send_frames(connections.values(), frame)
        if failed:
            with self._cond:
                for connection in failed:
                    self.note_broken(connection)

    def waiting_for(self) -> set[str]:
        """The agents sent to that have neither answered nor broken."""
        with self._cond:
            return set(self.awaiting)

    def note_ack(self, connection: LocalConnection, payload: memoryview | bytes) -> None:
        # Under the owner's condition.
        if self.awaiting.get(connection.agent_id) is connection:
            del self.awaiting[connection.agent_id]
            self._acks.append((connection, payload))
            if not self.awaiting:
                self._cond.notify_all()

    def note_broken(self, connection: LocalConnection) -> None:
        # Under the owner's condition.
        if self.awaiting.get(connection.agent_id) is connection:
            del self.awaiting[connection.agent_id]
            self._broken.add(connection.agent_id)
            self._cond.notify_all()

    def wait(self, timeout: float) -> None:
        """Until every agent sent to answered, or one's connection broke, or the timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.awaiting and not self._broken:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return
                self._cond.wait(remaining)

    def take(self) -> tuple[list[tuple[str, dict[str, Any]]], set[str]]:
        """The acks (decoded here, in the waiting thread: one warm loop, not a decode per
        wake-up of the socket's thread) and broken agents since the last take. An ack
        that does not decode ends its connection, as any malformed frame does."""
        with self._cond:
            taken, self._acks = self._acks, []
            broken, self._broken = self._broken, set()
        acks = []
        for connection, payload in taken:
            try:
                acks.append((connection.agent_id, protocol.decode_local_frame(payload)))
            except protocol.ProtocolError as exc:
                log.warning("faultplane coordinator: local connection of pid %d: %s",
                            connection.peer_pid, exc)
                self._owner.drop(connection)
        return acks, broken

    def close(self) -> None:
        with self._cond:
            for msg_id in self._ids:
                self._owner.batches.pop(msg_id, None)


class LocalCommands:
    """The listener and its connections, by agent id."""

    def __init__(self, directory: Path, session_id: str) -> None:
        self.path = directory / SOCKET_NAME
        self.session_id = session_id
        self.cond = threading.Condition()
        self.batches: dict[str, LocalBatch] = {}  # command id -> the batch waiting for it
        self._connections: dict[str, list[LocalConnection]] = {}  # agent id -> said hello
        self._strangers: list[LocalConnection] = []  # no hello yet
        self._sent: dict[str, int] = {}  # agent id -> commands sent locally
        self._listener: socket.socket | None = None
        # epoll itself, not ``selectors``: the thread wakes for each ack or two, and the
        # wrapper's bookkeeping per wake-up cost a fifth of it. fd -> its connection.
        self._epoll = select.epoll()
        self._polled: dict[int, LocalConnection] = {}
        self._wake_r, self._wake_w = socket.socketpair()
        self._thread: threading.Thread | None = None
        self._closed = threading.Event()
        self._uid = os.getuid()
        self._relay_pid = 0  # the run's relay on this host, which speaks for others

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        listener.bind(str(self.path))
        os.chmod(self.path, 0o600)
        listener.listen(256)
        listener.setblocking(False)
        self._listener = listener
        self._epoll.register(listener.fileno(), select.EPOLLIN)
        self._epoll.register(self._wake_r.fileno(), select.EPOLLIN)
        self._thread = threading.Thread(target=self._serve, name="faultplane-local-commands",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(2.0)
        with self.cond:
            connections = [c for cs in self._connections.values() for c in cs]
            connections += self._strangers
            self._connections.clear()
            self._strangers.clear()
        for connection in connections:
            self.drop(connection)
            self._shut(connection)
        if self._listener is not None:
            self._listener.close()
        self._wake_r.close()
        self._wake_w.close()
        self._epoll.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def trust_relay(self, pid: int) -> None:
        """``pid`` is the run's relay (started by this coordinator, a new one replacing
        the last): its connections may speak for other pids, the native processes it
        serves (relay.py)."""
        with self.cond:
            self._relay_pid = pid

    # ------------------------------------------------------------------ routing
    def route(self, agent_id: str, announced_pid: int) -> LocalConnection | None:
        """The open connection of ``agent_id`` that speaks for its announced pid, if any
        (the newest: an agent that connected again speaks on its latest one)."""
        with self.cond:
            return self._route(agent_id, announced_pid)

    def routes(self, announced: Iterable[tuple[str, int]]) -> dict[str, LocalConnection]:
        """:meth:`route` for each (agent id, announced pid) of ``announced``: those
        reachable here now (under one lock, not one per agent)."""
        found = {}
        with self.cond:
            for agent_id, pid in announced:
                connection = self._route(agent_id, pid)
                if connection is not None:
                    found[agent_id] = connection
        return found

    def _route(self, agent_id: str, announced_pid: int) -> LocalConnection | None:
        # Under the condition.
        if announced_pid <= 0:
            return None
        for connection in reversed(self._connections.get(agent_id, ())):
            if connection.open and connection.pid == announced_pid:
                return connection
        return None

    def has_connections(self) -> bool:
        with self.cond:
            return bool(self._connections)

    def open_batch(self) -> LocalBatch:
        return LocalBatch(self)

    def commands_sent(self, agent_id: str) -> int:
        """How many commands went to ``agent_id`` over this socket (for tests and benches)."""
        with self.cond:
            return self._sent.get(agent_id, 0)

    def connected_agents(self) -> set[str]:
        """The agents with an open connection (routed only if the pid matches)."""
        with self.cond:
            return {a for a, cs in self._connections.items() if any(c.open for c in cs)}

    def send_frames(self, connections: Iterable[LocalConnection],
                    frame: bytes) -> list[LocalConnection]:
        """Write ``frame`` on each of ``connections``; those it could not be written on
        (each dropped)."""
        sent, failed = [], []
        for connection in connections:
            try:
                with connection.send_lock:
                    send_all(connection.sock, frame, SEND_TIMEOUT_S)
            except OSError as exc:
                log.warning("faultplane coordinator: local command to %s failed (%s): over "
                            "Zenoh instead", connection.agent_id, exc)
                self.drop(connection)
                failed.append(connection)
            else:
                sent.append(connection.agent_id)
        with self.cond:  # once for the command, not once per send
            for agent_id in sent:
                self._sent[agent_id] = self._sent.get(agent_id, 0) + 1
        return failed

    # ------------------------------------------------------------------ the thread
    def _serve(self) -> None:
        while not self._closed.is_set():
            try:
                ready = self._epoll.poll(1.0)
            except InterruptedError:
                continue
            except (OSError, ValueError):
                return
            for fd, _ in ready:
                connection = self._polled.get(fd)
                if connection is not None:
                    self._receive(connection)
                elif fd == self._wake_r.fileno():
                    return
                elif self._listener is not None and fd == self._listener.fileno():
                    self._accept()
            if self._strangers:  # (only this thread adds them)
                self._expire_silent()

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            sock, _ = self._listener.accept()
        except OSError:
            return
        try:
            pid, uid = peer_credentials(sock)
        except OSError:
            sock.close()
            return
        with self.cond:
            count = len(self._strangers) + sum(len(c) for c in self._connections.values())
        if uid != self._uid or count >= MAX_CONNECTIONS:
            log.warning("faultplane coordinator refused a local connection from pid %d "
                        "(uid %d%s)", pid, uid, "" if uid != self._uid else ", too many")
            sock.close()
            return
        # Non-blocking: the selector says when to read, and a send waits only when the
        # socket's buffer is full (``send_all``): one system call per frame, not two.
        sock.setblocking(False)
        connection = LocalConnection(sock, pid)
        with self.cond:
            self._strangers.append(connection)
        self._polled[sock.fileno()] = connection
        self._epoll.register(sock.fileno(), select.EPOLLIN)

    def _receive(self, connection: LocalConnection) -> None:
        try:
            frames = connection.reader.receive(connection.sock)  # C where built
            if frames is not None and (not frames or self._take(connection, frames)):
                return
        except protocol.ProtocolError as exc:
            log.warning("faultplane coordinator: local connection of pid %d: %s",
                        connection.peer_pid, exc)
        self.drop(connection)
        self._shut(connection)

    def _take(self, connection: LocalConnection,
              frames: list[tuple[str | None, memoryview | bytes]]) -> bool:
        """A read's frames, each with the ``re`` an ack begins with
        (protocol.encode_local_ack): the acks routed by it to their batches, under one
        lock. False if the connection must end (ProtocolError for a frame that does not
        decode)."""
        acks = []
        for re, payload in frames:
            if not connection.agent_id:
                if not self._hello(connection, protocol.decode_local_frame(payload)):
                    return False
                continue
            if re is None:  # an ack that does not begin so: decoded here
                re = str(protocol.decode_local_frame(payload).get("re", ""))
            acks.append((re, payload))
        if acks:
            with self.cond:
                for re, payload in acks:
                    batch = self.batches.get(re)
                    if batch is not None:
                        batch.note_ack(connection, payload)
        return True

    def _hello(self, connection: LocalConnection, message: dict[str, Any]) -> bool:
        agent_id, pid = message.get("agent"), message.get("pid")
        with self.cond:
            speaks_for_others = connection.peer_pid == self._relay_pid != 0
        if (message.get("hello") != 1 or message.get("sid") != self.session_id
                or not isinstance(agent_id, str) or not agent_id
                or type(pid) is not int or pid <= 0
                or (pid != connection.peer_pid and not speaks_for_others)):
            log.warning("faultplane coordinator refused a local connection from pid %d: "
                        "its hello does not match it", connection.peer_pid)
            return False
        connection.agent_id, connection.pid = agent_id, pid
        with self.cond:
            if connection in self._strangers:
                self._strangers.remove(connection)
            self._connections.setdefault(agent_id, []).append(connection)
        log.debug("agent %s (pid %d, by pid %d) connected locally", agent_id, pid,
                  connection.peer_pid)
        return True

    def _expire_silent(self) -> None:
        # A connection that never says hello is not kept. Only this thread adds strangers.
        now = time.monotonic()
        with self.cond:
            silent = [c for c in self._strangers if now - c.accepted_at > HELLO_TIMEOUT_S]
        for connection in silent:
            self.drop(connection)
            self._shut(connection)

    def drop(self, connection: LocalConnection) -> None:
        """Route nothing more to ``connection`` and wake the batches waiting on it; its
        socket is shut (the serving thread then closes it). Any thread."""
        with self.cond:
            if not connection.open:
                return
            connection.open = False
            if connection in self._strangers:
                self._strangers.remove(connection)
            listed = self._connections.get(connection.agent_id, [])
            if connection in listed:
                listed.remove(connection)
                if not listed:
                    del self._connections[connection.agent_id]
            for batch in set(self.batches.values()):
                batch.note_broken(connection)
        with contextlib.suppress(OSError):
            connection.sock.shutdown(socket.SHUT_RDWR)

    def _shut(self, connection: LocalConnection) -> None:
        # Only from the serving thread (or after it ended): it owns the epoll set. Out of
        # it before the close, so a number the kernel gives again is not mistaken for it.
        fd = connection.sock.fileno()
        if fd >= 0 and self._polled.get(fd) is connection:
            del self._polled[fd]
            with contextlib.suppress(ValueError, OSError):
                self._epoll.unregister(fd)
        with contextlib.suppress(OSError):
            connection.sock.close()


def routes(local: LocalCommands | None, announced: Iterable[tuple[str, int]]
           ) -> dict[str, LocalConnection]:
    """The agents of ``announced`` (agent id, announced pid) reachable locally now."""
    return {} if local is None else local.routes(announced)


def send_all(sock: socket.socket, data: bytes, timeout: float) -> None:
    """Write ``data`` on the non-blocking ``sock``: at once when its buffer has room (the
    usual case), else waiting for room at most ``timeout`` s (TimeoutError then)."""
    try:
        sent = sock.send(data)
    except BlockingIOError:
        sent = 0
    if sent == len(data):
        return
    view = memoryview(data)
    deadline = time.monotonic() + timeout
    poller = select.poll()
    poller.register(sock, select.POLLOUT)
    while sent < len(view):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(f"no room to write on the socket within {timeout} s")
        if poller.poll(remaining * 1000):
            try:
                sent += sock.send(view[sent:])
            except BlockingIOError:
                continue
