"""``faultplane host``: the host agent, a run's process control on another machine.

It joins the run over Zenoh like any agent (the transport password derived from the run's
secret, TLS when the session file names settings; every command signed and addressed to
this host) and does on its host what the coordinator does on its own: starts processes
with the run's environment (``Coordinator.spawn(argv, host=...)``), respawns them, signals
them and reports their state with psutil (``kill_node``, ``pause_node`` on a node of this
host), scans this host's processes for a node without an agent (the coordinator's psutil
scan, :func:`~.processes.lookup.scan_processes`, run here), ends them when the
coordinator stops or when this agent exits, and answers clock probes (the host's offset
from the coordinator's clock).

A lost coordinator link does not end the processes (a cut link comes back; the node
agents revert their faults on their own); the coordinator's ``stop_children`` does, as
does SIGTERM / SIGINT of this process.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import signal
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import psutil

from faultplane_agent import protocol
from faultplane_agent.zenoh_link import ChannelWorkers, connect_auth, peer_config

from .launcher import ChildProcess, Launcher
from .names import validate_node_name
from .processes.lookup import process_domain_value, scan_processes
from .processes.start_times import boot_time_error
from .processes.stops import threads_stopped

log = logging.getLogger("faultplane.host_agent")


class HostAgent:
    """One host's agent: a Zenoh session, a queryable for commands, a launcher."""

    def __init__(self, *, endpoint: str, session_id: str, secret: bytes, name: str,
                 child_env: dict[str, str], graph_env: dict[str, str],
                 tls: dict[str, Any] | None = None, log_dir: Path | None = None) -> None:
        """``child_env``: the whole environment of a child with an agent (the run's
        variables over this process's); ``graph_env``: the graph's variables, over this
        process's environment for a child without an agent."""
        self.name = protocol.check_host_name(name)
        self.endpoint = endpoint
        self.session_id = session_id
        self._secret = secret
        self._tls = tls
        self._child_env = dict(child_env, **{protocol.ENV_HOST_NAME: self.name})
        plain = {k: v for k, v in os.environ.items() if not k.startswith("FAULTPLANE_")}
        self._graph_env = dict(plain, **graph_env, **{protocol.ENV_HOST_NAME: self.name})
        # The run's ROS domain, as this host's nodes get it: what a scan for a node matches.
        self.domain_id = process_domain_value(self._graph_env.get("ROS_DOMAIN_ID")) or 0
        # A temporary directory is this agent's to remove once its children are gone (as
        # the coordinator's run directory; its guardian removes it if this agent is
        # killed); a given one is kept.
        self._owns_log_dir = log_dir is None
        self.log_dir = log_dir or Path(tempfile.mkdtemp(prefix=f"faultplane-host-{name}-"))
        self._launcher = self._new_launcher()
        self._launcher_lock = threading.Lock()
        self._replay = protocol.ReplayGuard()
        self._workers = ChannelWorkers("faultplane-host")
        self._session: Any = None
        self._declared: list[Any] = []
        self.coordinator_present = threading.Event()
        # Pids this agent SIGSTOPped for pause_node: continued if the coordinator goes
        # (what the guardian does for the coordinator's own host).
        self._paused: set[int] = set()
        self._paused_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        import zenoh

        self._session = session = zenoh.open(peer_config(
            connect=[self.endpoint], tls=self._tls, auth=connect_auth(self._secret)))
        fifo = zenoh.handlers.FifoChannel
        sid = self.session_id
        commands = session.declare_queryable(protocol.host_command_key(sid, self.name), fifo(64))
        coordinator = session.liveliness().declare_subscriber(
            protocol.coordinator_token_key(sid), fifo(16), history=True)
        token = session.liveliness().declare_token(protocol.host_token_key(sid, self.name))
        self._declared = [commands, coordinator, token]
        self._workers.drain(commands, self._serve, "cmd")
        self._workers.drain(coordinator, self._coordinator_sample, "coord")
        log.info("faultplane host agent %s joined session %s at %s", self.name, sid,
                 self.endpoint)

    def close(self) -> None:
        """End the processes this agent started, then leave the run. Idempotent."""
        self.resume_paused()
        with self._launcher_lock:
            self._launcher.stop_all()
        declared, self._declared = self._declared, []
        session, self._session = self._session, None
        self._workers.close(declared, session)
        if self._owns_log_dir:
            shutil.rmtree(self.log_dir, ignore_errors=True)

    def _new_launcher(self) -> Launcher:
        return Launcher(self.log_dir,
                        remove_after_crash=self.log_dir if self._owns_log_dir else None)

    def _coordinator_sample(self, sample: Any) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self.coordinator_present.set()
            log.info("faultplane host agent %s: coordinator present", self.name)
        else:
            self.coordinator_present.clear()
            log.warning("faultplane host agent %s: coordinator gone (its processes stay; "
                        "their agents revert their faults)", self.name)
            self.resume_paused()

    def resume_paused(self) -> None:
        """SIGCONT every process paused through this agent (its coordinator is gone)."""
        with self._paused_lock:
            paused, self._paused = sorted(self._paused), set()
        for pid in paused:
            with contextlib.suppress(psutil.Error):
                psutil.Process(pid).send_signal(signal.SIGCONT)
                log.warning("faultplane host agent %s: resumed pid %d (paused by a "
                            "coordinator that is gone)", self.name, pid)

    # ------------------------------------------------------------------ commands
    def _serve(self, query: Any) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            env = protocol.verify(self._secret, self.session_id, payload,
                                  replay_guard=self._replay, recipient=self.name)
        except protocol.ProtocolError as exc:
            log.warning("faultplane host agent %s rejected a command: %s", self.name, exc)
            return
        try:
            body = self.execute(env.kind, env.body)
            body.setdefault("ok", True)
        except Exception as exc:  # a bad command must not end the agent
            log.warning("faultplane host agent %s could not execute %s: %s", self.name,
                        env.kind, exc)
            body = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        body.update(host=self.name, time=time.time())
        query.reply(protocol.host_command_key(self.session_id, self.name),
                    protocol.sign(self._secret, self.session_id, protocol.MSG_ACK, body,
                                  re=env.id))

    def execute(self, kind: str, body: dict[str, Any]) -> dict[str, Any]:
        """Run one verified command; the ack's body."""
        if kind == protocol.CMD_SPAWN:
            return self._spawn(body)
        if kind == protocol.CMD_SIGNAL:
            return self._signal(int(body["pid"]), int(body["signal"]))
        if kind == protocol.CMD_PROCESS:
            return self.process_state(int(body["pid"]))
        if kind == protocol.CMD_STOP_CHILDREN:
            with self._launcher_lock:
                old, self._launcher = self._launcher, self._new_launcher()
            old.stop_all()
            return {}
        if kind == protocol.CMD_CLOCK:
            return {}  # the reply's ``time`` is the answer
        if kind == protocol.CMD_FIND_NODE:
            return self.find_node(body)
        raise ValueError(f"unknown host command {kind!r}")

    def _spawn(self, body: dict[str, Any]) -> dict[str, Any]:
        argv = body.get("argv")
        if not (isinstance(argv, list) and argv and all(isinstance(a, str) for a in argv)):
            raise TypeError("argv must be a non-empty list of strings")
        extra = body.get("env") or {}
        if not (isinstance(extra, dict) and all(isinstance(k, str) and isinstance(v, str)
                                                for k, v in extra.items())):
            raise TypeError("env must be an object of strings")
        agent = bool(body.get("agent", True))
        env = {**(self._child_env if agent else self._graph_env), **extra}
        with self._launcher_lock:
            child = self._launcher.spawn(argv, env, name=body.get("name"),
                                         respawn=bool(body.get("respawn", False)),
                                         respawn_delay=float(body.get("respawn_delay", 1.0)),
                                         cwd=body.get("cwd"), agent=agent)
        return {"pid": child.pid, "name": child.name, "log": str(child.log_path)}

    def find_node(self, body: dict[str, Any]) -> dict[str, Any]:
        """This host's live processes whose command line names node ``name`` (in the run's
        domain, without ``exclude``; ``created_after``: a ``time.time()`` of this host),
        with the names their command lines give them: the coordinator's own psutil scan,
        for a node without an agent on this host."""
        name = validate_node_name(body.get("name"))
        exclude = body.get("exclude") or []
        if not (isinstance(exclude, list) and all(
                isinstance(p, int) and not isinstance(p, bool) for p in exclude)):
            raise TypeError("exclude must be a list of pids")
        created_after = body.get("created_after")
        if created_after is not None and (isinstance(created_after, bool)
                                          or not isinstance(created_after, int | float)):
            raise TypeError("created_after must be a time.time() or null")
        same = body.get("same_cmdline")
        if same is not None and not (isinstance(same, list)
                                     and all(isinstance(a, str) for a in same)):
            raise TypeError("same_cmdline must be a list of strings or null")
        hits = scan_processes(name, self.domain_id, exclude=exclude,
                              created_after=created_after, same_cmdline=same)
        return {"processes": [
            {"pid": hit.process.pid, "create_time": hit.create_time, "cmdline": hit.cmdline,
             "explicit": sorted(hit.names.explicit), "implicit": sorted(hit.names.implicit)}
            for hit in hits]}

    def _child(self, pid: int) -> ChildProcess | None:
        with self._launcher_lock:
            return self._launcher.child_by_pid(pid)

    def _signal(self, pid: int, sig: int) -> dict[str, Any]:
        try:
            psutil.Process(pid).send_signal(sig)
        except psutil.NoSuchProcess:
            return {"ok": False, "gone": True, "error": f"no process {pid} on {self.name}"}
        with self._paused_lock:
            if sig == signal.SIGSTOP:
                self._paused.add(pid)
            elif sig in (signal.SIGCONT, signal.SIGKILL):
                self._paused.discard(pid)
        return {}

    def process_state(self, pid: int) -> dict[str, Any]:
        """Whether ``pid`` lives on this host, its status, and how it ended if it did."""
        child = self._child(pid)
        run = next((r for r in child.runs if r.pid == pid), None) if child else None
        if run is not None and run.ended_at is not None:
            return {"alive": False, "exited_at": run.ended_at, "returncode": run.returncode}
        try:
            proc = psutil.Process(pid)
            with proc.oneshot():
                # NoSuchProcess must still reach the handler below (the process is gone).
                status, cmdline = proc.status(), proc.cmdline()
                created = proc.create_time() + boot_time_error()
        except psutil.NoSuchProcess:
            # A child reaped by its supervisor a moment before it recorded the end: wait
            # for the record (its return code), briefly.
            if child is not None and run is not None and child.wait_run_end(run, 2.0):
                return {"alive": False, "exited_at": run.ended_at,
                        "returncode": run.returncode}
            return {"alive": False, "exited_at": time.time(), "returncode": None}
        if status == psutil.STATUS_ZOMBIE and run is None:
            return {"alive": False, "exited_at": time.time(), "returncode": None}
        return {"alive": True, "status": status, "create_time": created, "cmdline": cmdline,
                "threads_stopped": threads_stopped(pid)}


