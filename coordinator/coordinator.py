"""Coordinator: one fault-injection run (a session id, a secret, a domain, a graph).

It listens on loopback (embedded Zenoh: no router or daemon), hands children the
environment that gives them an agent, launches and tears down processes, and knows which
agents are connected and which nodes are up.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import random
import shutil
import socket
import stat
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any, overload

import faultplane_agent
from faultplane_agent import native as native_layer
from faultplane_agent import protocol
from faultplane_agent.zenoh_link import auth_dictionary, runtime_environment

from . import shm
from .control import AgentInfo, ControlPlane
from .errors import ChildExitedError
from .events import Event, EventBus, Listener
from .fault_set import FaultSet
from .graph import GraphView, poll_graph
from .hosts import Hosts, RemoteChild
from .interrupts import run_to_completion
from .launcher import ChildProcess, Launcher
from .local_commands import LocalCommands
from .local_commands import enabled as local_commands_enabled
from .native_relay import NativeRelay, relay_environment

log = logging.getLogger("faultplane.coordinator")

_current: list[Coordinator] = []
_current_lock = threading.Lock()
# What the variables a coordinator exports held before the first coordinator of the
# process set them (cleared when the last one stops).
_environment_before: dict[str, str | None] = {}

DISCOVERY_RANGES = ("LOCALHOST", "SUBNET", "OFF", "SYSTEM_DEFAULT")

# Middleware settings of the coordinator's process that its children inherit and that
# decide which graph a node joins: session.json hands them to processes started elsewhere.
INHERITED_GRAPH_VARIABLES = (
    "RMW_IMPLEMENTATION", "ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS", "FASTDDS_BUILTIN_TRANSPORTS",
    "FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE", "CYCLONEDDS_URI",
)

# ROS_DOMAIN_ID values a coordinator may pick (each reserved with a lock file).
DOMAIN_RANGE = range(1, 101)
DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / "faultplane-domains"


def current_coordinator() -> Coordinator:
    """The innermost started coordinator of this process.

    Raises RuntimeError when none is running (start one with ``with Coordinator():`` or
    the ``faultplane`` pytest fixture).
    """
    with _current_lock:
        if not _current:
            raise RuntimeError("no faultplane Coordinator is running: use `with "
                               "Coordinator():` or the `faultplane` pytest fixture")
        return _current[-1]


def _export_current_environment() -> None:
    """Give ``os.environ`` the innermost running coordinator's ROS environment.

    With none running, every variable gets back what it held before the first one
    started. Called with ``_current_lock`` held, whenever ``_current`` changes, so that
    coordinators stopped in any order leave the environment right.
    """
    wanted = _current[-1].run_environment if _current else {}
    for key, old in _environment_before.items():
        if key in wanted:
            continue
        if old is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = old
    for key, value in wanted.items():
        _environment_before.setdefault(key, os.environ.get(key))
        os.environ[key] = value
    if not _current:
        _environment_before.clear()


def resolve_coordinator(coordinator: Coordinator | None) -> Coordinator:
    """``coordinator`` if given (and started), else the current one."""
    if coordinator is None:
        return current_coordinator()
    if not isinstance(coordinator, Coordinator):
        raise TypeError(f"coordinator must be a Coordinator, got {type(coordinator).__name__}")
    if not coordinator.started:
        raise RuntimeError("that Coordinator is not started")
    return coordinator


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to a new 0600 file at ``path``, never through what was there.

    A file (or symlink) already at that path, e.g. planted in a reused run directory,
    could choose its mode or redirect the write: it is removed, and O_EXCL makes the
    file ours, 0600, or fails.
    """
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def _private_directory(path: Path) -> None:
    """Create ``path`` (or take it over) as a directory of ours with mode 0700.

    Raises ValueError if it is a symlink or another user's: the run's secret and
    credentials go there.
    """
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    info = os.lstat(path)
    if not stat.S_ISDIR(info.st_mode):
        raise ValueError(f"run_dir {path} is not a directory (a symlink?)")
    if info.st_uid != os.getuid():
        raise ValueError(f"run_dir {path} belongs to another user (uid {info.st_uid})")
    os.chmod(path, 0o700)


