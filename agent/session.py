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
from .zenoh_config import peer_config

log = logging.getLogger("faultplane.agent.session")

# Sessions inherited by forked children: referenced forever, never closed (see above).
_inherited_sessions: list[Any] = []

CommandHandler = Callable[[protocol.Envelope], dict[str, Any]]


class AgentSession:
    """One agent's link to its coordinator.

    ``on_command`` runs verified commands and returns the ack body; ``state`` returns the
    agent's state body; ``on_coordinator`` is called with True when the coordinator's
    token appears and False when it goes (the fail-safe trigger).
    """

    def __init__(self, endpoint: str, session_id: str, secret: bytes, agent_id: str, *,
                 on_command: CommandHandler, state: Callable[[], dict[str, Any]],
                 on_coordinator: Callable[[bool], None]) -> None:
        self.endpoint = endpoint
        self.session_id = session_id
        self.agent_id = agent_id
        self._secret = secret
        self._on_command = on_command
        self._state = state
        self._on_coordinator = on_coordinator
        self._replay = protocol.ReplayGuard()
        self._session: Any = None
        self._closed = threading.Event()
        self._dormant = False
        self._state_dirty = threading.Event()
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self.connected = threading.Event()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        threading.Thread(target=self._guarded, args=(self._open,),
                         name="faultplane-agent-open", daemon=True).start()
        atexit.register(self.close)
        os.register_at_fork(after_in_child=self._after_fork_in_child)

    def _guarded(self, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception:
            if not self._closed.is_set():
                log.exception("faultplane agent thread %s failed; the agent stays inert",
                              threading.current_thread().name)

    def _open(self) -> None:
        import zenoh

        session = zenoh.open(peer_config(connect=[self.endpoint]))
        with self._lock:
            if self._closed.is_set() or self._dormant:
                if not self._dormant:
                    session.close()
                return
            self._session = session
            sid, aid = self.session_id, self.agent_id
            commands = session.declare_queryable(protocol.agent_command_key(sid, aid),
                                                 zenoh.handlers.FifoChannel(256))
            states = session.declare_queryable(protocol.agent_state_key(sid, aid),
                                               zenoh.handlers.FifoChannel(64))
            coordinator = session.liveliness().declare_subscriber(
                protocol.coordinator_token_key(sid), zenoh.handlers.FifoChannel(64),
                history=True)
            token = session.liveliness().declare_token(protocol.agent_token_key(sid, aid))
            self._declared = [commands, states, coordinator, token]
        for target, name in ((lambda: self._serve_commands(commands), "cmd"),
                             (lambda: self._serve_states(states), "state"),
                             (lambda: self._watch_coordinator(coordinator), "coord"),
                             (self._publish_states, "pub")):
            threading.Thread(target=self._guarded, args=(target,),
                             name=f"faultplane-agent-{name}", daemon=True).start()
        self.connected.set()
        self.mark_state_dirty()
        log.debug("agent %s opened its zenoh session towards %s", aid, self.endpoint)

    def close(self) -> None:
        """Close the session (at exit, or when the agent is stopped). Idempotent."""
        if self._dormant:  # forked child: locks may be held by threads that are gone
            return
        with self._lock:
            if self._closed.is_set():
                return
            self._closed.set()
            self._state_dirty.set()
            session, self._session = self._session, None
            declared, self._declared = self._declared, []
        if session is None:
            return
        try:
            for entity in reversed(declared):
                entity.undeclare()
            session.close()
        except Exception:
            log.debug("error while closing the agent session", exc_info=True)

    def _after_fork_in_child(self) -> None:
        # Touching the inherited session in a forked child hangs: keep it, stay dormant.
        # No locks or events here: threads that held them did not survive the fork.
        self._dormant = True
        if self._session is not None:
            _inherited_sessions.append(self._session)
            _inherited_sessions.extend(self._declared)

    @property
    def dormant(self) -> bool:
        return self._dormant

    # ------------------------------------------------------------------ receivers
    def _serve_commands(self, queryable: Any) -> None:
        import zenoh

        while not self._closed.is_set():
            try:
                query = queryable.recv()
            except Exception:  # channel closed: the session is going away
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                env = protocol.verify(self._secret, self.session_id, payload,
                                      replay_guard=self._replay)
            except protocol.ProtocolError as exc:
                log.warning("faultplane agent rejected a command: %s", exc)
                query.reply_err(zenoh.ZBytes(protocol.sign(
                    self._secret, self.session_id, protocol.MSG_ACK,
                    {"agent": self.agent_id, "ok": False, "error": f"rejected: {exc}"})))
                continue
            try:
                body = self._on_command(env)
                body.setdefault("ok", True)
            except Exception as exc:  # a bad command must not kill the receiver
                log.exception("faultplane agent failed to execute %s", env.kind)
                body = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            body["agent"] = self.agent_id
            body["pid"] = os.getpid()
            body["cmd"] = env.id
            query.reply(protocol.agent_command_key(self.session_id, self.agent_id),
                        protocol.sign(self._secret, self.session_id, protocol.MSG_ACK, body))
            self.mark_state_dirty()

    def _serve_states(self, queryable: Any) -> None:
        while not self._closed.is_set():
            try:
                query = queryable.recv()
            except Exception:
                return
            query.reply(protocol.agent_state_key(self.session_id, self.agent_id),
                        protocol.sign(self._secret, self.session_id, protocol.MSG_STATE,
                                      self._state()))

    def _watch_coordinator(self, subscriber: Any) -> None:
        import zenoh

        while not self._closed.is_set():
            try:
                sample = subscriber.recv()
            except Exception:
                return
            alive = sample.kind == zenoh.SampleKind.PUT
            try:
                self._on_coordinator(alive)
            except Exception:
                log.exception("faultplane agent failed to handle coordinator %s",
                              "arrival" if alive else "loss")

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
        body = dict(body, agent=self.agent_id, pid=os.getpid())
        session.put(protocol.agent_event_key(self.session_id, self.agent_id),
                    protocol.sign(self._secret, self.session_id, protocol.MSG_EVENT, body))

    def fetch_fault_set(
        self, timeout: float = 2.0,
    ) -> tuple[list[protocol.FaultSpec], dict[str, str]] | None:
        """Ask the coordinator for the active fault set (and the mutators it carries).

        None if it did not answer.
        """
        import zenoh

        session = self._session
        if session is None:
            return None
        request = protocol.sign(self._secret, self.session_id, protocol.QUERY_FAULT_SET,
                                {"agent": self.agent_id})
        replies = session.get(protocol.fault_set_key(self.session_id),
                              zenoh.handlers.FifoChannel(8), payload=request, timeout=timeout)
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                env = protocol.verify(self._secret, self.session_id, reply.ok.payload.to_bytes(),
                                      replay_guard=self._replay)
            except protocol.ProtocolError as exc:
                log.warning("faultplane agent rejected a fault set: %s", exc)
                continue
            if env.kind == protocol.MSG_FAULT_SET:
                specs = [protocol.FaultSpec.from_wire(f) for f in env.body.get("faults", [])]
                return specs, dict(env.body.get("mutators", {}))
        return None
