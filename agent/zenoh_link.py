"""Zenoh plumbing both sides share: the session configuration and channel workers.

Peer mode everywhere: a peer that connects retries in the background (client mode cannot:
its ``open()`` fails or blocks), so a node that starts before the coordinator listens still
joins. Multicast and gossip scouting are off, so runs never find each other by accident.
Every transport is authenticated (Zenoh's ``transport.auth.usrpwd``): the coordinator
listens with a dictionary holding the run's password, every other party connects with
the password it derives from the run's secret (:func:`connect_auth`); a process without
the secret cannot open a session with the run at all.

Receivers use FIFO channels drained by daemon threads of ours (a Python callback would
own a non-daemon thread that hangs the process at exit). Those threads are joined when
the session closes: a thread that woke up in Zenoh's code during interpreter
finalisation would abort the process ("FATAL: exception not rethrown").
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import threading
from collections.abc import Callable, Iterator
from typing import Any

from . import protocol

log = logging.getLogger("faultplane.zenoh")

# Zenoh's runtime in faultplane's processes: its pools (rx, tx, net, acc) handed over to
# one worker thread. A barrier is a burst of small messages to every agent; with the
# default pools each costs about 11 thread wake-ups in each process and with one worker 4,
# which halves Zenoh's CPU per command (docs/performance.md, section 4). Zenoh reads it
# once, when its runtime starts (the first session of the process).
ENV_ZENOH_RUNTIME = "ZENOH_RUNTIME"
ONE_WORKER_RUNTIME = ("(rx: (handover: app), tx: (handover: app), net: (handover: app), "
                      "acc: (handover: app), app: (worker_threads: 1))")
# A node whose ROS middleware is Zenoh keeps Zenoh's default runtime.
_ZENOH_MIDDLEWARES = frozenset({"rmw_zenoh_cpp"})


def runtime_environment(env: dict[str, str]) -> dict[str, str]:
    """The Zenoh runtime setting to add to ``env``, a process that runs an agent.

    Nothing when ``env`` already chooses a runtime, or when its ROS middleware is Zenoh
    (the node's own sessions share the process's runtime).
    """
    if ENV_ZENOH_RUNTIME in env or env.get("RMW_IMPLEMENTATION") in _ZENOH_MIDDLEWARES:
        return {}
    return {ENV_ZENOH_RUNTIME: ONE_WORKER_RUNTIME}


@contextlib.contextmanager
def one_worker_runtime() -> Iterator[None]:
    """Open this process's first Zenoh session inside this block to give it
    :data:`ONE_WORKER_RUNTIME` (unless the environment chooses otherwise); the
    environment is restored at exit."""
    import os

    added = runtime_environment(dict(os.environ))
    os.environ.update(added)
    try:
        yield
    finally:
        for key in added:
            os.environ.pop(key, None)


# A 1 s lease: a hung or SIGSTOPped peer is noticed in about a second (a SIGKILLed one in
# milliseconds, when its socket closes).
LEASE_MS = 1000


def tls_from_environment() -> dict[str, Any] | None:
    """The ``transport.link.tls`` settings named by ``FAULTPLANE_TLS_CONFIG`` (a JSON file)."""
    import os

    path = os.environ.get("FAULTPLANE_TLS_CONFIG")
    if not path:
        return None
    with open(path, encoding="utf-8") as fh:
        settings = json.load(fh)
    if not isinstance(settings, dict):
        raise ValueError(f"{path}: TLS settings must be a JSON object")
    return settings


# Zenoh link protocols whose address is <host>:<port>, and those whose address is a path.
HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
PATH_PROTOCOLS = ("unixsock-stream",)


def check_endpoint(endpoint: object, *, ask_zenoh: bool = True, what: str = "endpoint") -> str:
    """``endpoint`` if it is an endpoint a peer can dial, else ValueError saying why.

    Zenoh itself accepts ``tcp/127.0.0.1:99999`` or an unknown protocol and then retries
    the connection forever, silently: the mistake must be caught before that. With
    ``ask_zenoh=False`` zenoh is not imported (an agent's start stays light). ``what``
    names the endpoint in the message ("invalid <what> ...").
    """
    form = "expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447"
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(f"invalid {what} {endpoint!r}: {form}")
    protocol, _, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if protocol in PATH_PROTOCOLS:
        if not address:
            raise ValueError(f"invalid {what} {endpoint!r}: no address (a socket path)")
    elif protocol in HOST_PORT_PROTOCOLS:
        host, colon, port = address.rpartition(":")
        if not colon or (host.startswith("[") and not host.endswith("]")):
            raise ValueError(f"invalid {what} {endpoint!r}: no port ({form})")
        if not host.strip("[]"):
            raise ValueError(f"invalid {what} {endpoint!r}: no host ({form})")
        if not re.fullmatch(r"[+-]?[0-9]+", port):
            raise ValueError(f"invalid {what} {endpoint!r}: port {port!r} is not a number")
        if not 1 <= int(port) <= 65535:
            raise ValueError(f"invalid {what} {endpoint!r}: port {port} is not within "
                             f"1..65535")
    else:
        known = ", ".join((*HOST_PORT_PROTOCOLS, *PATH_PROTOCOLS))
        raise ValueError(f"invalid {what} {endpoint!r}: unknown protocol {protocol!r} "
                         f"(known: {known})")
    if not ask_zenoh:
        return endpoint
    try:
        peer_config(connect=[endpoint])
    except Exception as exc:  # what Zenoh refuses beyond the above (metadata syntax)
        reason = re.sub(r" at \S+\.rs:[0-9]+\.?$", "", str(exc))  # Zenoh's source line
        raise ValueError(f"invalid {what} {endpoint!r}: {reason}") from None
    return endpoint


def connect_auth(secret: bytes) -> dict[str, str]:
    """The ``transport.auth.usrpwd`` section of a party that connects to the run."""
    return {"user": protocol.TRANSPORT_USER, "password": protocol.transport_password(secret)}


def listen_auth(dictionary_file: str) -> dict[str, str]:
    """The ``transport.auth.usrpwd`` section of the listener (the coordinator)."""
    return {"dictionary_file": dictionary_file}


def auth_dictionary(secret: bytes) -> str:
    """The listener's dictionary file content: the one user the run accepts."""
    return f"{protocol.TRANSPORT_USER}:{protocol.transport_password(secret)}\n"


def peer_config(listen: list[str] | None = None, connect: list[str] | None = None,
                tls: dict[str, Any] | None = None,
                auth: dict[str, str] | None = None) -> Any:
    """A ``zenoh.Config`` for a peer that listens on ``listen`` and dials ``connect``.

    ``tls`` is Zenoh's ``transport.link.tls`` section (``root_ca_certificate``,
    ``listen_certificate`` / ``listen_private_key``, ``connect_certificate`` /
    ``connect_private_key``, ``enable_mtls``), for ``tls/`` endpoints. ``auth`` is its
    ``transport.auth.usrpwd`` section (:func:`connect_auth`, :func:`listen_auth`).
    """
    import zenoh

    conf = {
        "mode": "peer",
        "listen": {"endpoints": list(listen or [])},
        "connect": {
            "endpoints": list(connect or []),
            "timeout_ms": -1,
            "exit_on_failure": False,
            "retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2},
        },
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}, "delay": 0},
        # No shared memory: faultplane never sends SHM buffers, and a session's /dev/shm
        # segment outlives a SIGKILLed process (every kill_node would leak one file).
        "transport": {"link": {"tx": {"lease": LEASE_MS}}, "shared_memory": {"enabled": False}},
    }
    config = zenoh.Config.from_json5(json.dumps(conf))
    if tls:
        config.insert_json5("transport/link/tls", json.dumps(tls))
    if auth:
        config.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return config


