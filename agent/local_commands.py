"""The agent's side of the coordinator's local command socket (same host only).

Once the agent has joined over Zenoh (the coordinator's token seen, the fault set
fetched), it connects to the socket the coordinator announced in
``FAULTPLANE_COMMAND_SOCKET``, after checking that the socket and its directory are its
own user's (the directory not open to others) and that the process listening is of its
uid. Then one thread blocks on the socket and runs each command through the same handler
the Zenoh queryable calls (:meth:`AgentSession.run_local_command`), answering on the same
connection. Nothing is signed there: the kernel authenticated both ends. The loop around
the handler (recv, framing, decoding, the command's checks, the ack) is C where
``faultplane_agent._local_io`` is built (:data:`protocol.LOCAL_IO`; else, or with
``FAULTPLANE_LOCAL_IO=0``, Python: the same steps).

The connection is a faster path, not the link: the coordinator's liveliness token stays
the fail-safe's trigger (a coordinator that dies closes both at once). A connection that
ends while the coordinator is alive is made again; a forked child never uses its
parent's (see :meth:`LocalCommandClient.forget_in_forked_child`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import stat
import struct
import threading
from collections.abc import Callable
from typing import Any

from . import protocol

log = logging.getLogger("faultplane.agent.local_commands")

LOOP: str = "c" if protocol.LOCAL_IO is not None else "python"
"""Which loop serves the connection in this process: "c" or "python"."""

LocalHandler = Callable[[protocol.Envelope], "dict[str, Any] | None"]

# Between attempts to connect while the coordinator is there.
RETRY_S = 0.5
_UCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid


class LocalCommandError(OSError):
    """The socket is not one this agent may trust (owner, mode, listener's uid)."""


def check_socket(path: str, uid: int) -> None:
    """Refuse a socket that another user could have put there or could read."""
    directory = os.path.dirname(path) or "."
    info = os.stat(directory)
    if info.st_uid != uid or info.st_mode & 0o077:
        raise LocalCommandError(f"{directory} is not a private directory of uid {uid} "
                                f"(owner {info.st_uid}, mode {stat.filemode(info.st_mode)})")
    info = os.lstat(path)
    if not stat.S_ISSOCK(info.st_mode) or info.st_uid != uid:
        raise LocalCommandError(f"{path} is not a socket of uid {uid}")


def client_from_environment(session_id: str, agent_id: str, handle: LocalHandler,
                            pid: int | None = None) -> LocalCommandClient | None:
    """The client of the coordinator's local command socket, if the environment names
    one (``FAULTPLANE_COMMAND_SOCKET``), ``FAULTPLANE_LOCAL_COMMANDS`` is not ``0`` and the
    process is of this host (its ``FAULTPLANE_HOST_NAME``, if set, is this host's name).
    ``pid``: the process the agent speaks for, when not this one (the relay's)."""
    path = os.environ.get(protocol.ENV_COMMAND_SOCKET)
    if not path or os.environ.get(protocol.ENV_LOCAL_COMMANDS, "1").strip() == "0":
        return None
    if os.environ.get(protocol.ENV_HOST_NAME, socket.gethostname()) != socket.gethostname():
        return None  # started by a host agent as another host's process: Zenoh only
    return LocalCommandClient(path, session_id, agent_id, handle, pid)


class LocalCommandClient:
    """One agent's connection to its coordinator's local command socket."""

    def __init__(self, path: str, session_id: str, agent_id: str, handle: LocalHandler,
                 pid: int | None = None, *, loop: str | None = None) -> None:
        """``loop``: "c" or "python" (default: :data:`LOOP`)."""
        if loop not in (None, "c", "python") or (loop == "c" and protocol.LOCAL_IO is None):
            raise ValueError(f"no {loop!r} loop here (this process has {LOOP!r})")
        self.loop = LOOP if loop is None else loop
        self.path = path
        self.session_id = session_id
        self.agent_id = agent_id
        # The pid its hello names: this process's, or the native process a relay's
        # connection speaks for (the coordinator lets only its relay do that).
        self.pid = os.getpid() if pid is None else pid
        self._handle = handle
        self._present = threading.Event()  # the coordinator's token is there
        self._closed = threading.Event()
        self._dormant = False
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._loop_fd = -1  # the C loop's dup of the socket's descriptor, while it runs
        self._thread: threading.Thread | None = None
        self.connections = 0  # how many times it connected (for tests)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="faultplane-agent-local",
                                        daemon=True)
        self._thread.start()

    def coordinator_present(self, present: bool) -> None:
        """The coordinator's token came (connect) or went (drop the connection)."""
        if self._dormant:
            return
        if present:
            self._present.set()
            return
        self._present.clear()
        self._shut()

    def close(self) -> None:
        if self._dormant or self._closed.is_set():
            return
        self._closed.set()
        self._present.set()
        self._shut()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)

    def forget_in_forked_child(self) -> None:
        # The parent's connection is the parent's: the child closes its copy of the
        # descriptor (the parent's stays open) and never reads from or writes to it.
        # No locks here: threads that held them did not survive the fork.
        self._dormant = True
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()
        fd, self._loop_fd = self._loop_fd, -1  # the C loop's copy: its thread is gone
        if fd >= 0:
            with contextlib.suppress(OSError):
                os.close(fd)

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        while not self._closed.is_set():
            self._present.wait()
            if self._closed.is_set():
                return
            try:
                sock = self._connect()
            except OSError as exc:
                log.debug("agent %s: no local command socket (%s)", self.agent_id, exc)
                self._closed.wait(RETRY_S)
                continue
            try:
                self._serve(sock)
            finally:
                self._shut()
            self._closed.wait(RETRY_S)  # then again, if the coordinator is still there

    def _connect(self) -> socket.socket:
        uid = os.getuid()
        check_socket(self.path, uid)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.settimeout(5.0)
            sock.connect(self.path)
            _pid, peer_uid, _gid = _UCRED.unpack(sock.getsockopt(
                socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size))
            if peer_uid != uid:
                raise LocalCommandError(f"the process listening on {self.path} is of "
                                        f"uid {peer_uid}")
            sock.sendall(protocol.encode_local_frame(
                {"hello": 1, "sid": self.session_id, "agent": self.agent_id,
                 "pid": self.pid}))
            sock.settimeout(None)
        except BaseException:
            sock.close()
            raise
        with self._lock:
            if self._closed.is_set() or not self._present.is_set():
                sock.close()
                raise LocalCommandError("the coordinator went while connecting")
            self._sock = sock
        self.connections += 1
        log.debug("agent %s connected to the local command socket", self.agent_id)
        return sock

    def _serve(self, sock: socket.socket) -> None:
        if self.loop == "c":
            self._serve_in_c(sock)
            return
        reader = protocol.LocalFrameReader()
        while not self._closed.is_set() and not self._dormant:
            try:
                data = sock.recv(65536)
            except OSError:
                return
            if not data:
                if reader.partial:
                    log.warning("agent %s: the local command socket closed within a frame",
                                self.agent_id)
                return
            try:
                messages = reader.feed(data)
            except protocol.ProtocolError as exc:
                log.warning("agent %s: local command socket: %s", self.agent_id, exc)
                return
            for message in messages:
                ack = self._run_command(message)
                if ack is None:
                    continue
                try:
                    sock.sendall(ack)
                except OSError:
                    return

    def _serve_in_c(self, sock: socket.socket) -> None:
        # Its own descriptor: _shut's shutdown() ends its recv(), and _shut's close() of
        # the socket cannot leave it reading a number the kernel gave to another file.
        # A forked child closes it too (forget_in_forked_child), else it would hold the
        # parent's connection open after the parent's death.
        try:
            fd = self._loop_fd = os.dup(sock.fileno())
        except OSError:
            return
        try:
            assert protocol.LOCAL_IO is not None
            why = protocol.LOCAL_IO.serve(fd, protocol.local_loads, protocol.local_dumps,
                                          self._on_command, self._malformed,
                                          protocol.LOCAL_FRAME_MAX)
        finally:
            self._loop_fd = -1
            os.close(fd)
        if why and not (self._closed.is_set() or self._dormant):
            log.warning("agent %s: local command socket: %s", self.agent_id, why)

    def _run_command(self, message: dict[str, Any]) -> bytes | None:
        """The ack frame of one command (None: not answered)."""
        msg_id, kind, body = message.get("id"), message.get("kind"), message.get("body")
        ts, to = message.get("ts"), message.get("to")
        if not (isinstance(msg_id, str) and isinstance(kind, str) and isinstance(body, dict)
                and isinstance(ts, int | float) and isinstance(to, list)):
            self._malformed()
            return None
        answer = self._on_command(msg_id, kind, body, float(ts), tuple(map(str, to)))
        if answer is None:
            return None
        return protocol.encode_local_ack(msg_id, answer)

    def _on_command(self, msg_id: str, kind: str, body: dict[str, Any], ts: float,
                    to: tuple[str, ...]) -> dict[str, Any] | None:
        """One command's ack body (None: not answered); both loops call it."""
        return self._handle(protocol.Envelope(sid=self.session_id, id=msg_id, ts=ts,
                                              kind=kind, body=body, to=to))

    def _malformed(self) -> None:
        log.warning("agent %s: malformed local command", self.agent_id)

    def _shut(self) -> None:
        with self._lock:
            sock = self._sock
            self._sock = None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
