"""A stand-in for faultplane_agent.relay: a Unix socket a test speaks the shim's line
protocol on directly (native/src/control.c), to check the shim's side on its own."""

from __future__ import annotations

import contextlib
import queue
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from faultplane_agent import native


class FakeRelay:
    """Listens on ``path``; :meth:`accept` takes one shim's connection (its ``hello``)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(str(path))
        self.listener.listen(1)
        self.lines: queue.Queue[str] = queue.Queue()
        self.conn: socket.socket | None = None
        self.pinging = threading.Event()  # cleared: a hung relay (the shim's lease runs out)
        self._write_lock = threading.Lock()

    def accept(self, timeout: float = 30.0) -> str:
        """The shim's first line, once it connected; the rest are read into ``lines``."""
        self.listener.settimeout(timeout)
        self.conn, _ = self.listener.accept()
        threading.Thread(target=self._read, daemon=True).start()
        self.pinging.set()
        threading.Thread(target=self._ping, daemon=True).start()
        return self.next_line(timeout)

    def _ping(self) -> None:
        while self.conn is not None:
            if self.pinging.is_set():
                try:
                    self.send(b"ping\n")
                except OSError:
                    return
            time.sleep(0.2)  # as the relay's PING_INTERVAL_S

    def _read(self) -> None:
        conn = self.conn
        assert conn is not None
        buffer = b""
        while True:
            try:
                chunk = conn.recv(4096)
            except OSError:
                return
            if not chunk:
                return
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                self.lines.put(line.decode(errors="replace"))

    def send(self, data: bytes) -> None:
        conn = self.conn
        if conn is None:
            raise OSError("the fake relay is closed")
        with self._write_lock:
            conn.sendall(data)

    def next_line(self, timeout: float = 10.0) -> str:
        try:
            return self.lines.get(timeout=timeout)
        except queue.Empty:
            pytest.fail(f"the shim said nothing within {timeout} s")

    def ask(self, command: str, timeout: float = 10.0) -> str:
        """Send ``command`` (its second word the request id); the shim's answer to it."""
        req = command.split(" ")[1]
        self.send(command.encode() + b"\n")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = self.next_line(max(0.01, deadline - time.monotonic()))
            if line.startswith(f"ack {req} "):
                return line[len(f"ack {req} "):]
        pytest.fail(f"no answer to {command!r} within {timeout} s")

    def close(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            with contextlib.suppress(OSError):  # wakes the reader: the shim sees the end
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()
        self.listener.close()


@contextlib.contextmanager
def shim_on(relay: FakeRelay, argv: list[str],
            env: dict[str, str]) -> Iterator[subprocess.Popen[bytes]]:
    """A process started on the shim (``env``: a native child's, without an agent) whose
    relay is ``relay``: connected and synced; killed, and the relay closed, after."""
    env = dict(env, **{native.ENV_SOCKET: str(relay.path)})
    child = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE)
    try:
        assert relay.accept() == f"hello {child.pid}"
        relay.send(b"synced\n")
        yield child
    finally:
        child.kill()
        child.wait(10)
        relay.close()