# ---------------------------------------------------------------------- command line


def add_host_parser(add_parser: Any) -> None:
    from . import cli

    host = add_parser("host", help="the host agent: process control for a run on this host")
    cli.connection_arguments(host)
    host.add_argument("--name", help="the host's name in the run (default: the host name, "
                                     f"{socket.gethostname()!r} here)")
    host.add_argument("--log-dir", type=Path,
                      help="keep the logs of the processes it starts there (default: a "
                           "temporary directory, removed when the host agent ends)")
    host.set_defaults(func=cmd_host)


def cmd_host(args: argparse.Namespace) -> int:
    from . import cli

    connection = cli.resolve_connection(args)
    name = args.name or socket.gethostname()
    try:
        protocol.check_host_name(name)
    except ValueError as exc:
        raise cli.UsageError(f"--name: {exc}") from None
    try:
        secret = protocol.read_secret(connection.agent_env)
    except (OSError, ValueError) as exc:
        raise cli.UsageError(f"cannot read the secret: {exc}") from None
    assert secret is not None
    tls = cli.read_tls_settings(connection.agent_env)
    log_dir = args.log_dir
    if log_dir is not None:
        try:
            log_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise cli.UsageError(f"--log-dir: {exc}") from None
    child_env = cli.run_environment(connection, dict(os.environ))
    agent = HostAgent(endpoint=connection.endpoint, session_id=connection.session,
                      secret=secret, name=name, child_env=child_env,
                      graph_env=dict(connection.graph_env), tls=tls, log_dir=log_dir)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    agent.start()
    print(f"faultplane host {name}: dialing {connection.endpoint} for session "
          f"{connection.session}", flush=True)
    try:
        stop.wait()
    finally:
        agent.close()
    return 0
