"""The ``faultplane`` command line: run, status.

A user mistake is one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from faultplane_agent import bootstrap_dir, protocol


class UsageError(Exception):
    """A mistake in how the command was called (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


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
                        help="a run's session.json (written into the coordinator's run_dir)")


def _connection(args: argparse.Namespace) -> tuple[str, str, dict[str, str]]:
    """(endpoint, session id, env) from flags, a session file, or the environment.

    The env holds the secret's variable and, for a TLS run, FAULTPLANE_TLS_CONFIG.
    """
    endpoint, session, secret_file = args.connect, args.session, args.secret_file
    if args.session_file:
        try:
            data = json.loads(Path(args.session_file).read_text())
        except (OSError, ValueError) as exc:
            raise UsageError(f"cannot read session file {args.session_file}: {exc}") from None
        if not isinstance(data, dict):
            raise UsageError(f"cannot read session file {args.session_file}: not a JSON object")
        endpoint = endpoint or data.get("endpoint")
        session = session or data.get("session")
        secret_file = secret_file or data.get("secret_file")
        tls_config = data.get("tls_config")
    else:
        tls_config = None
    tls_config = tls_config or os.environ.get(protocol.ENV_TLS_CONFIG)
    endpoint = endpoint or os.environ.get(protocol.ENV_ENDPOINT)
    session = session or os.environ.get(protocol.ENV_SESSION)
    if not endpoint:
        raise UsageError(f"no coordinator endpoint: pass --connect or set "
                         f"{protocol.ENV_ENDPOINT}")
    _check_endpoint(endpoint)
    if not session:
        raise UsageError(f"no session id: pass --session or set {protocol.ENV_SESSION}")
    secret_env: dict[str, str] = {}
    if secret_file:
        if not Path(secret_file).is_file():
            raise UsageError(f"secret file {secret_file} does not exist")
        secret_env[protocol.ENV_SECRET_FILE] = str(secret_file)
    elif os.environ.get(protocol.ENV_SECRET_FILE):
        secret_env[protocol.ENV_SECRET_FILE] = os.environ[protocol.ENV_SECRET_FILE]
    elif os.environ.get(protocol.ENV_SECRET):
        secret_env[protocol.ENV_SECRET] = os.environ[protocol.ENV_SECRET]
    else:
        raise UsageError(f"no secret: pass --secret-file or set {protocol.ENV_SECRET_FILE}")
    if tls_config:
        if not Path(tls_config).is_file():
            raise UsageError(f"TLS settings file {tls_config} does not exist")
        secret_env[protocol.ENV_TLS_CONFIG] = str(tls_config)
    return endpoint, session, secret_env


def _check_endpoint(endpoint: object) -> None:
    """A UsageError unless Zenoh accepts ``endpoint`` as an endpoint to connect to."""
    from faultplane_agent.zenoh_link import peer_config

    if isinstance(endpoint, str):
        try:
            peer_config(connect=[endpoint])
            return
        except Exception:
            pass
    raise UsageError(f"invalid coordinator endpoint {endpoint!r}: expected "
                     f"<protocol>/<address>, e.g. tcp/127.0.0.1:7447")


# ---------------------------------------------------------------------- run


def cmd_run(args: argparse.Namespace) -> int:
    command = list(args.command)
    if command and command[0] == "--":
        command = command[1:]
    if not command:
        raise UsageError("run needs a command: faultplane run -- CMD [ARGS...]")
    endpoint, session, secret_env = _connection(args)
    env = dict(os.environ)
    env.update(secret_env)
    env[protocol.ENV_ENDPOINT] = endpoint
    env[protocol.ENV_SESSION] = session
    boot = bootstrap_dir()
    path = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and p != boot]
    env["PYTHONPATH"] = os.pathsep.join([boot, *path])
    executable = shutil.which(command[0], path=env.get("PATH"))
    if executable is None:
        raise UsageError(f"command not found: {command[0]}")
    os.execve(executable, command, env)
    return 0  # not reached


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
        installed = [f"{f['kind']} {f['topic']}" for f in agent.get("faults", [])]
        label = " (test process)" if agent.get("in_process") else ""
        agents.add_row(f"{agent.get('pid')}{label}", str(agent.get("host", "")),
                       "\n".join(agent.get("nodes", [])) or "-", "\n".join(pubs) or "-",
                       "\n".join(subs) or "-", "\n".join(installed) or "-")
    console.print(agents)
    faults = Table(title="active faults")
    for column in ("kind", "topic", "parameters", "placement"):
        faults.add_column(column)
    for fault in status.get("faults", []):
        params = {k: v for k, v in fault.get("params", {}).items() if k != "seed_given"}
        faults.add_row(fault["kind"], fault["topic"], json.dumps(params),
                       fault.get("placement", ""))
    console.print(faults if status.get("faults") else "active faults: none")


def cmd_status(args: argparse.Namespace) -> int:
    endpoint, session, secret_env = _connection(args)
    try:
        secret = protocol.read_secret(secret_env)
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot read the secret: {exc}") from None
    assert secret is not None
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise UsageError(f"--timeout must be > 0 and finite, got {args.timeout:g}")
    try:
        tls = None
        if protocol.ENV_TLS_CONFIG in secret_env:
            with open(secret_env[protocol.ENV_TLS_CONFIG], encoding="utf-8") as fh:
                tls = json.load(fh)
        status = fetch_status(endpoint, session, secret, args.timeout, tls=tls)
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


# ---------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="faultplane", description="Fault injection across a ROS 2 graph.")
    sub = parser.add_subparsers(dest="command_name", parser_class=_Parser)
    run = sub.add_parser("run", help="run a command with the faultplane agent injected")
    _connection_args(run)
    run.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD [ARGS...]")
    run.set_defaults(func=cmd_run)
    status = sub.add_parser("status", help="agents, nodes, topics and faults of a run")
    _connection_args(status)
    status.add_argument("--json", action="store_true", help="print JSON instead of tables")
    status.add_argument("--timeout", type=float, default=5.0,
                        help="seconds to wait for the coordinator (default 5)")
    status.set_defaults(func=cmd_status)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            raise UsageError("a command is needed: run or status (see --help)")
        return int(args.func(args))
    except UsageError as exc:
        print(f"faultplane: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
