"""The agent of one process: registry + fault table + session, and the start/stop API.

There is at most one agent per process. ``start`` is what the bootstrap calls (from the
environment) and what the coordinator calls for the in-process agent of the test process.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from . import fast_plan, patches, protocol
from .action_routing import ActionRouting
from .fault_table import FaultTable
from .local_commands import client_from_environment
from .publish_hook import PublishHooks, StartupGate, attach_publisher, detach_publisher
from .registry import Registry, ServiceEntry
from .service_chain import ServiceChain
from .session import AgentSession
from .tap import Tap
from .zenoh_link import check_endpoint

log = logging.getLogger("faultplane.agent")

# Executables that inherit a coordinator's environment but are not nodes under test.
DENIED_EXECUTABLES = frozenset({
    "ros2", "_ros2_daemon", "pip", "pip3", "colcon", "rosdep", "faultplane", "ruff", "mypy",
})
DENIED_MODULES = frozenset({"pip", "ros2cli.daemon", "mypy", "ruff", "venv", "ensurepip"})

# What the agent cannot run without (imported lazily, so the bootstrap checks first).
# cloudpickle is needed by corrupt_topic only: without it that install is refused.
AGENT_DEPENDENCIES = ("zenoh", "wrapt", "orjson")

# How long a new process's first publishes and takes may wait for the agent to learn
# the active faults (see StartupGate); FAULTPLANE_STARTUP_GATE_S overrides it.
STARTUP_GATE_S = 2.0
MAX_STARTUP_GATE_S = 60.0

_agent: Agent | None = None
_agent_lock = threading.Lock()


class Agent(ActionRouting):
    """Everything the agent does inside one host process."""

    def __init__(self, endpoint: str, session_id: str, secret: bytes, *,
                 in_process: bool = False, tls: dict[str, Any] | None = None) -> None:
        self.agent_id = protocol.new_agent_id()
        self.session_id = session_id
        self.in_process = in_process
        self.registry = Registry()
        self.session = AgentSession(endpoint, session_id, secret, self.agent_id,
                                    on_command=self.handle_command, state=self.state,
                                    on_coordinator=self.coordinator_changed, tls=tls)
        self.faults = FaultTable(self.registry, events=self.session.publish_event)
        self.hooks = PublishHooks()
        self.tap = Tap(self.session, secret, self.hooks)
        self.registry.add_listener(self.session.mark_state_dirty)
        self._commands: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
            protocol.CMD_INSTALL: self._install,
            protocol.CMD_REMOVE: self._remove,
            protocol.CMD_COUNTERS: lambda body: {"counters": self.faults.counters()},
            protocol.CMD_TAP: self.tap.command,
            protocol.CMD_START_SCHEDULE: self._start_schedule,
        }
        self.synced = threading.Event()
        self.gate = StartupGate(self.synced, time.monotonic() + startup_gate_s())
        self.local_commands = client_from_environment(session_id, self.agent_id,
                                                      self.session.run_local_command)

    def start(self) -> None:
        patches.install(self)
        log.info("faultplane agent: publisher plans on the %s path", fast_plan.DESCRIPTION)
        self.session.start()
        if self.local_commands is not None:
            self.local_commands.start()
        os.register_at_fork(after_in_child=self._after_fork_in_child)

    def stop(self) -> None:
        self.faults.clear()
        self.tap.stop()
        if self.local_commands is not None:
            self.local_commands.close()
        self.session.close()
        patches.uninstall()

    def _after_fork_in_child(self) -> None:
        # A forked child cannot talk to the coordinator, so it must not stay faulted.
        # No locks here: threads that held them did not survive the fork.
        patches.forget_observer_in_forked_child()
        self.faults.forget_in_forked_child()
        if self.local_commands is not None:
            self.local_commands.forget_in_forked_child()

    # ------------------------------------------------------------------ rclpy observer
    def node_created(self, node: Any) -> None:
        self.registry.add_node(node)
        self.faults.endpoint_added()  # a fault on nodes may target it

    def node_destroyed(self, node: Any) -> None:
        for entry in self.registry.remove_node(node):
            publisher = entry.ref()
            if publisher is not None:
                detach_publisher(publisher)

    def publisher_created(self, node: Any, publisher: Any) -> None:
        entry = self.registry.add_publisher(node, publisher)
        if entry is not None:
            attach_publisher(publisher, entry, self.hooks)
            if not self.synced.is_set():
                entry.interceptor = self.gate
            self.faults.endpoint_added()

    def publisher_destroyed(self, node: Any, publisher: Any) -> None:
        if publisher is not None:
            detach_publisher(publisher)
            self.registry.remove_publisher(publisher)

    def subscription_created(self, node: Any, subscription: Any, raw: bool) -> None:
        self.registry.add_subscription(node, subscription, raw)
        self.faults.endpoint_added()

    def subscription_destroyed(self, node: Any, subscription: Any) -> None:
        if subscription is not None:
            self.faults.subscription_removed(subscription)
            self.registry.remove_subscription(subscription)

    def service_created(self, node: Any, endpoint: Any, role: str) -> None:
        if self.registry.add_service(node, endpoint, role) is not None:
            self.faults.endpoint_added()

    def service_destroyed(self, node: Any, endpoint: Any) -> None:
        if endpoint is not None:
            self.registry.remove_service(endpoint)

    def _service_chain(self, endpoint: Any) -> tuple[ServiceEntry, ServiceChain] | None:
        entry = self.registry.service_entry(endpoint)
        chain = entry.interceptor if entry is not None else None
        return (entry, chain) if entry is not None and isinstance(chain, ServiceChain) else None

    def startup_gate_open(self) -> bool:
        return self.gate.is_open

    def before_take(self) -> None:
        """An executor is about to take a message or call: the fault set first (bounded)."""
        self.gate.wait()
        if self.gate.is_open:
            patches.open_startup_gate()

    def take_request(self, executor: Any, server: Any) -> Any:
        self.before_take()
        found = self._service_chain(server)
        return found[1].take_request(found[0], server) if found else None

    def take_response(self, executor: Any, client: Any) -> Any:
        self.before_take()
        found = self._service_chain(client)
        if not found:
            return None
        entry, chain = found
        return chain.take_response(entry, client, self.registry.node_object(entry.node))

    def call_async(self, client: Any, request: Any, send: Callable[[Any], Any]) -> Any:
        entry = self.registry.service_entry(client)
        if entry is None:
            return None
        self.before_take()  # a call sent before the sync would miss a client-side fault
        seq = entry.next_seq()  # every call, faulted or not: rcl numbers them the same way
        chain = entry.interceptor
        return chain.call(entry, seq, request, send) if isinstance(chain, ServiceChain) else None

    # ------------------------------------------------------------------ control plane
    def handle_command(self, env: protocol.Envelope) -> dict[str, Any]:
        handler = self._commands.get(env.kind)
        if handler is None:
            raise ValueError(f"unknown command kind {env.kind!r}")
        return handler(env.body)

    def _install(self, body: dict[str, Any]) -> dict[str, Any]:
        spec = protocol.FaultSpec.from_wire(body["fault"])
        result = self.faults.install(spec, mutator_blob=body.get("mutator"))
        # The ack carries what a state publication would: no republish per command.
        return dict(result, **self.faults.describe())

    def _remove(self, body: dict[str, Any]) -> dict[str, Any]:
        result = self.faults.remove(str(body["fault_id"]), int(body.get("generation", 0)))
        return dict(result, **self.faults.describe())

    def _start_schedule(self, body: dict[str, Any]) -> dict[str, Any]:
        return self.faults.start_schedule(str(body["fault_id"]), body["origin"])

    def coordinator_changed(self, alive: bool) -> None:
        if not alive:
            if self.local_commands is not None:
                self.local_commands.coordinator_present(False)
            self.tap.clear()
            removed = self.faults.clear()
            if removed:
                log.warning("faultplane coordinator lost: removed %d fault(s) (fail-safe)",
                            removed)
            return
        try:
            # A fault installed by a command while the set is on its way is newer than it.
            before = set(self.faults.active_ids())
            fault_set = self.session.fetch_fault_set()
            if fault_set is None:
                log.warning("faultplane coordinator did not send its fault set")
            else:
                self.faults.sync(fault_set[0], fault_set[1], removable=before)
        finally:
            self.session.mark_state_dirty()  # the coordinator learns what the sync did
            self.synced.set()
            self.faults.release_gate(self.gate)
            patches.open_startup_gate()
            if self.local_commands is not None:  # joined: commands may come locally
                self.local_commands.coordinator_present(True)

    def state(self) -> dict[str, Any]:
        snap = self.registry.snapshot()
        snap.update({
            "agent": self.agent_id,
            "pid": os.getpid(),
            "host": os.environ.get(protocol.ENV_HOST_NAME) or socket.gethostname(),
            "argv": list(sys.argv),
            "in_process": self.in_process,
            "fastpath": fast_plan.PATH,
        })
        snap.update(self.faults.describe())
        return snap


# ---------------------------------------------------------------------- module API


def current() -> Agent | None:
    """The agent of this process, if one was started."""
    return _agent


def start(endpoint: str, session_id: str, secret: bytes, *, in_process: bool = False,
          tls: dict[str, Any] | None = None) -> Agent:
    """Start this process's agent (idempotent: a second call returns the first agent)."""
    global _agent
    with _agent_lock:
        if _agent is not None:
            return _agent
        agent = Agent(endpoint, session_id, secret, in_process=in_process, tls=tls)
        agent.start()
        _agent = agent
        return agent


