"""The ``faultplane`` command line: run, status, capture, report.

A user mistake is one line on stderr and exit status 2, never a traceback, and nothing is
started. Each subcommand is a function in :data:`SUBCOMMANDS` that adds its parser
(``add_parser`` is the subparsers' ``add_parser``) and sets ``func``, a function of the
parsed arguments returning the exit status; it raises :class:`UsageError` for a mistake.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from faultplane_agent import bootstrap_dir, protocol
from faultplane_agent import native as native_layer
from faultplane_agent.zenoh_link import runtime_environment

AddParser = Callable[..., argparse.ArgumentParser]

# Variables of session.json's environment that say where software is installed, not
# which graph a node joins: the caller's own value (e.g. a sourced workspace) wins.
CALLER_WINS = frozenset({"AMENT_PREFIX_PATH"})


class UsageError(Exception):
    """A mistake in how the command was called (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """Raises UsageError instead of exiting, and reads ``--flag -inf`` as a value."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.number_flags: set[str] = set()
        self.command_names: list[str] = []

    def error(self, message: str) -> NoReturn:
        raise UsageError(message)

    def parse_known_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                         namespace: argparse.Namespace | None = None
                         ) -> tuple[argparse.Namespace, list[str]]:
        return super().parse_known_args(self._join_numbers(args), namespace)

    def _join_numbers(self, args: Sequence[str] | None) -> list[str] | None:
        # argparse takes "-inf" or "-1e3" after a flag for an option ("expected one
        # argument"): join it to its flag. Never past "--" (the command's own arguments).
        if args is None or not self.number_flags:
            return None if args is None else list(args)
        out: list[str] = []
        tokens = list(args)
        i = 0
        while i < len(tokens):
            token = tokens[i]
            if token == "--":
                out.extend(tokens[i:])
                break
            if token in self.number_flags and i + 1 < len(tokens) and \
                    tokens[i + 1].startswith("-") and _is_number(tokens[i + 1]):
                out.append(f"{token}={tokens[i + 1]}")
                i += 2
                continue
            out.append(token)
            i += 1
        return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def add_number_option(parser: argparse.ArgumentParser, flag: str, **kwargs: Any) -> None:
    """``parser.add_argument(flag, **kwargs)`` for a number that may be negative."""
    parser.add_argument(flag, **kwargs)
    if isinstance(parser, _Parser):
        parser.number_flags.add(flag)


def check_seconds(flag: str, value: float) -> float:
    """``value`` if it is a finite number of seconds > 0, else UsageError."""
    if not (math.isfinite(value) and value > 0):
        raise UsageError(f"{flag} must be > 0 and finite, got {value:g}")
    return value


# ---------------------------------------------------------------------- connection


def _connection_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", metavar="ENDPOINT",
                        help=f"coordinator endpoint, e.g. tcp/127.0.0.1:7447 "
                             f"(default: ${protocol.ENV_ENDPOINT})")
    parser.add_argument("--session", metavar="ID",
                        help=f"session id of the run (default: ${protocol.ENV_SESSION})")
    parser.add_argument("--secret-file", metavar="PATH",
                        help=f"file holding the run's secret (default: "
                             f"${protocol.ENV_SECRET_FILE} or ${protocol.ENV_SECRET})")
    parser.add_argument("--session-file", metavar="PATH",
                        help="a run's session.json (written into the coordinator's run_dir); "
                             "run also exports the graph's environment from it")


@dataclass
class Connection:
    """How to reach a run, from flags, a session file or the environment."""

    endpoint: str
    session: str
    # The secret's variable; FAULTPLANE_TLS_CONFIG for TLS; FAULTPLANE_COMMAND_SOCKET.
    agent_env: dict[str, str]
    graph_env: dict[str, str] = field(default_factory=dict)  # session.json's environment
    native_socket: str | None = None  # the relay of native processes (session.json)


def _read_session_file(path: str) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot read session file {path}: {exc}") from None
    if not isinstance(data, dict):
        raise UsageError(f"cannot read session file {path}: not a JSON object")
    return data


def _graph_env(data: dict[str, Any], path: str) -> dict[str, str]:
    environment = data.get("environment")
    if environment is None:  # a session file of an older coordinator
        domain = data.get("domain_id")
        return {"ROS_DOMAIN_ID": str(domain)} if isinstance(domain, int) else {}
    if not (isinstance(environment, dict) and all(
            isinstance(k, str) and isinstance(v, str) for k, v in environment.items())):
        raise UsageError(f"session file {path}: environment must be an object of strings")
    return dict(environment)


def _connection(args: argparse.Namespace) -> Connection:
    from faultplane_agent.zenoh_link import check_endpoint

    endpoint, session, secret_file = args.connect, args.session, args.secret_file
    endpoint_from = "--connect"
    tls_config = None
    graph_env: dict[str, str] = {}
    native_socket = os.environ.get(native_layer.ENV_SOCKET) or None
    command_socket = os.environ.get(protocol.ENV_COMMAND_SOCKET) or None
    if args.session_file:
        data = _read_session_file(args.session_file)
        if endpoint is None and data.get("endpoint") is not None:
            endpoint, endpoint_from = data["endpoint"], f"session file {args.session_file}"
        session = session or data.get("session")
        secret_file = secret_file or data.get("secret_file")
        tls_config = data.get("tls_config")
        graph_env = _graph_env(data, args.session_file)
        if isinstance(data.get("native_socket"), str):
            native_socket = data["native_socket"]
        if isinstance(data.get("command_socket"), str):
            command_socket = data["command_socket"]
    tls_config = tls_config or os.environ.get(protocol.ENV_TLS_CONFIG)
    if endpoint is None and os.environ.get(protocol.ENV_ENDPOINT):
        endpoint, endpoint_from = os.environ[protocol.ENV_ENDPOINT], protocol.ENV_ENDPOINT
    session = session or os.environ.get(protocol.ENV_SESSION)
    if endpoint is None:
        raise UsageError(f"no coordinator endpoint: pass --connect or set "
                         f"{protocol.ENV_ENDPOINT}")
    try:
        check_endpoint(endpoint, what="coordinator endpoint")
    except ValueError as exc:
        raise UsageError(f"{endpoint_from}: {exc}") from None
    if not session or not isinstance(session, str):
        raise UsageError(f"no session id: pass --session or set {protocol.ENV_SESSION}")
    agent_env = _agent_env(secret_file, tls_config)
    if command_socket:  # this host's agents take their commands there (local_commands.py)
        agent_env[protocol.ENV_COMMAND_SOCKET] = command_socket
    return Connection(endpoint, session, agent_env, graph_env, native_socket)


def _agent_env(secret_file: str | None, tls_config: str | None) -> dict[str, str]:
    """The secret and TLS variables an agent of the command's children needs."""
    agent_env: dict[str, str] = {}
    if secret_file:
        if not Path(secret_file).is_file():
            raise UsageError(f"secret file {secret_file} does not exist")
        agent_env[protocol.ENV_SECRET_FILE] = str(secret_file)
    elif os.environ.get(protocol.ENV_SECRET_FILE):
        agent_env[protocol.ENV_SECRET_FILE] = os.environ[protocol.ENV_SECRET_FILE]
    elif os.environ.get(protocol.ENV_SECRET):
        agent_env[protocol.ENV_SECRET] = os.environ[protocol.ENV_SECRET]
    else:
        raise UsageError(f"no secret: pass --secret-file or set {protocol.ENV_SECRET_FILE}")
    if tls_config:
        if not Path(tls_config).is_file():
            raise UsageError(f"TLS settings file {tls_config} does not exist")
        agent_env[protocol.ENV_TLS_CONFIG] = str(tls_config)
    return agent_env


# ---------------------------------------------------------------------- run


def resolve_command(name: str, search_path: str | None) -> str:
    """The file ``execve`` will run for ``name``, or UsageError saying why it cannot."""
    if os.sep in name:
        path = Path(name)
        if not path.exists():
            raise UsageError(f"{name}: no such file")
        if path.is_dir():
            raise UsageError(f"{name} is a directory")
        if not os.access(path, os.X_OK):
            raise UsageError(f"{name} is not executable (chmod +x {name}, or run it "
                             f"through its interpreter, e.g. python {name})")
        executable = name
    else:
        found = shutil.which(name, path=search_path)
        if found is None:
            for directory in (search_path or "").split(os.pathsep):
                candidate = Path(directory or os.curdir) / name
                if candidate.is_file():
                    raise UsageError(f"{name}: {candidate} is not executable")
            raise UsageError(f"command not found: {name} (not on PATH)")
        executable = found
    _check_interpreter(name, executable, search_path)
    return executable


def _check_interpreter(name: str, executable: str, search_path: str | None) -> None:
    """UsageError if ``executable`` is a script whose ``#!`` interpreter cannot run it."""
    try:
        with open(executable, "rb") as fh:
            first = fh.readline(512)
    except OSError:
        raise UsageError(f"{name} is not readable: its interpreter could not run it") from None
    if not first.startswith(b"#!"):
        return
    words = first[2:].decode(errors="replace").split()
    if not words:
        raise UsageError(f"cannot run {name}: its #! line names no interpreter")
    interpreter = words[0]
    if not (os.path.isfile(interpreter) and os.access(interpreter, os.X_OK)):
        raise UsageError(f"cannot run {name}: its interpreter {interpreter} does not exist "
                         f"(#! line)")
    if os.path.basename(interpreter) == "env":
        # "#!/usr/bin/env [-S] [VAR=value...] program": that program must be on PATH.
        program = next((w for w in words[1:] if not w.startswith("-") and "=" not in w), None)
        if program is not None and os.sep not in program and \
                shutil.which(program, path=search_path) is None:
            raise UsageError(f"cannot run {name}: its interpreter {program} is not on PATH "
                             f"(#! line)")


def run_environment(connection: Connection, base: dict[str, str], *,
                    native: bool = False) -> dict[str, str]:
    """``base`` with the run's agent bootstrap, its variables and the graph's environment.

    ``native``: on rmw_faultplane instead of the Python agent (``--native``).
    """
    env = dict(base)
    for key, value in connection.graph_env.items():
        if key in CALLER_WINS and env.get(key):
            continue
        env[key] = value
    env.update(connection.agent_env)
    env[protocol.ENV_ENDPOINT] = connection.endpoint
    env[protocol.ENV_SESSION] = connection.session
    env.update(runtime_environment(env))
    if native:
        if connection.native_socket is None:
            raise UsageError("the run has no relay for native processes yet (it starts with "
                             "the coordinator's first native child, or coord.env(native=True))")
        try:
            env.update(native_layer.runtime_environment(env))
        except native_layer.NativeLayerError as exc:
            raise UsageError(str(exc)) from None
        env[native_layer.ENV_SOCKET] = connection.native_socket
        return env
    boot = bootstrap_dir()
    path = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and p != boot]
    env["PYTHONPATH"] = os.pathsep.join([boot, *path])
    return env