def _free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class _DomainReservation:
    """An exclusive ROS_DOMAIN_ID on this machine, held by a flock'ed file."""

    def __init__(self, requested: int | None) -> None:
        DOMAIN_LOCK_DIR.mkdir(parents=True, exist_ok=True)
        self._file: IO[str] | None = None
        if requested is not None:
            if not 0 <= requested <= 232:
                raise ValueError(f"domain_id must be within 0..232, got {requested}")
            self.domain_id = requested
            self._try(requested)  # best effort: an explicit id is used even if taken
            return
        candidates = list(DOMAIN_RANGE)
        random.shuffle(candidates)
        for domain in candidates:
            if self._try(domain):
                self.domain_id = domain
                return
        raise RuntimeError("no free ROS_DOMAIN_ID in 1..100 on this machine")

    def _try(self, domain: int) -> bool:
        fh = open(DOMAIN_LOCK_DIR / f"{domain}.lock", "w")  # noqa: SIM115 (held open)
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            return False
        self._file = fh
        return True

    def descriptors(self) -> list[int]:
        """The lock's file descriptor (none if an explicit domain was taken already).

        Every process that inherits it holds the reservation until it exits.
        """
        return [self._file.fileno()] if self._file is not None else []

    def release(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class Coordinator:
    """A fault-injection run: use as a context manager (or ``start()`` / ``stop()``).

    Parameters:
        listen: Zenoh endpoint to listen on; default ``tcp/127.0.0.1:<free port>``
            (loopback only: listening on other interfaces must be asked for).
        domain_id: ROS_DOMAIN_ID for the graph; default: a free one in 1..100, reserved
            on this machine for the run.
        run_dir: where logs, the secret and the session file go; default: a new
            temporary directory, removed at stop unless ``keep_run_dir``.
        in_process_agent: give the test process its own agent (default True), so its
            publishers and subscriptions are faulted too.
        transport: ``"udp"`` (default: ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``; note that
            rmw_fastrtps adds shared memory anyway with the LOCALHOST discovery range,
            so the segments SIGKILLed processes leave are removed at stop) or
            ``"default"``.
        discovery_range: ``ROS_AUTOMATIC_DISCOVERY_RANGE`` of the graph: ``LOCALHOST``
            (default: tests stay on this machine), ``SUBNET`` for a multi-host graph,
            ``OFF`` or ``SYSTEM_DEFAULT``.
        tls: Zenoh ``transport.link.tls`` settings of the coordinator's listener
            (``root_ca_certificate``, ``listen_certificate``, ``listen_private_key``,
            ``enable_mtls``); the default endpoint becomes ``tls/127.0.0.1:<port>``.
        agent_tls: the settings agents connect with (``root_ca_certificate``, and for
            mTLS ``connect_certificate``, ``connect_private_key``, ``enable_mtls``);
            written to ``<run_dir>/tls.json`` and handed to children as
            ``FAULTPLANE_TLS_CONFIG``.
        ack_timeout: bound in seconds of each install/removal barrier.
        router: a Zenoh router's endpoint (``faultplane router``): the coordinator dials
            it instead of listening, and it is the endpoint agents are given (the router
            must accept the run's password: start it with the run's session file). Not
            with ``listen``.
    """

    def __init__(self, *, listen: str | None = None, domain_id: int | None = None,
                 run_dir: str | os.PathLike[str] | None = None, keep_run_dir: bool = False,
                 in_process_agent: bool = True, transport: str = "udp",
                 ack_timeout: float = 10.0, discovery_range: str = "LOCALHOST",
                 tls: dict[str, Any] | None = None,
                 agent_tls: dict[str, Any] | None = None, router: str | None = None) -> None:
        for name, value in (("tls", tls), ("agent_tls", agent_tls)):
            if value is not None and not isinstance(value, dict):
                raise TypeError(f"{name} must be a dict of transport.link.tls settings")
        if agent_tls is not None and tls is None:
            raise ValueError("agent_tls needs tls: the coordinator must listen with TLS")
        self.tls, self.agent_tls = tls, agent_tls
        if transport not in ("udp", "default"):
            raise ValueError(f"transport must be 'udp' or 'default', got {transport!r}")
        if discovery_range not in DISCOVERY_RANGES:
            raise ValueError(f"discovery_range must be one of {', '.join(DISCOVERY_RANGES)}, "
                             f"got {discovery_range!r}")
        self.discovery_range = discovery_range
        if not ack_timeout > 0:
            raise ValueError(f"ack_timeout must be > 0, got {ack_timeout!r}")
        if router is not None:
            from faultplane_agent.zenoh_link import check_endpoint

            check_endpoint(router, what="router endpoint")
            if listen is not None:
                raise ValueError("router and listen exclude each other: with a router the "
                                 "coordinator dials it and listens nowhere")
        self.router = router
        self._requested_listen = listen
        self._requested_domain = domain_id
        self._requested_run_dir = Path(run_dir) if run_dir is not None else None
        self._keep_run_dir = keep_run_dir or run_dir is not None
        self._in_process_agent = in_process_agent
        self.transport = transport
        self.ack_timeout = ack_timeout
        self.session_id = protocol.new_session_id()
        self._secret = protocol.new_secret()
        self.started = False
        self._control: ControlPlane | None = None
        self._graph: GraphView | None = None
        self._launcher: Launcher | None = None
        self._relay: NativeRelay | None = None  # started with the first native child
        self._relay_lock = threading.Lock()
        self._hosts: Hosts | None = None
        self._domain: _DomainReservation | None = None
        self._run_environment: dict[str, str] = {}
        self._fault_set: FaultSet | None = None
        self.events = EventBus()  # the run's timeline: agents, processes, faults
        self._dict_listeners: dict[Any, Listener] = {}
        self.endpoint = ""
        self.run_dir = Path()
        self._shm_at_start: set[str] = set()
        self._closed_at_stop: list[Callable[[], None]] = []  # watches: see close_at_stop

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Coordinator:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        # A Ctrl-C during the teardown of a block that a Ctrl-C ended: one is enough.
        self._stop(raise_interrupt=not isinstance(exc, KeyboardInterrupt))

    def start(self) -> Coordinator:
        """Open the control plane, reserve a domain, start the in-process agent."""
        if self.started:
            return self
        try:
            self._start()
        except BaseException:
            with contextlib.suppress(Exception):  # the start's own error is the one to see
                self._stop(raise_interrupt=False)
            raise
        return self

    def _start(self) -> None:
        self.started = True
        # Private to the user: the directory 0700 and every file in it 0600. The name of
        # a default one does not carry the session id (/tmp is listable by anyone).
        self.run_dir = self._requested_run_dir or Path(tempfile.mkdtemp(prefix="faultplane-"))
        _private_directory(self.run_dir)
        self.secret_file = self.run_dir / "secret"
        _write_private(self.secret_file, self._secret.hex())
        # The Zenoh listener's user/password dictionary (the password derives from the
        # secret): only parties holding the secret can open a session with the run.
        self.auth_file = self.run_dir / "zenoh-auth"
        _write_private(self.auth_file, auth_dictionary(self._secret))
        self._domain = _DomainReservation(self._requested_domain)
        self.domain_id = self._domain.domain_id
        self.tls_file: Path | None = None
        if self.agent_tls is not None:
            self.tls_file = self.run_dir / "tls.json"
            _write_private(self.tls_file, json.dumps(self.agent_tls))
        self._shm_at_start = shm.snapshot()
        _private_directory(self.run_dir / "logs")
        # The children hold the domain lock too: what outlives us keeps the domain taken.
        # A SIGKILLed test process leaves no run directory (with its secret) behind
        # either: its guardian removes it, as our stop would, unless it is kept.
        self._launcher = Launcher(
            self.run_dir / "logs", hold_fds=self._domain.descriptors(), events=self.events,
            remove_after_crash=None if self._keep_run_dir else self.run_dir)
        self._open_control_plane()
        self._write_session_file()
        # The test process is a node process of this graph too: its rclpy contexts must
        # join the run's domain (set before the test calls rclpy.init()).
        self._run_environment = self._ros_environment()
        with _current_lock:
            _current.append(self)
            _export_current_environment()
        if self._in_process_agent:
            faultplane_agent.start(self.endpoint, self.session_id, self._secret,
                                   in_process=True, tls=self.agent_tls)
        # Not the session id: any local process can list the ROS graph's node names.
        self._graph = GraphView(self.domain_id, protocol.new_message_id())
        # Until now no block could open: the default provider's empty set was the truth.
        self._fault_set = FaultSet(self.control, self._graph, self.events.emit,
                                   self.ack_timeout)
        self.control.set_fault_set_provider(self._fault_set.snapshot)
        log.info("faultplane coordinator %s listening on %s (domain %d)", self.session_id,
                 self.endpoint, self.domain_id)

    def _open_control_plane(self) -> None:
        last_error: Exception | None = None
        for _ in range(5):  # a free port can be taken between probing and listening
            scheme = "tls" if self.tls else "tcp"
            listen = (self.router or self._requested_listen
                      or f"{scheme}/127.0.0.1:{_free_loopback_port()}")
            local = (LocalCommands(self.run_dir, self.session_id)
                     if local_commands_enabled() else None)
            control = ControlPlane(self.session_id, self._secret, listen,
                                   auth_file=str(self.auth_file), tls=self.tls,
                                   events=self.events, router=self.router,
                                   local_commands=local)
            try:
                control.start()
            except Exception as exc:
                last_error = exc
                control.close()
                if self._requested_listen or self.router:
                    break
                continue
            self._control, self.endpoint = control, listen
            control.set_status_provider(self.status)
            return
        raise RuntimeError(f"could not listen for agents: {last_error}")

    def stop(self) -> None:
        """End every child, remove every fault, close the control plane. Idempotent.

        The teardown always runs to its end: a KeyboardInterrupt (a second Ctrl-C) that
        arrives meanwhile is raised once it is done, and a step that fails does not skip
        the others (the first error is raised at the end).
        """
        self._stop(raise_interrupt=True)

    def _stop(self, *, raise_interrupt: bool) -> None:
        if not self.started:
            return
        self.started = False
        errors: list[BaseException] = []
        # A KeyboardInterrupt in the middle of the teardown would leave children running
        # and Zenoh threads alive at interpreter exit (which aborts it): it only waits.
        _, interrupt = run_to_completion(lambda: self._teardown(errors),
                                         f"teardown of run {self.session_id}")
        if interrupt is not None and raise_interrupt:
            raise interrupt
        if errors:
            raise errors[0]

    def _teardown(self, errors: list[BaseException]) -> None:
        """Every step of the teardown, each one even if an earlier one failed."""
        for step in (self._close_observers, self._end_children, self._forget_faults,
                     self._stop_in_process_agent, self._close_graph, self._close_control_plane,
                     self._remove_zombie_shm,
                     self._leave_current, self._release_domain, self._remove_run_dir):
            try:
                step()
            except BaseException as exc:
                log.debug("faultplane teardown step %s failed", step.__name__, exc_info=True)
                errors.append(exc)

    def close_at_stop(self, close: Callable[[], None]) -> None:
        """Call ``close()`` at the start of :meth:`stop` (what lives in the coordinator's
        rclpy context, e.g. a ``TopicWatch``, ends before the context does)."""
        self._closed_at_stop.append(close)

    def forget_at_stop(self, close: Callable[[], None]) -> None:
        """Undo :meth:`close_at_stop` (``close`` ran already); unknown ones are ignored."""
        if close in self._closed_at_stop:
            self._closed_at_stop.remove(close)

    def _close_observers(self) -> None:
        closers, self._closed_at_stop = self._closed_at_stop, []
        for close in reversed(closers):
            try:
                close()
            except Exception:
                log.exception("faultplane: closing %r at stop failed", close)

    def _end_children(self) -> None:
        if self._hosts is not None:
            self._hosts.stop_children()
        if self._launcher is not None:
            self._launcher.stop_all()

    def _forget_faults(self) -> None:
        if self._fault_set is not None:
            self._fault_set.close()

    def _stop_in_process_agent(self) -> None:
        if self._in_process_agent:
            agent = faultplane_agent.current()
            if agent is not None and agent.session_id == self.session_id:
                faultplane_agent.stop()

    def _close_graph(self) -> None:
        graph, self._graph = self._graph, None
        if graph is not None:
            try:
                graph.close()
            except Exception:
                log.debug("graph close failed", exc_info=True)

    def _close_control_plane(self) -> None:
        control, self._control = self._control, None
        if control is not None:
            control.close()

    def _remove_zombie_shm(self) -> None:
        # What the graph's SIGKILLed processes left in /dev/shm (dead owners only).
        shm.remove_zombie_segments(shm.snapshot() - self._shm_at_start)

    def _leave_current(self) -> None:
        with _current_lock:
            if self in _current:
                _current.remove(self)
                _export_current_environment()

    def _release_domain(self) -> None:
        domain, self._domain = self._domain, None
        if domain is not None:
            domain.release()

    def _remove_run_dir(self) -> None:
        if not self._keep_run_dir and self.run_dir != Path():
            shutil.rmtree(self.run_dir, ignore_errors=True)

    # ------------------------------------------------------------------ environment
    @property
    def run_environment(self) -> dict[str, str]:
        """The ROS variables this run exports to ``os.environ`` while it is the innermost."""
        return dict(self._run_environment)

    def _ros_environment(self) -> dict[str, str]:
        env = {
            "ROS_DOMAIN_ID": str(self.domain_id),
            "ROS_AUTOMATIC_DISCOVERY_RANGE": self.discovery_range,
            "AMENT_PREFIX_PATH": os.environ.get("AMENT_PREFIX_PATH") or sys.prefix,
        }
        if self.transport == "udp":
            env["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
        return env

    def _write_session_file(self) -> None:
        _write_private(self.run_dir / "session.json", json.dumps(self.session_description()))

    def session_description(self) -> dict[str, Any]:
        """What ``<run_dir>/session.json`` holds: how a process started elsewhere joins.

        ``environment`` is the graph's part of what :meth:`env` gives a child (domain,
        discovery range, transports, and this process's middleware settings if set);
        ``faultplane run`` exports it, so a node started from another shell joins the
        graph and not domain 0. ``native_socket`` is the relay's socket once native
        processes have one (``faultplane run --native``), else None; ``command_socket``
        the local command socket (``FAULTPLANE_COMMAND_SOCKET``), None when it is off.
        """
        self._require_started()
        environment = {k: os.environ[k] for k in INHERITED_GRAPH_VARIABLES if k in os.environ}
        environment.update(self._ros_environment())
        return {"endpoint": self.endpoint, "session": self.session_id,
                "secret_file": str(self.secret_file), "domain_id": self.domain_id,
                "tls_config": str(self.tls_file) if self.tls_file else None,
                "native_socket": (str(self._relay.socket_path) if self._relay is not None
                                  else None),
                "command_socket": (str(self.control.local_commands.path)
                                   if self.control.local_commands is not None else None),
                "environment": environment}

    def env(self, base: Mapping[str, str] | None = None, *, agent: bool = True,
            native: bool = False) -> dict[str, str]:
        """The environment a child needs to join this run.

        ``base`` defaults to this process's environment. With ``agent=False`` the child
        joins the ROS domain but gets no agent (a publisher "outside faultplane"). With
        ``native=True`` it runs on rmw_faultplane (any executable on rcl: C, C++ or
        Python; see docs/architecture.md, "The native layer") instead of the Python
        agent: the ROS libraries on ``LD_LIBRARY_PATH``, libpython and the shim preloaded.
        """
        self._require_started()
        if not isinstance(native, bool):
            raise TypeError(f"native must be a bool, got {type(native).__name__}")
        env = dict(os.environ if base is None else base)
        for key in (protocol.ENV_ENDPOINT, protocol.ENV_SESSION, protocol.ENV_SECRET,
                    protocol.ENV_SECRET_FILE, protocol.ENV_TLS_CONFIG,
                    protocol.ENV_COMMAND_SOCKET):
            env.pop(key, None)
        env.update(self._ros_environment())
        # The ROS wheels re-exec Python with LD_LIBRARY_PATH and mark the child; a child
        # with the mark but not the path cannot load rclpy, so keep both or neither.
        libdir = os.path.join(sys.prefix, "lib")
        if env.get("_ROS_WHEELS_BOOTSTRAP_COMPLETE") and libdir not in env.get(
                "LD_LIBRARY_PATH", "").split(os.pathsep):
            env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE")
        bootstrap = faultplane_agent.bootstrap_dir()
        path = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and p != bootstrap]
        if native:
            env.update(native_layer.runtime_environment(env))
            env.pop(native_layer.ENV_SOCKET, None)
            if agent:
                env[native_layer.ENV_SOCKET] = str(self._native_relay().socket())
                self._write_session_file()  # now with the relay's socket
        if agent and not native:
            env["PYTHONPATH"] = os.pathsep.join([bootstrap, *path])
            env[protocol.ENV_ENDPOINT] = self.endpoint
            env[protocol.ENV_SESSION] = self.session_id
            env[protocol.ENV_SECRET_FILE] = str(self.secret_file)
            env.update(runtime_environment(env))
            if self.tls_file is not None:
                env[protocol.ENV_TLS_CONFIG] = str(self.tls_file)
            if self.control.local_commands is not None:
                env[protocol.ENV_COMMAND_SOCKET] = str(self.control.local_commands.path)
        elif path:
            env["PYTHONPATH"] = os.pathsep.join(path)
        else:
            env.pop("PYTHONPATH", None)
        env.setdefault("PYTHONUNBUFFERED", "1")
        return env

    def _native_relay(self) -> NativeRelay:
        with self._relay_lock:
            if self._relay is None:
                directory = self.run_dir / "native"
                _private_directory(directory)
                local = self.control.local_commands
                self._relay = NativeRelay(
                    directory, self.launcher,
                    lambda: relay_environment(self.env(agent=False), self.endpoint,
                                              self.session_id, str(self.secret_file),
                                              self.tls_file,
                                              local.path if local is not None else None),
                    on_start=local.trust_relay if local is not None else lambda pid: None)
            return self._relay

    # ------------------------------------------------------------------ processes
    @overload
    def spawn(self, argv: Sequence[str], *, name: str | None = ..., respawn: bool = ...,
              respawn_delay: float = ..., agent: bool = ..., native: bool = ...,
              env: Mapping[str, str] | None = ..., inherit_env: bool = ...,
              cwd: str | os.PathLike[str] | None = ..., host: None = ...) -> ChildProcess: ...

    @overload
    def spawn(self, argv: Sequence[str], *, name: str | None = ..., respawn: bool = ...,
              respawn_delay: float = ..., agent: bool = ..., native: bool = ...,
              env: Mapping[str, str] | None = ..., inherit_env: bool = ...,
              cwd: str | os.PathLike[str] | None = ..., host: str) -> RemoteChild: ...

    def spawn(self, argv: Sequence[str], *, name: str | None = None, respawn: bool = False,
              respawn_delay: float = 1.0, agent: bool = True, native: bool = False,
              env: Mapping[str, str] | None = None, inherit_env: bool = True,
              cwd: str | os.PathLike[str] | None = None,
              host: str | None = None) -> ChildProcess | RemoteChild:
        """Start ``argv`` as a child of this run (with an agent unless ``agent=False``).

        ``env`` adds to (or overrides) this process's environment; with
        ``inherit_env=False`` it is the child's whole environment instead (a child
        without ``HOME`` cannot start rclpy: it has no logging directory). Either way the
        run's own variables (:meth:`env`) are added. Output goes to
        ``<run_dir>/logs/<name>.log``. With ``respawn=True`` the child is restarted
        ``respawn_delay`` seconds after each exit, like launch_ros ``Node(respawn=True)``;
        every run gets an agent and the active faults. With ``native=True`` the child runs
        on rmw_faultplane (:meth:`env`): any executable on rcl, a C or C++ node too.

        ``host``: start it on that host instead, through its host agent (``faultplane
        host``, see docs/integration.md): with the run's environment there (``env`` adds
        to the host agent's; ``inherit_env`` does not apply), ended at the stop; returns a
        :class:`~faultplane.hosts.RemoteChild`. :class:`~faultplane.hosts.HostUnavailable`
        if no host agent of that name answers within 10 s.
        """
        self._require_started()
        assert self._launcher is not None
        if env is not None and not isinstance(env, Mapping):
            raise TypeError(f"env must be a mapping of str to str, got {type(env).__name__}")
        if not isinstance(inherit_env, bool):
            raise TypeError(f"inherit_env must be a bool, got {type(inherit_env).__name__}")
        if host is not None:
            protocol.check_host_name(host)
            return self.hosts.spawn(host, argv, name=name, respawn=respawn,
                                    respawn_delay=respawn_delay, agent=agent, env=env,
                                    cwd=None if cwd is None else os.fspath(cwd))
        base = {**os.environ, **(env or {})} if inherit_env else dict(env or {})
        return self._launcher.spawn(argv, self.env(base, agent=agent, native=native),
                                    name=name, respawn=respawn, respawn_delay=respawn_delay,
                                    cwd=cwd, agent=agent)

    def children(self) -> list[ChildProcess]:
        """Every child this coordinator started (with their runs)."""
        return self._launcher.children() if self._launcher is not None else []

    @property
    def hosts(self) -> Hosts:
        """The run's host agents (``faultplane host`` on other machines)."""
        self._require_started()
        if self._hosts is None:
            self._hosts = Hosts(self.control)
        return self._hosts

    @property
    def launcher(self) -> Launcher:
        self._require_started()
        assert self._launcher is not None
        return self._launcher

    # ------------------------------------------------------------------ agents & graph
    @property
    def control(self) -> ControlPlane:
        self._require_started()
        assert self._control is not None
        return self._control

    @property
    def graph(self) -> GraphView:
        self._require_started()
        assert self._graph is not None
        return self._graph

    def agents(self) -> list[AgentInfo]:
        """The agents connected now: pid, host, nodes (fully qualified) and endpoints."""
        return self.control.agents()

    def wait_for(self, nodes: Iterable[str] = (), timeout: float = 30.0, *,
                 agents: int = 0) -> list[AgentInfo]:
        """Wait until every named node is up on Zenoh (an agent hosts it) and on the graph.

        ``nodes`` are fully-qualified names; ``agents`` waits for at least that many
        agents as well. Raises TimeoutError listing what is missing and the tail of each
        child's log, or at once ChildExitedError when a child exits with an error (see
        :meth:`failed_children`). For nodes that have no agent, use :meth:`wait_for_graph`.
        """
        from .names import validate_node_name

        wanted = [validate_node_name(n) for n in nodes]
        control = self.control
        started = time.time()
        deadline = time.monotonic() + timeout

        def missing_on_zenoh() -> list[str]:
            hosted = {n for a in control.agents() for n in a.nodes}
            return [n for n in wanted if n not in hosted]

        control.wait(lambda: (not missing_on_zenoh() and len(control.agents()) >= agents)
                     or bool(self.failed_children(since=started)), timeout)
        self._raise_if_failed(started, missing_on_zenoh(), [], timeout)
        zenoh_missing = missing_on_zenoh()
        graph_missing = self._wait_graph(wanted, deadline, started)
        if zenoh_missing or graph_missing or len(control.agents()) < agents:
            raise TimeoutError(self._missing_report(zenoh_missing, graph_missing, agents,
                                                    timeout))
        return control.agents()

    def wait_for_graph(self, nodes: Iterable[str], timeout: float = 30.0) -> None:
        """Wait until every named node is visible on the ROS graph (agent or not).

        Fails at once, as :meth:`wait_for` does, when a child exits with an error.
        """
        from .names import validate_node_name

        wanted = [validate_node_name(n) for n in nodes]
        started = time.time()
        missing = self._wait_graph(wanted, time.monotonic() + timeout, started)
        if missing:
            raise TimeoutError(self._missing_report([], missing, 0, timeout))

    def failed_children(self, since: float = 0.0) -> list[ChildProcess]:
        """Children whose latest run ended with an error and that will not be back.

        Those that do not respawn, whose latest run ended with a non-zero code (or a
        signal), and either ended at or after ``since`` (``time.time()``) or had an agent
        that never reported a node (they never came up). A node that was up and was
        killed on purpose before ``since`` does not count.
        """
        control = self.control
        came_up = {a.pid for a in [*control.agents(), *control.lost_agents().values()]
                   if a.came_up}
        failed = []
        for child in self.children():
            if child.respawn or child.is_running() or not child.runs:
                continue
            run = child.runs[-1]
            if run.returncode in (None, 0) or run.ended_at is None:
                continue
            if run.ended_at >= since or (child.agent and run.pid not in came_up):
                failed.append(child)
        return failed

    def _raise_if_failed(self, since: float, zenoh_missing: list[str],
                         graph_missing: list[str], timeout: float) -> None:
        failed = self.failed_children(since)
        if not failed:
            return
        child = failed[0]
        code = child.returncode
        assert code is not None
        missing = sorted(set(zenoh_missing) | set(graph_missing))
        waited = f" while waiting for {', '.join(missing)}" if missing else ""
        raise ChildExitedError(
            f"faultplane: {child.name} (pid {child.pid}) exited with {code}{waited}\n"
            + self._missing_report(zenoh_missing, graph_missing, 0, timeout, header=False),
            child, code)

    def _wait_graph(self, wanted: list[str], deadline: float, since: float) -> list[str]:
        graph = self.graph

        def missing_now() -> list[str]:
            visible = graph.node_names()
            missing = [n for n in wanted if n not in visible]
            if missing:
                self._raise_if_failed(since, [], missing, 0.0)
            return missing

        return poll_graph(missing_now, lambda missing: not missing, deadline)

    def _missing_report(self, zenoh_missing: list[str], graph_missing: list[str],
                        agents: int, timeout: float, *, header: bool = True) -> str:
        lines = [f"faultplane: not ready after {timeout:.1f} s"] if header else []
        if zenoh_missing:
            lines.append(f"  nodes no agent reports: {', '.join(zenoh_missing)}")
        if graph_missing:
            lines.append(f"  nodes not on the ROS graph: {', '.join(graph_missing)}")
        connected = self.control.agents()
        if agents and len(connected) < agents:
            lines.append(f"  agents connected: {len(connected)} of {agents}")
        lines.append("  agents: " + (", ".join(
            f"pid {a.pid} {a.nodes}" for a in connected) or "none"))
        for child in self.children():
            state = "running" if child.is_running() else f"exited {child.returncode}"
            lines.append(f"  --- {child.name} (pid {child.pid}, {state}), log tail:")
            lines.extend("    " + line for line in child.log_tail(15).splitlines())
        return "\n".join(lines)

    # ------------------------------------------------------------------ fault set
    @property
    def fault_set(self) -> FaultSet:
        """The run's active faults (kept after the stop, closed, for blocks still open)."""
        if self._fault_set is None:
            self._require_started()
            raise RuntimeError("the Coordinator is still starting")
        return self._fault_set

    def installed_faults(self, timeout: float | None = None) -> dict[str, list[str]]:
        """Ask every agent which fault ids it has installed now: ``{agent_id: [ids]}``.

        After a block's exit, or a failed entry, every list is empty.
        """
        self._require_started()
        return self.fault_set.installed(timeout or None)

    def active_faults(self) -> list[protocol.FaultSpec]:
        """The faults whose blocks are open now."""
        return self._fault_set.active() if self._fault_set is not None else []

    @property
    def keeps_run_dir(self) -> bool:
        """Whether the run directory outlives the coordinator (``keep_run_dir`` or a
        given ``run_dir``)."""
        return self._keep_run_dir

    # ------------------------------------------------------------------ events
    def add_event_listener(self, listener: Callable[[dict[str, Any]], None]) -> None:
        """``listener(event_dict)`` for agent, process and fault events of this run: the
        timeline's JSON of each event (:mod:`faultplane.events`; typed: ``events``)."""
        def as_dict(event: Event) -> None:
            listener(event.to_dict())

        self._dict_listeners[listener] = as_dict
        self.events.subscribe(as_dict)

    def remove_event_listener(self, listener: Callable[[dict[str, Any]], None]) -> None:
        as_dict = self._dict_listeners.pop(listener, None)
        if as_dict is not None:
            self.events.unsubscribe(as_dict)

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        """A JSON-able snapshot: session, agents, children, active faults.

        Faults carry their public parameters and counters read from the agents now.
        """
        from . import status

        agents = self._control.agents() if self._control is not None else []
        active = self.active_faults()
        acks = {} if self._control is None else status.read_counters(self._control, agents,
                                                                     active)
        return {
            "session": self.session_id,
            "endpoint": self.endpoint,
            "domain_id": getattr(self, "domain_id", None),
            "agents": [{"agent": a.agent_id, "pid": a.pid, "host": a.host, "nodes": a.nodes,
                        "publishers": a.publishers, "subscriptions": a.subscriptions,
                        "services": a.services,
                        "faults": [status.installed_fault(f, acks.get(a.agent_id))
                                   for f in a.faults],
                        "in_process": a.in_process, "fastpath": a.fastpath,
                        "clock_offset": a.clock_offset,
                        "clock_uncertainty": (a.clock_uncertainty if a.clock_offset is not None
                                              else None)} for a in agents],
            "children": [{"name": c.name, "pid": c.pid, "running": c.is_running(),
                          "restarts": c.restarts, "log": str(c.log_path)}
                         for c in self.children()],
            "faults": [status.active_fault(s, acks) for s in active],
        }

    def _require_started(self) -> None:
        if not self.started:
            raise RuntimeError("the Coordinator is not started (use `with Coordinator():`)")
