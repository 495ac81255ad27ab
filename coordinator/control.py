"""The coordinator's side of the Zenoh control plane.

It listens (agents dial in; the transport accepts only parties that hold the run's
secret, see ``zenoh_link``), holds the coordinator's liveliness token, tracks agents by
their tokens and state publications, sends signed commands addressed to the agents it
expects and counts their explicit acks to those very commands (a ``get`` to an agent
that is not connected yet returns no reply at once, not a timeout), and serves the active
fault set to agents that (re)connect.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from faultplane_agent import protocol, rules
from faultplane_agent.zenoh_link import (
    ChannelWorkers,
    connect_auth,
    listen_auth,
    one_worker_runtime,
    peer_config,
)

from .events import AgentJoined, AgentLost, EventBus, agent_event
from .local_commands import LocalBatch, LocalCommands, routes

log = logging.getLogger("faultplane.control")

FaultSetProvider = Callable[[], tuple[list[dict[str, Any]], dict[str, str]]]

# How long a fault-set request waits for its agent's liveliness token to reach us: the
# fault set is read only once the agent is known, so the installs sent after it name it.
FAULT_SET_JOIN_WAIT_S = 1.0
# How long a coordinator with a router waits for it at its start.
ROUTER_WAIT_MS = 30000


def runs_python(kinds: Iterable[str]) -> bool:
    """Whether one of ``kinds`` runs Python code (a mutator): only an agent that
    ``runs_python`` applies it."""
    return any(rules.rules_for(k).runs_python for k in kinds)


@dataclass
class AgentInfo:
    """One connected agent, as its latest state publication describes it."""

    agent_id: str
    pid: int = 0
    host: str = ""
    nodes: list[str] = field(default_factory=list)
    publishers: list[dict[str, Any]] = field(default_factory=list)
    subscriptions: list[dict[str, Any]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)
    faults_revision: int = -1  # of the agent's fault table, as ``faults`` describes it
    argv: list[str] = field(default_factory=list)
    in_process: bool = False
    joined_at: float = 0.0
    has_state: bool = False
    lost_at: float = 0.0  # time.monotonic() when its token went (0: not lost)
    came_up: bool = False  # it reported a node at some point (its process came up)
    # Service servers and clients (``role``: "server" or "client").
    services: list[dict[str, Any]] = field(default_factory=list)
    # Action servers and clients (``role``: "server" or "client"; ``action``: the name).
    actions: list[dict[str, Any]] = field(default_factory=list)
    # The agent's clock minus the coordinator's (seconds), within ``clock_uncertainty``:
    # from the timestamps of its replies (see :meth:`note_clock`); None until measured.
    clock_offset: float | None = None
    clock_uncertainty: float = float("inf")
    # False for a native process (rmw_faultplane): it cannot run a Python mutator.
    runs_python: bool = True
    # Where its publisher plans run: "c" (faultplane_agent._fastpath) or "python"; ""
    # when it does not say (a native process, an older agent).
    fastpath: str = ""

    def applies(self, kinds: Iterable[str]) -> bool:
        """True unless one of ``kinds`` runs Python code (a mutator) and it cannot."""
        return self.runs_python or not runs_python(kinds)

    def note_clock(self, sent: float, received: float, replied: float) -> None:
        """One round trip: a request sent at ``sent`` and answered at ``received`` (our
        clock) by a reply the agent signed at ``replied`` (its clock). The reply was
        signed within the round trip: its midpoint is within half of it. The tightest
        round trip so far is kept."""
        half = max(0.0, received - sent) / 2
        if half < self.clock_uncertainty:
            self.clock_offset = replied - (sent + half)
            self.clock_uncertainty = half

    def to_coordinator_time(self, agent_time: float) -> float:
        """A ``time.time()`` of the agent's process, on the coordinator's clock."""
        return agent_time - (self.clock_offset or 0.0)

    def update(self, body: dict[str, Any]) -> None:
        self.pid = int(body.get("pid", self.pid))
        self.host = str(body.get("host", self.host))
        self.nodes = list(body.get("nodes", []))
        self.publishers = list(body.get("publishers", []))
        self.subscriptions = list(body.get("subscriptions", []))
        self.update_faults(body)
        self.argv = list(body.get("argv", []))
        self.in_process = bool(body.get("in_process", False))
        self.has_state = True
        self.came_up = self.came_up or bool(self.nodes)
        self.services = list(body.get("services", []))
        self.actions = list(body.get("actions", []))
        self.runs_python = bool(body.get("runs_python", True))
        self.fastpath = str(body.get("fastpath", ""))

    def update_faults(self, body: dict[str, Any]) -> None:
        """Take the faults ``body`` (a state or a command's ack) describes, unless this
        already holds a newer description (an ack overtaking a state in flight)."""
        revision = int(body.get("faults_revision", -1))
        if "faults" in body and revision >= self.faults_revision:
            self.faults = list(body["faults"])
            self.faults_revision = revision

    def topics(self) -> set[str]:
        return {e["topic"] for e in self.publishers} | {e["topic"] for e in self.subscriptions}


@dataclass
class CommandResult:
    """What a barrier command got back: acks per agent, and who did not answer."""

    acks: dict[str, dict[str, Any]]
    missing: set[str]
    lost: set[str]


class ControlPlane:
    """The coordinator's Zenoh session and everything that runs on it."""

    def __init__(self, session_id: str, secret: bytes, listen: str, *, auth_file: str,
                 tls: dict[str, Any] | None = None, events: EventBus | None = None,
                 router: str | None = None,
                 local_commands: LocalCommands | None = None) -> None:
        """``auth_file``: the Zenoh user/password dictionary (``zenoh_link.auth_dictionary``);
        ``events``: where agent joins, losses and agent events go; ``router``: dial that
        Zenoh router (``faultplane router``) instead of listening on ``listen``;
        ``local_commands``: the socket this host's agents take their commands on (started
        and closed with the plane), or None for Zenoh only."""
        self.router = router
        self.local_commands = local_commands
        self.session_id = session_id
        self.events = events if events is not None else EventBus()
        self.listen = listen
        self._tls = tls
        self._auth_file = auth_file
        self._secret = secret
        self._session: Any = None
        self._declared: list[Any] = []
        self._agents: dict[str, AgentInfo] = {}
        self._lost: dict[str, AgentInfo] = {}
        self._cond = threading.Condition()
        self._workers = ChannelWorkers("faultplane-coord")
        self._closed = self._workers.closed
        self._fault_set: FaultSetProvider = lambda: ([], {})
        self._status: Callable[[], dict[str, Any]] = lambda: {}
        self._replay = protocol.ReplayGuard()
        self._paused: set[str] = set()  # agents whose process pause_node stopped
        self._host_name = socket.gethostname()  # agents of another host: never local

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        import zenoh

        sid = self.session_id
        if self.local_commands is not None:
            try:
                self.local_commands.start()
            except OSError as exc:  # e.g. a run directory whose path is too long for it
                log.warning("faultplane coordinator: no local command socket at %s (%s): "
                            "commands go over Zenoh", self.local_commands.path, exc)
                self.local_commands = None
        if self.router is not None:  # agents meet us there: the router authenticates
            config = peer_config(connect=[self.router], tls=self._tls,
                                 auth=connect_auth(self._secret))
            # A router forwards between a client and its peers, not between two peers
            # that are not linked: the coordinator is its client (and waits for it).
            config.insert_json5("mode", '"client"')
            config.insert_json5("connect/timeout_ms", str(ROUTER_WAIT_MS))
            config.insert_json5("connect/exit_on_failure", "true")
        else:
            config = peer_config(listen=[self.listen], tls=self._tls,
                                 auth=listen_auth(self._auth_file))
        with one_worker_runtime():
            try:
                self._session = session = zenoh.open(config)
            except Exception as exc:
                if self.router is None:
                    raise
                raise RuntimeError(f"no router answered at {self.router} within "
                                   f"{ROUTER_WAIT_MS / 1000:.0f} s (start `faultplane router` "
                                   f"with the run's zenoh-auth): {exc}") from exc
        fifo = zenoh.handlers.FifoChannel
        tokens = session.liveliness().declare_subscriber(
            protocol.agent_tokens_selector(sid), fifo(1024), history=True)
        states = session.declare_subscriber(protocol.agent_state_key(sid), fifo(1024))
        events = session.declare_subscriber(protocol.agent_event_key(sid), fifo(4096))
        fault_set = session.declare_queryable(protocol.fault_set_key(sid), fifo(256))
        status = session.declare_queryable(protocol.status_key(sid), fifo(16))
        token = session.liveliness().declare_token(protocol.coordinator_token_key(sid))
        self._declared = [tokens, states, events, fault_set, status, token]
        self._workers.drain(tokens, self._token_sample, "tokens")
        self._workers.drain(states, self._state_sample, "states")
        self._workers.drain(events, self._event_sample, "events")
        self._workers.drain(fault_set, self._serve_fault_set, "faultset")
        self._workers.drain(status, self._serve_status, "status")

    def close(self) -> None:
        if self._closed.is_set():
            return
        session, self._session = self._session, None
        declared, self._declared = self._declared, []
        self._workers.close(declared, session)
        if self.local_commands is not None:
            self.local_commands.close()
        with self._cond:
            self._cond.notify_all()

    def set_fault_set_provider(self, provider: FaultSetProvider) -> None:
        self._fault_set = provider

    def set_status_provider(self, provider: Callable[[], dict[str, Any]]) -> None:
        self._status = provider


    # ------------------------------------------------------------------ agents
    def agents(self) -> list[AgentInfo]:
        with self._cond:
            return [a for a in self._agents.values() if a.has_state]

    def agent_ids(self) -> set[str]:
        with self._cond:
            return set(self._agents)

    def set_paused(self, agent_id: str, paused: bool) -> None:
        """A paused agent's process is stopped (``pause_node``): commands neither name
        nor wait for it (it could not answer), and reach the others by their own keys (a
        query to every agent would wait for the stopped one's final reply)."""
        with self._cond:
            if paused:
                self._paused.add(agent_id)
            else:
                self._paused.discard(agent_id)

    def lost_agents(self) -> dict[str, AgentInfo]:
        with self._cond:
            return dict(self._lost)

    def wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait until ``predicate()`` (re-checked on every agent change) or the timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed.is_set():
                    return predicate()
                self._cond.wait(min(remaining, 0.1))
            return True

    def _token_sample(self, sample: Any) -> None:
        import zenoh

        try:
            agent_id = protocol.agent_id_from_key(str(sample.key_expr))
        except protocol.ProtocolError:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            with self._cond:
                self._agents.setdefault(agent_id, AgentInfo(agent_id, joined_at=time.time()))
            self._workers.spawn(lambda: self._fetch_state(agent_id), "fetch")
            return
        with self._cond:
            info = self._agents.pop(agent_id, None)
            if info is not None:
                info.lost_at = time.monotonic()
                self._lost[agent_id] = info
            self._cond.notify_all()
        if info is not None:
            self.events.emit(AgentLost(agent=agent_id, pid=info.pid, nodes=info.nodes,
                                       topics=sorted(info.topics())))

    def refresh_states(self, agent_ids: Iterable[str], timeout: float) -> None:
        """Ask each of ``agent_ids`` for its state now, and take the answers (each query
        waits at most ``timeout`` s): what they announce, without waiting for their next
        publication."""
        for agent_id in sorted(agent_ids):
            self._fetch_state(agent_id, timeout)

    def _fetch_state(self, agent_id: str, timeout: float = 5.0) -> None:
        import zenoh

        session = self._session
        if session is None:
            return
        sent = time.time()
        replies = session.get(protocol.agent_state_key(self.session_id, agent_id),
                              zenoh.handlers.FifoChannel(4), timeout=max(0.01, timeout))
        for reply in replies:
            if reply.ok is not None:
                self._accept_state(agent_id, reply.ok.payload.to_bytes(), joined=True,
                                   sent=sent)

    def _accept_state(self, agent_id: str, payload: bytes, joined: bool = False,
                      sent: float | None = None) -> None:
        received = time.time()
        try:
            env = protocol.verify(self._secret, self.session_id, payload, max_age_s=None)
        except protocol.ProtocolError as exc:
            log.warning("faultplane coordinator rejected a state from %s: %s", agent_id, exc)
            return
        if env.body.get("agent") != agent_id:
            return
        with self._cond:
            info = self._agents.get(agent_id)
            if info is None:
                return
            first = not info.has_state
            info.update(env.body)
            if sent is not None:  # the answer to our query: a clock sample
                info.note_clock(sent, received, env.ts)
            self._cond.notify_all()
        if first:
            self.events.emit(AgentJoined(agent=agent_id, pid=info.pid, nodes=info.nodes))

    def _state_sample(self, sample: Any) -> None:
        try:
            agent_id = protocol.agent_id_from_key(str(sample.key_expr))
        except protocol.ProtocolError:
            return
        self._accept_state(agent_id, sample.payload.to_bytes())

    def _event_sample(self, sample: Any) -> None:
        try:
            env = protocol.verify(self._secret, self.session_id, sample.payload.to_bytes(),
                                  max_age_s=None)
        except protocol.ProtocolError as exc:
            log.warning("faultplane coordinator rejected an event: %s", exc)
            return
        body = env.body
        when = body.get("time")
        if isinstance(when, int | float) and not isinstance(when, bool):
            body = dict(body, time=self.to_coordinator_time(str(body.get("agent", "")),
                                                            float(when)))
        self.events.emit(agent_event(body))

    def to_coordinator_time(self, agent_id: str, agent_time: float) -> float:
        """A time an agent stamped (its clock), on the coordinator's clock (as it is when
        its offset is unknown)."""
        with self._cond:
            info = self._agents.get(agent_id) or self._lost.get(agent_id)
        return agent_time if info is None else info.to_coordinator_time(agent_time)

    def _verified_query(self, query: Any, what: str) -> protocol.Envelope | None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            return protocol.verify(self._secret, self.session_id, payload,
                                   replay_guard=self._replay)
        except protocol.ProtocolError as exc:
            log.warning("faultplane coordinator refused a %s query: %s", what, exc)
            return None

    def _serve_fault_set(self, query: Any) -> None:
        request = self._verified_query(query, "fault-set")
        if request is None:
            return
        agent = str(request.body.get("agent", ""))
        # Read the set only once the agent's token is in: a fault registered after this
        # read is installed by a command whose recipients include the agent (the blocks
        # register first, then address every known agent), so no fault falls between.
        if not self.wait(lambda: agent in self._agents, FAULT_SET_JOIN_WAIT_S):
            log.warning("faultplane coordinator: agent %s asked for the fault set but its "
                        "token did not arrive within %.1f s", agent, FAULT_SET_JOIN_WAIT_S)
        faults, mutators = self._fault_set()
        query.reply(protocol.fault_set_key(self.session_id),
                    protocol.sign(self._secret, self.session_id, protocol.MSG_FAULT_SET,
                                  {"faults": faults, "mutators": mutators},
                                  to=[agent], re=request.id))

    def _serve_status(self, query: Any) -> None:
        request = self._verified_query(query, "status")
        if request is None:
            return
        query.reply(protocol.status_key(self.session_id),
                    protocol.sign(self._secret, self.session_id, protocol.MSG_STATUS,
                                  self._status(), re=request.id))

    # ------------------------------------------------------------------ commands
    def declare_subscriber(self, key: str, handler: Any) -> Any:
        """A Zenoh subscriber on this plane's session, for a stream beside the commands
        (the capture's tap); RuntimeError once the plane is closed."""
        session = self._session
        if session is None:
            raise RuntimeError("the coordinator's control plane is closed")
        return session.declare_subscriber(key, handler)

    def verify_frame(self, payload: bytes) -> tuple[dict[str, Any], bytes]:
        """A binary frame's header and data, checked against this run's secret
        (:func:`protocol.verify_frame`; ProtocolError if it is not the run's)."""
        return protocol.verify_frame(self._secret, self.session_id, payload)

    def command(self, kind: str, body: dict[str, Any], expected: set[str],
                timeout: float, *, also_to: set[str] | None = None) -> CommandResult:
        """Send ``kind`` to the agents ``expected`` and wait for an ack from each.

        Every command names its recipients (an agent that joined after it was sent
        refuses it, so a captured command cannot be replayed into it), and only acks that
        answer one of this call's commands, from an expected agent, count. ``also_to``
        are named in the first send too, but not waited for. Agents that leave meanwhile
        are reported as lost, not waited for. Unanswered agents are asked again
        individually until the timeout.
        """
        import zenoh

        deadline = time.monotonic() + timeout
        acks: dict[str, dict[str, Any]] = {}
        sent: dict[str, float] = {}  # this call's command ids (acks answer one): send time
        selector = protocol.agent_command_key(self.session_id, "*")
        with self._cond:
            paused = set(self._paused)
        expected, also_to = set(expected) - paused, (also_to or set()) - paused
        pending = set(expected)
        first = bool(expected or also_to)
        local = self.local_commands.open_batch() if self.local_commands is not None else None
        try:
            while first or (pending and deadline > time.monotonic()):
                session = self._session
                if session is None:
                    raise RuntimeError("the coordinator is closed")
                remaining = deadline - time.monotonic()
                recipients = pending | also_to if first else pending
                over_zenoh = self._send_local(local, kind, body, recipients, sent)
                # Each by its own key: after some answered, for a single one (the others
                # would refuse it), while one is paused (a wildcard would wait for its
                # reply), and beside local connections (a wildcard would reach them too).
                if (paused or len(over_zenoh) == 1 or (acks and not first)
                        or (local is not None and self._has_local_connections())):
                    targets = [(protocol.agent_command_key(self.session_id, a), {a})
                               for a in sorted(over_zenoh)]
                else:
                    targets = [(selector, over_zenoh)] if over_zenoh else []
                first = False
                for key, named in targets:
                    msg_id = protocol.new_message_id()
                    sent[msg_id] = time.time()
                    payload = protocol.sign(self._secret, self.session_id, kind, body,
                                            msg_id=msg_id, to=named)
                    replies = session.get(key, zenoh.handlers.FifoChannel(1024),
                                          payload=payload, target=zenoh.QueryTarget.ALL,
                                          consolidation=zenoh.ConsolidationMode.NONE,
                                          timeout=max(0.05, min(remaining, 2.0)))
                    for reply in replies:
                        self._take_zenoh_ack(reply, expected, acks, sent)
                if local is not None:
                    local.wait(max(0.0, min(deadline - time.monotonic(), 2.0)))
                    self._take_local_acks(local, expected, acks, sent)
                pending = expected - set(acks)
                if pending:  # the lost ones are asked about only if someone did not answer
                    pending -= self._lost_now(pending)
                if pending:
                    # Do not spin: an agent that is still connecting gets a moment.
                    self._closed.wait(min(0.02, max(0.0, deadline - time.monotonic())))
        finally:
            if local is not None:
                local.close()
        lost = self._lost_now(expected)
        missing = expected - set(acks) - lost
        return CommandResult(acks=acks, missing=missing, lost=lost)

    def _has_local_connections(self) -> bool:
        return self.local_commands is not None and self.local_commands.has_connections()

    def _send_local(self, local: LocalBatch | None, kind: str, body: dict[str, Any],
                    recipients: set[str], sent: dict[str, float]) -> set[str]:
        """Send the command to each of ``recipients`` with a live local connection (whose
        peer is the pid the agent announced) and not already waiting for it there; the
        rest, for Zenoh."""
        if local is None:
            return set(recipients)
        waiting = local.waiting_for()
        with self._cond:
            announced = [(a, self._agents[a].pid) for a in sorted(recipients)
                         if a in self._agents and a not in waiting
                         and self._agents[a].host == self._host_name]
        connections = routes(self.local_commands, announced)
        if connections:
            msg_id = protocol.new_message_id()
            sent[msg_id] = time.time()
            local.send(connections, {"id": msg_id, "ts": sent[msg_id], "kind": kind,
                                     "body": body, "to": sorted(recipients)})
        return set(recipients) - set(connections) - waiting

    def _take_zenoh_ack(self, reply: Any, expected: set[str], acks: dict[str, dict[str, Any]],
                        sent: dict[str, float]) -> None:
        sample = reply.ok if reply.ok is not None else reply.err
        if sample is None:
            return
        try:
            env = protocol.verify(self._secret, self.session_id, sample.payload.to_bytes(),
                                  max_age_s=None, reply_to=sent)
        except protocol.ProtocolError as exc:
            log.warning("faultplane coordinator rejected an ack: %s", exc)
            return
        taken = self._take_ack(str(env.body.get("agent", "")), env.body, env.re, env.ts,
                               expected, acks, sent)
        if taken is not None:
            self._note_acks([taken])

    def _take_local_acks(self, local: LocalBatch, expected: set[str],
                         acks: dict[str, dict[str, Any]], sent: dict[str, float]) -> None:
        answered, broken = local.take()
        taken = []
        for agent, message in answered:
            body, re, ts = message.get("body"), message.get("re"), message.get("ts")
            if isinstance(body, dict) and isinstance(re, str) and isinstance(ts, int | float):
                accepted = self._take_ack(agent, body, re, float(ts), expected, acks, sent)
                if accepted is not None:
                    taken.append(accepted)
        self._note_acks(taken)  # under one lock for the batch
        if broken:
            log.info("faultplane coordinator: local connection of %s closed during a "
                     "command: asking over Zenoh", ", ".join(sorted(broken)))

    def _take_ack(self, agent: str, body: dict[str, Any], re: str | None, replied: float,
                  expected: set[str], acks: dict[str, dict[str, Any]],
                  sent: dict[str, float]
                  ) -> tuple[str, dict[str, Any], float | None, float] | None:
        """Count ``body`` in ``acks`` if it answers one of this call's commands (``sent``)
        from an ``expected`` agent; what :meth:`_note_acks` takes from it (None: not
        counted). The caller notes it, a batch's under one lock."""
        # Not expected: e.g. an agent that joined since, refusing a command that does not
        # name it (it gets the fault set when it joins).
        if agent in expected and re in sent:
            acks[agent] = body
            return agent, body, sent.get(re or ""), replied
        return None

    def broadcast(self, kind: str, body: dict[str, Any], timeout: float) -> CommandResult:
        """:meth:`command` to every agent known now, waiting for each."""
        return self.command(kind, body, self.agent_ids(), timeout)

    def _note_acks(self, answered: Iterable[tuple[str, dict[str, Any], float | None, float]]
                   ) -> None:
        """Take what acks tell about their agents: each (agent, ack body, when its command
        was sent, when the agent answered)."""
        # An ack of a change carries the agent's faults: agents publish no state after
        # a command (that publication cost every agent and the coordinator as much again).
        received = time.time()
        with self._cond:
            for agent_id, body, sent, replied in answered:
                info = self._agents.get(agent_id)
                if info is None:
                    continue
                if "faults" in body:
                    info.update_faults(body)
                if sent is not None:
                    info.note_clock(sent, received, replied)

    def _lost_now(self, expected: set[str]) -> set[str]:
        with self._cond:
            return {a for a in expected if a not in self._agents}

    # ------------------------------------------------------------------ requests
    def request(self, key: str, kind: str, body: dict[str, Any], *, to: list[str],
                timeout: float) -> list[protocol.Envelope]:
        """One signed query of ``kind`` to ``key`` naming ``to``; the verified replies
        that answer it (none if nobody serves ``key`` now: a get then returns at once).
        Used for the host agents (coordinator/hosts.py)."""
        import zenoh

        session = self._session
        if session is None:
            raise RuntimeError("the coordinator's control plane is closed")
        msg_id = protocol.new_message_id()
        payload = protocol.sign(self._secret, self.session_id, kind, body, msg_id=msg_id, to=to)
        replies = session.get(key, zenoh.handlers.FifoChannel(64), payload=payload,
                              target=zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE,
                              timeout=max(0.05, timeout))
        answers = []
        for reply in replies:
            sample = reply.ok if reply.ok is not None else reply.err
            if sample is None:
                continue
            try:
                answers.append(protocol.verify(self._secret, self.session_id,
                                               sample.payload.to_bytes(), max_age_s=None,
                                               reply_to={msg_id}))
            except protocol.ProtocolError as exc:
                log.warning("faultplane coordinator rejected a reply to %s: %s", kind, exc)
        return answers

    def live_tokens(self, selector: str, timeout: float = 2.0) -> list[str]:
        """The keys of the liveliness tokens matching ``selector`` now."""
        session = self._session
        if session is None:
            return []
        import zenoh

        replies = session.liveliness().get(selector, zenoh.handlers.FifoChannel(64),
                                           timeout=timeout)
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]