def stop() -> None:
    """Stop this process's agent, restoring every fault and rclpy patch."""
    global _agent
    with _agent_lock:
        agent, _agent = _agent, None
    if agent is not None:
        agent.stop()


def _denied() -> str | None:
    exe = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    if exe in DENIED_EXECUTABLES:
        return exe
    orig = list(getattr(sys, "orig_argv", []))
    if "-m" in orig:
        i = orig.index("-m")
        if i + 1 < len(orig) and orig[i + 1] in DENIED_MODULES:
            return str(orig[i + 1])
    extra = os.environ.get(protocol.ENV_DENY, "")
    if exe and exe in {e.strip() for e in extra.split(",") if e.strip()}:
        return exe
    return None


def missing_dependencies() -> list[str]:
    """The agent's dependencies this interpreter cannot import (found, not imported)."""
    import importlib.util

    missing = []
    for name in AGENT_DEPENDENCIES:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            missing.append(name)
    return missing


def startup_gate_s() -> float:
    """The startup gate's bound: ``FAULTPLANE_STARTUP_GATE_S`` (0 to 60 s), else 2 s.

    A value that is not a number in range is ignored with a warning.
    """
    raw = os.environ.get(protocol.ENV_STARTUP_GATE)
    if raw is None:
        return STARTUP_GATE_S
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not 0.0 <= value <= MAX_STARTUP_GATE_S:  # also NaN
        log.warning("faultplane: %s=%r is not a number of seconds within 0..%g; using %g",
                    protocol.ENV_STARTUP_GATE, raw, MAX_STARTUP_GATE_S, STARTUP_GATE_S)
        return STARTUP_GATE_S
    return value