class ChannelWorkers:
    """Daemon threads that drain Zenoh channels, stopped and joined on ``close``."""

    def __init__(self, prefix: str) -> None:
        self._prefix = prefix
        self._threads: list[threading.Thread] = []
        self.closed = threading.Event()

    def spawn(self, fn: Callable[[], None], name: str) -> None:
        def run() -> None:
            try:
                fn()
            except Exception:
                if not self.closed.is_set():
                    log.exception("faultplane thread %s failed", name)

        thread = threading.Thread(target=run, name=f"{self._prefix}-{name}", daemon=True)
        self._threads = [t for t in self._threads if t.is_alive()]
        self._threads.append(thread)
        thread.start()

    def drain(self, receiver: Any, handle: Callable[[Any], None], name: str) -> None:
        """Call ``handle(item)`` for every item of ``receiver`` (subscriber/queryable).

        A query is dropped after its handler, which is what sends the final reply: a
        query kept alive makes the querier wait for its whole timeout.
        """
        def loop() -> None:
            while not self.closed.is_set():
                try:
                    item = receiver.recv()
                except Exception:  # channel closed: the entity was undeclared
                    return
                try:
                    handle(item)
                except Exception:
                    if not self.closed.is_set():
                        log.exception("faultplane handler %s failed", name)
                finally:
                    drop = getattr(item, "drop", None)
                    if drop is not None:
                        with contextlib.suppress(Exception):
                            drop()

        self.spawn(loop, name)

    def close(self, entities: list[Any], session: Any, timeout: float = 2.0) -> None:
        """Undeclare ``entities``, close ``session`` and join the worker threads."""
        self.closed.set()
        for entity in reversed(entities):
            try:
                entity.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        if session is not None:
            try:
                session.close()
            except Exception:
                log.debug("session close failed", exc_info=True)
        current = threading.current_thread()
        for thread in self._threads:
            if thread is not current:
                thread.join(timeout)
