"""``faultplane router``: a Zenoh router where a run's coordinator and agents meet.

For larger deployments (many hosts, or a coordinator that cannot be reached from every
host): the coordinator (``Coordinator(router=ENDPOINT)``) and every agent dial the router
instead of the agents dialing the coordinator. The router authenticates every party with
the run's password (``transport.auth.usrpwd``, its dictionary derived from the run's
secret, as the coordinator's listener does), so it serves one run: its dictionary is the
run's ``<run_dir>/zenoh-auth``, which the coordinator writes before it dials the router
(it waits up to 30 s for it; a router forwards between its clients and peers, not between
two peers, so the coordinator is its client, the agents stay peers). Scouting is off, as
for every faultplane session. Commands stay signed end to end: the router forwards them
and cannot forge one.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from faultplane_agent import protocol
from faultplane_agent.zenoh_link import LEASE_MS, check_endpoint

log = logging.getLogger("faultplane.router")


def router_config(listen: list[str], dictionary_file: str,
                  tls: dict[str, Any] | None = None) -> Any:
    """A ``zenoh.Config`` of a router listening on ``listen`` for one run's parties."""
    import zenoh

    conf = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": LEASE_MS}}},
    }
    config = zenoh.Config.from_json5(json.dumps(conf))
    if tls:
        config.insert_json5("transport/link/tls", json.dumps(tls))
    config.insert_json5("transport/auth/usrpwd", json.dumps({"dictionary_file": dictionary_file}))
    return config


class Router:
    """A running router session (``close()`` ends it)."""

    def __init__(self, listen: list[str], dictionary_file: str,
                 tls: dict[str, Any] | None = None) -> None:
        import zenoh

        for endpoint in listen:
            check_endpoint(endpoint, what="router endpoint")
        self.listen = list(listen)
        self._session = zenoh.open(router_config(self.listen, dictionary_file, tls))

    def close(self) -> None:
        self._session.close()  # type: ignore[no-untyped-call]


# ---------------------------------------------------------------------- command line


def add_router_parser(add_parser: Any) -> None:

    router = add_parser("router", help="a Zenoh router for a run's coordinator and agents")
    router.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    router.add_argument("--auth-file", metavar="PATH", required=True,
                        help="the run's <run_dir>/zenoh-auth: the user/password dictionary "
                             "(written before the coordinator dials the router)")
    router.add_argument("--tls-file", metavar="PATH",
                        help="JSON file of Zenoh's transport.link.tls settings (listen "
                             "certificate and key, root CA, enable_mtls)")
    router.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    from . import cli

    if not Path(args.auth_file).is_file():
        raise cli.UsageError(f"auth file {args.auth_file} does not exist")
    tls = None
    if args.tls_file:
        tls = cli.read_tls_settings({protocol.ENV_TLS_CONFIG: args.tls_file})
    for endpoint in args.listen:
        try:
            check_endpoint(endpoint, what="--listen endpoint")
        except ValueError as exc:
            raise cli.UsageError(str(exc)) from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    router = Router(args.listen, str(args.auth_file), tls)
    print(f"faultplane router: listening on {', '.join(args.listen)}", flush=True)
    try:
        stop.wait()
    finally:
        router.close()
    return 0
