"""The relay of this host's native processes: started with the first of them.

The relay (``faultplane_agent.relay``) is a child of the run like the nodes (its log in
``<run_dir>/logs/faultplane-relay.log``, ended at teardown, by the guardian if the test
process dies); it listens on ``<run_dir>/native/relay.sock``, which native children are
handed (``FAULTPLANE_NATIVE_SOCKET``). Its pid goes to ``on_start`` as soon as it is
running: the coordinator's local command socket lets it speak for its native processes.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from faultplane_agent import protocol
from faultplane_agent.zenoh_link import runtime_environment

from .launcher import ChildProcess, Launcher

log = logging.getLogger("faultplane.native_relay")

RELAY_NAME = "faultplane-relay"
START_TIMEOUT_S = 15.0


class NativeRelay:
    """Starts the relay once, on demand (:meth:`socket`), with the run's environment."""

    def __init__(self, directory: Path, launcher: Launcher,
                 environment: Callable[[], dict[str, str]],
                 on_start: Callable[[int], None] = lambda pid: None) -> None:
        self.socket_path = directory / "relay.sock"
        self._launcher = launcher
        self._environment = environment
        self._on_start = on_start
        self._child: ChildProcess | None = None
        self._lock = threading.Lock()

    def socket(self) -> Path:
        """The relay's socket, the relay started now if it is not running yet."""
        with self._lock:
            if self._child is None or not self._child.is_running():
                self._child = self._start()
            return self.socket_path

    def _start(self) -> ChildProcess:
        self.socket_path.unlink(missing_ok=True)
        child = self._launcher.spawn(
            [sys.executable, "-m", "faultplane_agent.relay", "--socket", str(self.socket_path)],
            self._environment(), name=RELAY_NAME, agent=False)
        self._on_start(child.pid)  # before its native processes' sessions can connect
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.socket_path.exists():
            if not child.is_running() or time.monotonic() > deadline:
                raise RuntimeError(f"the native processes' relay did not start "
                                   f"(its socket {self.socket_path} is missing): "
                                   f"{child.log_tail()}")
            time.sleep(0.01)
        log.debug("relay %d listening on %s", child.pid, self.socket_path)
        return child


def relay_environment(base: dict[str, str], endpoint: str, session_id: str,
                      secret_file: str, tls_file: Path | None,
                      command_socket: Path | None = None) -> dict[str, str]:
    """``base`` (a child's environment without an agent) with what the relay dials in with
    (``command_socket``: the coordinator's local command socket, if it has one)."""
    env = {**base, protocol.ENV_ENDPOINT: endpoint, protocol.ENV_SESSION: session_id,
           protocol.ENV_SECRET_FILE: secret_file}
    env.update(runtime_environment(env))
    if tls_file is not None:
        env[protocol.ENV_TLS_CONFIG] = str(tls_file)
    if command_socket is not None:
        env[protocol.ENV_COMMAND_SOCKET] = str(command_socket)
    return env
