"""The agent's Zenoh session: background connect, channel-drained receivers, exit, fork.

Pitfalls this module is built around (eclipse-zenoh 1.10):

- a subscriber or queryable declared with a Python callback owns a non-daemon thread and
  a process holding one hangs in ``threading._shutdown``; every receiver here uses a FIFO
  channel drained by a daemon thread of ours, and the session is closed at exit;
- a forked child must never close, drop or reopen the inherited session (it hangs): the
  fork hook keeps a reference to it forever and makes the child's agent dormant;
- the session is opened in a background thread, never at import time, and in peer mode
  with endless connect retry, so a process that starts before its coordinator still joins.
"""

from __future__ import annotations

import atexit
import logging
import os
import threading
from collections.abc import Callable
from typing import Any

from . import protocol
from .zenoh_link import ChannelWorkers, connect_auth, peer_config, tls_from_environment

log = logging.getLogger("faultplane.agent.session")

# Sessions inherited by forked children: referenced forever, never closed (see above).
_inherited_sessions: list[Any] = []

CommandHandler = Callable[[protocol.Envelope], dict[str, Any]]


class AgentSession:
    """One agent's link to its coordinator.

    ``on_command`` runs verified commands and returns the ack body; ``state`` returns the
    agent's state body; ``on_coordinator`` is called with True when the coordinator's
    token appears and False when it goes (the fail-safe trigger). ``pid``: the process
    the agent speaks for, when it is not this one (the relay's sessions speak for native
    processes).
    """

    def __init__(self, endpoint: str, session_id: str, secret: bytes, agent_id: str, *,
                 on_command: CommandHandler, state: Callable[[], dict[str, Any]],
                 on_coordinator: Callable[[bool], None],
                 tls: dict[str, Any] | None = None, pid: int | None = None) -> None:
        self.endpoint = endpoint
        self.session_id = session_id
        self.agent_id = agent_id
        self._secret = secret
        self._on_command = on_command
        self._state = state
        self._on_coordinator = on_coordinator
        self._replay = protocol.ReplayGuard()
        self._session: Any = None
        self._workers = ChannelWorkers("faultplane-agent")
        self._dormant = False
        self._state_dirty = threading.Event()
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self.connected = threading.Event()
        self.tls = tls  # transport.link.tls settings (else FAULTPLANE_TLS_CONFIG's)
        self._pid = pid

    @property
    def _closed(self) -> threading.Event:
        return self._workers.closed

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._workers.spawn(self._open, "open")
        atexit.register(self.close)
        os.register_at_fork(after_in_child=self._after_fork_in_child)

    def _open(self) -> None:
        import zenoh

        session = zenoh.open(peer_config(connect=[self.endpoint],
                                         tls=self.tls or tls_from_environment(),
                                         auth=connect_auth(self._secret)))
        with self._lock:
            if self._closed.is_set() or self._dormant:
                if not self._dormant:
                    session.close()  # type: ignore[no-untyped-call]
                return
            self._session = session
            sid, aid = self.session_id, self.agent_id
            fifo = zenoh.handlers.FifoChannel
            commands = session.declare_queryable(protocol.agent_command_key(sid, aid), fifo(256))
            states = session.declare_queryable(protocol.agent_state_key(sid, aid), fifo(64))
            coordinator = session.liveliness().declare_subscriber(
                protocol.coordinator_token_key(sid), fifo(64), history=True)
            # Declared before the coordinator watch is drained (its first sample fetches
            # the fault set): the coordinator answers that fetch only once it knows this
            # token, so every command sent after the answer names this agent.
            token = session.liveliness().declare_token(protocol.agent_token_key(sid, aid))
            self._declared = [commands, states, coordinator, token]
            self._workers.drain(commands, self._serve_command, "cmd")
            self._workers.drain(states, self._serve_state, "state")
            self._workers.drain(coordinator, self._coordinator_sample, "coord")
            self._workers.spawn(self._publish_states, "pub")
        self.connected.set()
        self.mark_state_dirty()
        log.debug("agent %s opened its zenoh session towards %s", aid, self.endpoint)

    def close(self) -> None:
        """Close the session and join its threads (at exit, or on stop). Idempotent."""
        if self._dormant:  # forked child: locks may be held by threads that are gone
            return
        with self._lock:
            if self._closed.is_set():
                return
            session, self._session = self._session, None
            declared, self._declared = self._declared, []
            self._closed.set()
            self._state_dirty.set()
        self._workers.close(declared, session)

    def _after_fork_in_child(self) -> None:
        # Touching the inherited session in a forked child hangs: keep it, stay dormant.
        # No locks or events here: threads that held them did not survive the fork.
        self._dormant = True
        if self._session is not None:
            _inherited_sessions.append(self._session)
            _inherited_sessions.extend(self._declared)

    @property
    def pid(self) -> int:
        """The pid of the process this agent speaks for."""
        return self._pid if self._pid is not None else os.getpid()

    @property
    def dormant(self) -> bool:
        return self._dormant

    @property
    def zenoh_session(self) -> Any:
        """The open Zenoh session, or None (not open yet, or closed)."""
        return self._session

    # ------------------------------------------------------------------ receivers
    def _serve_command(self, query: Any) -> None:
        import zenoh

        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            env = protocol.verify(self._secret, self.session_id, payload,
                                  replay_guard=self._replay, recipient=self.agent_id)
        except protocol.ProtocolError as exc:
            log.warning("faultplane agent rejected a command: %s", exc)
            query.reply_err(zenoh.ZBytes(protocol.sign(
                self._secret, self.session_id, protocol.MSG_ACK,
                {"agent": self.agent_id, "ok": False, "error": f"rejected: {exc}"},
                re=exc.msg_id)))
            return
        query.reply(protocol.agent_command_key(self.session_id, self.agent_id),
                    protocol.sign(self._secret, self.session_id, protocol.MSG_ACK,
                                  self._execute(env), re=env.id))

    def run_local_command(self, env: protocol.Envelope) -> dict[str, Any] | None:
        """A command from the coordinator's local socket (``local_commands.py``: the
        kernel vouched for the sender, nothing is signed): the same handler as a Zenoh
        command's, with its addressing and replay checks; the ack body, or None for a
        replay (not answered, as over Zenoh)."""
        if self.agent_id not in (env.to or ()):
            log.warning("faultplane agent rejected a local command: not addressed to it")
            return {"agent": self.agent_id, "pid": self.pid, "ok": False,
                    "error": "rejected: not addressed to this agent"}
        if not self._replay.check_and_remember(env.id, env.ts):
            log.warning("faultplane agent rejected a local command: replayed %s", env.id)
            return None
        return self._execute(env)

    def _execute(self, env: protocol.Envelope) -> dict[str, Any]:
        try:
            body = self._on_command(env)
            body.setdefault("ok", True)
        except Exception as exc:  # a bad command must not kill the receiver
            log.warning("faultplane agent could not execute %s: %s", env.kind, exc)
            body = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        body.update(agent=self.agent_id, pid=self.pid)
        return body

    def _serve_state(self, query: Any) -> None:
        query.reply(protocol.agent_state_key(self.session_id, self.agent_id),
                    protocol.sign(self._secret, self.session_id, protocol.MSG_STATE,
                                  self._state()))

    def _coordinator_sample(self, sample: Any) -> None:
        import zenoh

        self._on_coordinator(sample.kind == zenoh.SampleKind.PUT)

    # ------------------------------------------------------------------ outgoing
    def mark_state_dirty(self) -> None:
        """Ask for the state to be republished soon (coalesced; never blocks the caller)."""
        if not self._dormant:
            self._state_dirty.set()

    def _publish_states(self) -> None:
        while not self._closed.is_set():
            self._state_dirty.wait()
            if self._closed.is_set():
                return
            # Coalesce bursts (a node creating many endpoints) into one update.
            self._closed.wait(0.01)
            self._state_dirty.clear()
            session = self._session
            if session is None:
                return
            session.put(protocol.agent_state_key(self.session_id, self.agent_id),
                        protocol.sign(self._secret, self.session_id, protocol.MSG_STATE,
                                      self._state()))

    def publish_event(self, body: dict[str, Any]) -> None:
        """Send an agent-side event (mutator error, overflow) to the coordinator."""
        session = self._session
        if session is None or self._closed.is_set() or self._dormant:
            return
        body = dict(body, agent=self.agent_id, pid=self.pid)
        session.put(protocol.agent_event_key(self.session_id, self.agent_id),
                    protocol.sign(self._secret, self.session_id, protocol.MSG_EVENT, body))

    def fetch_fault_set(
        self, timeout: float = 2.0,
    ) -> tuple[list[protocol.FaultSpec], dict[str, str]] | None:
        """Ask the coordinator for the active fault set (and the mutators it carries).

        Only the coordinator's answer to this very request counts (a genuine fault set
        captured earlier, e.g. one naming a fault that has ended since, is refused). None
        if it did not answer.
        """
        import zenoh

        session = self._session
        if session is None:
            return None
        request_id = protocol.new_message_id()
        request = protocol.sign(self._secret, self.session_id, protocol.QUERY_FAULT_SET,
                                {"agent": self.agent_id}, msg_id=request_id)
        # Every reply, unconsolidated: with the default consolidation one reply per key is
        # kept, and a stranger's (refused below) could hide the coordinator's.
        replies = session.get(protocol.fault_set_key(self.session_id),
                              zenoh.handlers.FifoChannel(8), payload=request, timeout=timeout,
                              target=zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                env = protocol.verify(self._secret, self.session_id, reply.ok.payload.to_bytes(),
                                      replay_guard=self._replay, recipient=self.agent_id,
                                      reply_to={request_id})
            except protocol.ProtocolError as exc:
                log.warning("faultplane agent rejected a fault set: %s", exc)
                continue
            if env.kind == protocol.MSG_FAULT_SET:
                specs = [protocol.FaultSpec.from_wire(f) for f in env.body.get("faults", [])]
                return specs, dict(env.body.get("mutators", {}))
        return None