def cmd_run(args: argparse.Namespace) -> int:
    command = list(args.command)
    if command and command[0] == "--":
        command = command[1:]
    if not command:
        raise UsageError("run needs a command: faultplane run -- CMD [ARGS...]")
    connection = _connection(args)
    env = run_environment(connection, dict(os.environ), native=args.native)
    executable = resolve_command(command[0], env.get("PATH"))
    try:
        os.execve(executable, command, env)
    except OSError as exc:
        raise UsageError(f"cannot execute {executable}: {exc.strerror or exc}") from None
    return 0  # not reached


def add_run_command(add_parser: AddParser) -> None:
    run = add_parser("run", help="run a command with the faultplane agent injected")
    _connection_args(run)
    run.add_argument("--native", action="store_true",
                     help="run CMD (any executable on rcl: C, C++ or Python) on rmw_faultplane "
                          "instead of the Python agent")
    run.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD [ARGS...]")
    run.set_defaults(func=cmd_run)


# ---------------------------------------------------------------------- status


def fetch_status(endpoint: str, session: str, secret: bytes, timeout: float,
                 tls: dict[str, Any] | None = None) -> dict[str, Any]:
    """Ask a running coordinator for its status (retrying while the link comes up)."""
    import zenoh

    from faultplane_agent.zenoh_link import connect_auth, peer_config

    deadline = time.monotonic() + timeout
    zsession = zenoh.open(peer_config(connect=[endpoint], tls=tls, auth=connect_auth(secret)))
    try:
        while time.monotonic() < deadline:
            request_id = protocol.new_message_id()
            request = protocol.sign(secret, session, protocol.QUERY_STATUS, {},
                                    msg_id=request_id)
            replies = zsession.get(protocol.status_key(session), zenoh.handlers.FifoChannel(4),
                                   payload=request, timeout=max(0.1, deadline - time.monotonic()))
            for reply in replies:
                if reply.ok is None:
                    continue
                env = protocol.verify(secret, session, reply.ok.payload.to_bytes(),
                                      max_age_s=None, reply_to={request_id})
                return env.body
            time.sleep(0.05)  # not connected yet: a get then returns no reply at once
    finally:
        zsession.close()  # type: ignore[no-untyped-call]
    raise TimeoutError(f"no coordinator answered at {endpoint} for session {session} within "
                       f"{timeout:g} s")