def _configure_logging() -> None:
    level = os.environ.get(protocol.ENV_LOG_LEVEL)
    if level:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("[faultplane %(levelname)s %(name)s] %(message)s"))
        root = logging.getLogger("faultplane")
        root.addHandler(handler)
        root.setLevel(level.upper())


def start_from_environment() -> Agent | None:
    """What the bootstrap runs: start an agent if this process was handed a run."""
    env = os.environ
    endpoint, session_id = env.get(protocol.ENV_ENDPOINT), env.get(protocol.ENV_SESSION)
    if not endpoint or not session_id or env.get(protocol.ENV_DISABLE):
        return None
    _configure_logging()
    denied = _denied()
    if denied:
        log.debug("faultplane agent stays out of %s", denied)
        return None
    try:
        check_endpoint(endpoint, ask_zenoh=False)
    except ValueError as exc:
        log.warning("faultplane: no agent in this process: %s: %s", protocol.ENV_ENDPOINT, exc)
        return None
    missing = missing_dependencies()
    if missing:
        log.warning("faultplane: no agent in this process (%s, Python %d.%d): it cannot "
                    "import %s; install faultplane for this interpreter, or start the "
                    "command with the Python faultplane is installed for", sys.executable,
                    *sys.version_info[:2], ", ".join(missing))
        return None
    secret = protocol.read_secret(env)
    if secret is None:
        log.warning("faultplane: %s is set but no secret was given; agent not started",
                    protocol.ENV_SESSION)
        return None
    return start(endpoint, session_id, secret)