def _counters_text(counters: dict[str, int] | None) -> str:
    from faultplane_agent.rules import COUNTER_NAMES

    if counters is None:
        return "(no answer)"
    names = [*COUNTER_NAMES, *sorted(set(counters) - set(COUNTER_NAMES))]
    return ", ".join(f"{name} {counters.get(name, 0)}" for name in names
                     if counters.get(name) or name == "seen")


def _params_text(params: dict[str, Any]) -> str:
    return ", ".join(f"{name}={json.dumps(value)}" for name, value in params.items()) or "-"


def render_status(status: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    console.print(f"[bold]faultplane[/bold] session {status.get('session')}  "
                  f"endpoint {status.get('endpoint')}  domain {status.get('domain_id')}")
    agents = Table(title="agents")
    for column in ("pid", "host", "nodes", "publishes", "subscribes", "faults"):
        agents.add_column(column)
    for agent in sorted(status.get("agents", []), key=lambda a: a.get("pid", 0)):
        pubs = sorted({p["topic"] for p in agent.get("publishers", [])})
        subs = sorted({s["topic"] for s in agent.get("subscriptions", [])})
        installed = [f"{f['kind']} {f['topic']}: {_counters_text(f.get('counters'))}"
                     for f in agent.get("faults", [])]
        label = " (test process)" if agent.get("in_process") else ""
        agents.add_row(f"{agent.get('pid')}{label}", str(agent.get("host", "")),
                       "\n".join(agent.get("nodes", [])) or "-", "\n".join(pubs) or "-",
                       "\n".join(subs) or "-", "\n".join(installed) or "-")
    console.print(agents)
    faults = Table(title="active faults")
    for column in ("kind", "topic", "parameters", "placement", "counters (all agents)"):
        faults.add_column(column)
    for fault in status.get("faults", []):
        faults.add_row(fault["kind"], fault["topic"], _params_text(fault.get("params", {})),
                       fault.get("placement", ""), _counters_text(fault.get("counters")))
    console.print(faults if status.get("faults") else "active faults: none")


def cmd_status(args: argparse.Namespace) -> int:
    timeout = check_seconds("--timeout", args.timeout)
    connection = _connection(args)
    try:
        secret = protocol.read_secret(connection.agent_env)
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot read the secret: {exc}") from None
    assert secret is not None
    tls = None
    if protocol.ENV_TLS_CONFIG in connection.agent_env:
        path = connection.agent_env[protocol.ENV_TLS_CONFIG]
        try:
            with open(path, encoding="utf-8") as fh:
                tls = json.load(fh)
        except (OSError, ValueError) as exc:
            raise UsageError(f"cannot read TLS settings file {path}: {exc}") from None
    try:
        status = fetch_status(connection.endpoint, connection.session, secret, timeout,
                              tls=tls)
    except TimeoutError as exc:
        print(f"faultplane: {exc}", file=sys.stderr)
        return 1
    except protocol.ProtocolError as exc:
        print(f"faultplane: the coordinator's answer was rejected: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(status, indent=2, sort_keys=True))
    else:
        render_status(status)
    return 0


def add_status_command(add_parser: AddParser) -> None:
    status = add_parser("status", help="agents, nodes, topics and faults of a run")
    _connection_args(status)
    status.add_argument("--json", action="store_true", help="print JSON instead of tables")
    add_number_option(status, "--timeout", type=float, default=5.0,
                      help="seconds to wait for the coordinator (default 5)")
    status.set_defaults(func=cmd_status)


def add_capture_command(add_parser: AddParser) -> None:
    # Imported here: capture_inspect imports UsageError from this module.
    from .capture_inspect import add_capture_parser  # capture info|cat|recover FILE

    add_capture_parser(add_parser)


def add_report_command(add_parser: AddParser) -> None:
    from .report.command import add_report_parser  # report RUN.mcap -o report.html

    add_report_parser(add_parser)


# ---------------------------------------------------------------------- shared


def connection_arguments(parser: argparse.ArgumentParser) -> None:
    """--connect, --session, --secret-file, --session-file (as run and status take)."""
    _connection_args(parser)


def resolve_connection(args: argparse.Namespace) -> Connection:
    """The run the arguments of :func:`connection_arguments` name (UsageError if none)."""
    return _connection(args)


def read_tls_settings(agent_env: dict[str, str]) -> dict[str, Any] | None:
    """The TLS settings file ``agent_env`` names, read (None without one)."""
    path = agent_env.get(protocol.ENV_TLS_CONFIG)
    if path is None:
        return None
    try:
        with open(path, encoding="utf-8") as fh:
            settings = json.load(fh)
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot read TLS settings file {path}: {exc}") from None
    if not isinstance(settings, dict):
        raise UsageError(f"TLS settings file {path}: not a JSON object")
    return settings


# ---------------------------------------------------------------------- main

SUBCOMMANDS: list[Callable[[AddParser], None]] = [add_run_command, add_status_command,
                                                  add_capture_command, add_report_command]


def add_host_command(add_parser: AddParser) -> None:
    from .host_agent import add_host_parser  # faultplane host: process control elsewhere

    add_host_parser(add_parser)


def add_router_command(add_parser: AddParser) -> None:
    from .router import add_router_parser  # faultplane router: where a run's parties meet

    add_router_parser(add_parser)


SUBCOMMANDS.extend([add_host_command, add_router_command])


def build_parser() -> _Parser:
    parser = _Parser(prog="faultplane", description="Fault injection across a ROS 2 graph.")
    sub = parser.add_subparsers(dest="command_name", parser_class=_Parser)
    for add_command in SUBCOMMANDS:
        add_command(sub.add_parser)
    parser.command_names = list(sub.choices)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            raise UsageError(f"a command is needed: {', '.join(parser.command_names)} "
                             f"(see --help)")
        return int(args.func(args))
    except UsageError as exc:
        print(f"faultplane: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
