"""The relay: the agent of the native processes of one host, on Zenoh.

A process on rmw_faultplane (C, C++, or Python without the Python agent) has no Zenoh
and no Python agent: it connects to this relay over a Unix socket instead (the shim's
control.c). For each such process the relay opens an ``AgentSession`` under the
process's own agent id, so to the coordinator a native process is an agent like any
other: its nodes, endpoints, faults and counters are in ``agents()``, barriers count it,
commands name it. The relay verifies every command (the session does, as for a Python
agent; on this host it also takes them on the coordinator's local command socket, one
connection per native process, in that process's name), applies the rulebook, and
hands the shim a simplified line form (see control.c); it keeps the shim's fault table's
description (specs, generations, removals) so acks and states say what a Python agent's
would.

Only the run's user can reach the socket: it lives in the run directory (0700), is
itself 0600, and a peer whose uid is not ours is refused (``SO_PEERCRED``), as is one
whose ``hello`` names another pid than the kernel's. The shims revert their faults when
the relay goes (end of file) or stops pinging (a lease), and the relay tells them to when
the coordinator goes (its token), so every path of the Python agents' fail-safe holds.

For partitions (native/src/partition.c) every shim is also told the nodes of the host's
other native processes by pid (``peer``) and the host's id in Fast DDS GIDs (``host``,
which a shim with a publisher finds): a new publisher's GID carries its pid before the
ROS graph knows its node.

A capture's published stream (``include_published=True``) comes from each shim on a
channel of its own, which ``relay_tap.NativeTap`` forwards as a Python agent's tap frames.

Run by the coordinator: ``python -m faultplane_agent.relay --socket PATH`` with the
run's ``FAULTPLANE_ENDPOINT``, ``FAULTPLANE_SESSION`` and ``FAULTPLANE_SECRET_FILE``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import signal
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import field_edits, protocol, rules
from .local_commands import client_from_environment
from .protocol import FaultSpec
from .relay_tap import NativeTap
from .schedules import (
    SCHEDULE_ORIGIN,
    Ramp,
    Steps,
    finite_number,
    from_wire,
    is_schedule,
)
from .session import AgentSession

log = logging.getLogger("faultplane.agent.relay")

# How often the relay pings each shim; a shim that hears nothing for its lease (1 s,
# control.c LEASE_MS) removes its faults.
PING_INTERVAL_S = 0.2
# How long a command waits for the shim's answer.
SHIM_TIMEOUT_S = 2.0
MAX_LINE = 2048
# The kind the shim counts "cut" (in the slot of its line's "dropped").
PARTITION = "partition"


class ShimError(RuntimeError):
    """The shim refused a command, or did not answer it."""


def peer_credentials(conn: socket.socket) -> tuple[int, int]:
    """(pid, uid) of the process at the other end of a Unix socket."""
    creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, _gid = struct.unpack("3i", creds)
    return pid, uid


def _argv_of(pid: int) -> list[str]:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return [part.decode(errors="replace") for part in raw.split(b"\0") if part]


# The counters the shim reports per fault, in its order (fp_faults.c, describe).
SHIM_COUNTERS = ("seen", "dropped", "delayed", "overflowed", "duplicated", "reordered",
                 "mutated")
# A partition's counters, in the same form (partition.c): ``cut`` where a drop counts.
PARTITION_COUNTERS = ("seen", "cut", "delayed", "overflowed", "duplicated", "reordered",
                      "mutated")


def _line(word: str, spec: FaultSpec, *values: object) -> str:
    """``<word> <topic> <values...>``: numbers as the shim parses them (repr of a float,
    an int's digits)."""
    return " ".join([word, spec.topic, *(repr(v) if isinstance(v, float) else str(v)
                                         for v in values)])


# The points of one ``steps`` line to the shim (fp_schedule.h): at most about 50 bytes
# each, so a chunk stays well inside a control line.
STEPS_PER_LINE = 32


def _number(value: float) -> str:
    return repr(float(value))


def _value(spec: FaultSpec, name: str) -> str:
    """Parameter ``name``'s word on the shim's line (fp_schedule.h): a number, a ramp, or
    ``steps:<count>`` (its points go before the install: ``schedule_lines``)."""
    value = spec.params[name]
    if not is_schedule(value):
        return _number(value)
    schedule = from_wire(value)
    if isinstance(schedule, Ramp):
        return ":".join(["ramp", *map(_number, (schedule.start, schedule.end,
                                                  schedule.over_s))])
    return f"steps:{len(schedule.points)}"


def schedule_lines(spec: FaultSpec) -> list[str]:
    """The ``steps`` lines that go before ``spec``'s install (none without steps): its
    points in chunks, in order (fp_schedule.h)."""
    kind = SHIM_KINDS.get(spec.kind)
    value = spec.params.get(kind.scheduled) if kind is not None and kind.scheduled else None
    if not is_schedule(value):
        return []
    schedule = from_wire(value)  # type: ignore[arg-type]
    if not isinstance(schedule, Steps):
        return []
    points, count = schedule.points, len(schedule.points)
    return [f"steps {spec.fault_id} {first} {count} " +
            ",".join(f"{_number(t)}:{_number(v)}" for t, v in points[first:first + STEPS_PER_LINE])
            for first in range(0, count, STEPS_PER_LINE)]


def start_line(fault_id: str, origin: float) -> str:
    """The shim's ``start``: fault ``fault_id``'s schedule counts from wall time
    ``origin`` (s), in ns as the shim's clock reads it."""
    return f"start {fault_id} {round(origin * 1e9)}"


def _seeded(params: dict[str, Any]) -> tuple[int, int]:
    return int(params["seed"]), int(params.get("salt", 0))


def _drop_words(spec: FaultSpec) -> str:
    params, received = spec.params, spec.placement == "subscriber"
    rate, burst = _value(spec, "rate"), float(params.get("burst", 1.0))
    if burst == 1.0:
        return _line("droprx" if received else "drop", spec, rate, *_seeded(params))
    return _line("burstrx" if received else "burst", spec, rate, burst, *_seeded(params))


def _placed(word: str, spec: FaultSpec) -> str:
    """A kind's line word at its placement: ``<kind>rx`` at the subscriptions (control.c's
    rows of native/src/kinds.c)."""
    return f"{word}rx" if spec.placement == "subscriber" else word


def _delay_words(spec: FaultSpec) -> str:
    p = spec.params
    return _line(_placed("delay", spec), spec, _value(spec, "ms"), float(p.get("jitter_ms", 0.0)))


def _duplicate_words(spec: FaultSpec) -> str:
    return _line(_placed("duplicate", spec), spec, _value(spec, "rate"), *_seeded(spec.params))


def _reorder_words(spec: FaultSpec) -> str:
    p = spec.params
    return _line(_placed("reorder", spec), spec, _value(spec, "rate"), int(p["hold"]), *_seeded(p))


def _limit_rate_words(spec: FaultSpec) -> str:
    return _line(_placed("limit_rate", spec), spec, _value(spec, "hz"))


def _fields_words(spec: FaultSpec) -> str:
    # Its own form (control.c): the nodes come before the edits, which end the line.
    return _line("fields" if spec.placement == "publisher" else "fieldsrx", spec,
                 int(spec.params["seed"]))


def _limit_bandwidth_words(spec: FaultSpec) -> str:
    p = spec.params
    return _line(_placed("limit_bandwidth", spec), spec, _value(spec, "bytes_per_s"),
                 int(p.get("queue", rules.DEFAULT_BANDWIDTH_QUEUE)))


def _drop_requests_words(spec: FaultSpec) -> str:
    word = "drop_requests" if spec.placement == "server" else "drop_requests_sent"
    return _line(word, spec, _value(spec, "rate"), *_seeded(spec.params))


def _delay_responses_words(spec: FaultSpec) -> str:
    p = spec.params
    return _line("delay_responses", spec, _value(spec, "ms"), float(p.get("jitter_ms", 0.0)),
                 float(rules.max_drain_s(p) * 1000.0))


@dataclass(frozen=True)
class ShimKind:
    """How the shim applies one fault kind: where, the parameter a schedule may vary
    (its word on the line: ``_value``; steps' points: ``schedule_lines``), the words of
    its install line after the fault id (control.c) and how many may be open on a topic."""

    placements: tuple[str, ...]
    scheduled: str
    words: Callable[[FaultSpec], str]
    per_topic: int = 0  # 0: as many as the rulebook allows


BOTH = ("publisher", "subscriber")

# The kinds the shim applies; any other fails the block entry on a native process. A new
# native kind adds its row here and its row in native/src/kinds.c.
SHIM_KINDS: dict[str, ShimKind] = {
    "drop": ShimKind(("publisher", "subscriber"), "rate", _drop_words),
    "delay": ShimKind(BOTH, "ms", _delay_words),
    "duplicate": ShimKind(BOTH, "rate", _duplicate_words),
    # Nested reorders compose (reorder.c, subscriber_chain.c), and with limit_bandwidth:
    # what a publisher's link lets go passes reorder then delay (limit_bandwidth.c).
    "reorder": ShimKind(BOTH, "rate", _reorder_words),
    "limit_rate": ShimKind(BOTH, "hz", _limit_rate_words),
    "limit_bandwidth": ShimKind(BOTH, "bytes_per_s", _limit_bandwidth_words),
    "corrupt_fields": ShimKind(("publisher", "subscriber"), "", _fields_words),
    # The service kinds (native/src/services.c), schedules as the topic kinds'; a
    # response is held at a server only (a client's take cannot give it back later).
    "drop_requests": ShimKind(("server", "client"), "rate", _drop_requests_words),
    "delay_responses": ShimKind(("server",), "ms", _delay_responses_words),
}

# The word a removal's ack adds when it drained a service's held responses (control.c).
DRAINED_WORD = "+drained:"

# The shim's endpoint words (its "pub|sub|srv|cli <+|-> ..." lines) by placement.
ENDPOINT_WORDS = {"publisher": "pub", "subscriber": "sub", "server": "srv", "client": "cli"}
# The role of a service endpoint word in an agent's state.
SERVICE_ROLES = {"srv": "server", "cli": "client"}


def native_kind(spec: FaultSpec, others: Iterable[FaultSpec] = ()) -> str | None:
    """Why the shim cannot apply ``spec`` here (``others``: the faults open on its topic
    at its placement), or None when it can."""
    if spec.kind == PARTITION:  # at the subscriptions of its receiving nodes
        return None
    kind = SHIM_KINDS.get(spec.kind)
    if kind is None or spec.placement not in kind.placements:
        return f"{spec.kind} at the {spec.placement}"
    if spec.kind == "corrupt_fields" and len(shim_install(spec)) > MAX_LINE - 64:
        return "field edits longer than a control line"
    others = list(others)
    if spec.placement == "subscriber":  # the subscriptions' chain composes them all
        return None
    if kind.per_topic and sum(1 for o in others if o.kind == spec.kind) >= kind.per_topic:
        return f"more than {kind.per_topic} {spec.kind} on a topic"
    return None


def shim_install(spec: FaultSpec) -> str:
    """The shim's line for a fault it can apply (see control.c)."""
    if spec.kind == PARTITION:
        return (f"install {spec.fault_id} partition {spec.params['direction']} "
                f"{','.join(spec.params['side_a'])} {','.join(spec.params['side_b'])}")
    nodes = ",".join(spec.target_nodes) or "*"
    line = f"install {spec.fault_id} {SHIM_KINDS[spec.kind].words(spec)} {nodes}"
    if spec.kind == "corrupt_fields":  # the edits end the line
        return f"{line} {field_edits.shim_word(spec.params['fields'])}"
    return line


def shim_counters(words: Iterable[str], partitions: set[str]) -> dict[str, dict[str, int]]:
    """The counters of the shim's ``id:seen:...`` words (fp_faults.c, partition.c), by fault
    id (``partitions``: the ids of partitions, whose second number is ``cut``). A word of
    another form is a ShimError naming it: a shim and a relay of different builds."""
    counters: dict[str, dict[str, int]] = {}
    for word in words:
        fault_id, *numbers = word.split(":")
        names = PARTITION_COUNTERS if fault_id in partitions else SHIM_COUNTERS
        if len(numbers) != len(names) or not all(n.isdigit() for n in numbers):
            raise ShimError(f"the shim's counters {word!r} are not {len(names)} numbers "
                            f"({':'.join(names)}): a shim of another build than the "
                            f"relay's (rebuild: pip install -e .)")
        counters[fault_id] = dict(zip(names, map(int, numbers), strict=True))
    return counters


def add_counts(counts: dict[str, int], more: dict[str, int]) -> dict[str, int]:
    """``counts`` plus ``more``, name by name (a new dict)."""
    return {**counts, **{name: counts.get(name, 0) + n for name, n in more.items()}}


class NativeProcess:
    """One shim's connection, and the agent it is on Zenoh."""

    def __init__(self, conn: socket.socket, pid: int, endpoint: str, session_id: str,
                 secret: bytes, on_gone: Callable[[NativeProcess], None],
                 on_nodes: Callable[[NativeProcess], None] = lambda process: None,
                 on_host: Callable[[str], None] = lambda line: None) -> None:
        self.pid = pid
        self.conn = conn
        self.agent_id = protocol.new_agent_id(pid)
        self.argv = _argv_of(pid)
        self._on_gone = on_gone
        self._on_nodes = on_nodes
        self._on_host = on_host
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self.nodes: list[str] = []
        # pub, sub, srv, cli: the shim's endpoints ("topic" holds a service's name)
        self.endpoints: dict[str, dict[tuple[str, str, int], dict[str, Any]]] = {
            word: {} for word in ENDPOINT_WORDS.values()}
        self.faults: dict[str, FaultSpec] = {}
        self.in_shim: set[str] = set()  # the faults the shim holds (the others act nowhere here)
        # What the shim had counted for a fault a move took out of it (a newer generation
        # that does not act in the shim): added to what it counts from now on.
        self.carried: dict[str, dict[str, int]] = {}
        self.removed: dict[str, int] = {}
        self.revision = 0
        # Request id -> where its answer goes (a C queue: cheaper to wait on and to wake
        # than an Event, one of each per request).
        self._pending: dict[str, queue.SimpleQueue[list[str]]] = {}
        self._next_request = 0
        self.session = AgentSession(endpoint, session_id, secret, self.agent_id,
                                    on_command=self.handle_command, state=self.state,
                                    on_coordinator=self.coordinator_changed, pid=pid)
        self.tap = NativeTap(self.session, secret, pid, self.request)
        # Commands come on the coordinator's local command socket too, as a Python
        # agent's do, once joined: one connection per native process, in its name.
        self.local_commands = client_from_environment(session_id, self.agent_id,
                                                      self.session.run_local_command, pid)
        self._commands: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
            protocol.CMD_INSTALL: self._install,
            protocol.CMD_REMOVE: self._remove,
            protocol.CMD_COUNTERS: lambda body: {"counters": self.counters()},
            protocol.CMD_TAP: self.tap.command,
            protocol.CMD_START_SCHEDULE: self._start_schedule,
        }

    def start(self, first: bytes) -> None:
        self.read_shim(first)
        self.session.start()
        if self.local_commands is not None:
            self.local_commands.start()

    # ------------------------------------------------------------------ the shim's side
    def read_shim(self, first: bytes) -> None:
        """Read the shim's lines (``first``: what came after its hello) in a thread."""
        threading.Thread(target=self._read, args=(first,), daemon=True,
                         name=f"faultplane-relay-{self.pid}").start()

    def send(self, line: str) -> bool:
        data = (line + "\n").encode()
        with self._write_lock:
            try:
                self.conn.sendall(data)
                return True
            except OSError:
                return False

    def request(self, words: str) -> list[str]:
        """Send a command to the shim and wait for its ``ok`` (its further words)."""
        answers: queue.SimpleQueue[list[str]] = queue.SimpleQueue()
        with self._lock:
            self._next_request += 1
            req = f"r{self._next_request}"
            self._pending[req] = answers
        command, _, rest = words.partition(" ")
        try:
            if not self.send(f"{command} {req}{' ' + rest if rest else ''}"):
                raise queue.Empty
            answer = answers.get(timeout=SHIM_TIMEOUT_S)
        except queue.Empty:
            raise ShimError(f"the native process {self.pid} did not answer {command}") from None
        finally:
            with self._lock:
                self._pending.pop(req, None)
        if not answer or answer[0] != "ok":
            raise ShimError(" ".join(answer[1:]) or "refused")
        return answer[1:]

    def _read(self, first: bytes) -> None:
        buffer = first
        try:
            while True:
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    self._shim_line(line.decode(errors="replace").split(" "))
                if len(buffer) > MAX_LINE:
                    log.warning("native process %d sent a line past %d bytes", self.pid,
                                MAX_LINE)
                    break
                chunk = self.conn.recv(4096)
                if not chunk:
                    break
                buffer += chunk
        except OSError:
            pass
        self.close()
        self._on_gone(self)

    def _shim_line(self, words: list[str]) -> None:
        kind = words[0]
        if kind == "ack" and len(words) >= 3:
            with self._lock:
                pending = self._pending.get(words[1])
            if pending is not None:
                pending.put(words[2:])
        elif kind == "node" and len(words) == 3:
            with self._lock:
                if words[1] == "+":
                    self.nodes.append(words[2])
                elif words[2] in self.nodes:
                    self.nodes.remove(words[2])
            self.session.mark_state_dirty()
            self._on_nodes(self)
        elif kind in self.endpoints and len(words) == 6 and words[5].isdigit():
            _, sign, node, topic, type_name, index = words
            key = (node, topic, int(index))
            with self._lock:
                if sign == "+":
                    self.endpoints[kind][key] = {"node": node, "topic": topic,
                                                 "type": type_name, "index": int(index)}
                else:
                    self.endpoints[kind].pop(key, None)
            self.session.mark_state_dirty()
        elif kind == "host" and len(words) == 3 and all(w.isdigit() for w in words[1:]):
            self._on_host(" ".join(words))
        elif kind == "cleared":
            # The shim's fail-safe ran (this relay was silent past its lease): what it held
            # is gone; fetch the active set again, as a Python agent does on reconnecting.
            log.warning("native process %d removed its faults (%s)", self.pid,
                        " ".join(words[1:]))
            with self._lock:
                for fault_id in self.in_shim:
                    self.faults.pop(fault_id, None)
                    self.carried.pop(fault_id, None)
                self.in_shim.clear()
                self.revision += 1
            threading.Thread(target=self._resync, daemon=True,
                             name=f"faultplane-relay-resync-{self.pid}").start()
        else:
            log.warning("native process %d sent an unknown line %r", self.pid,
                        " ".join(words)[:80])

    def peer_line(self, gone: bool = False) -> str:
        """What the other shims of this host are told of this process: its pid and nodes
        (a partition maps a publisher's GID, which carries the pid, to its node with it
        while the ROS graph does not list the node yet: native/src/partition.c)."""
        with self._lock:
            nodes = ",".join(self.nodes) or "*"
        return f"peer {self.pid} {'-' if gone else nodes}"

    def close(self) -> None:
        self.tap.close()
        if self.local_commands is not None:
            self.local_commands.close()
        self.session.close()
        with contextlib.suppress(OSError):
            self.conn.close()

    # ------------------------------------------------------------------ the agent's side
    def handle_command(self, env: protocol.Envelope) -> dict[str, Any]:
        handler = self._commands.get(env.kind)
        if handler is None:
            raise ValueError(f"unknown command kind {env.kind!r}")
        return handler(env.body)

    def _acts_here(self, spec: FaultSpec) -> bool:
        return not spec.target_pids or self.pid in spec.target_pids

    def _endpoint_count(self, spec: FaultSpec) -> int:
        """How many of this process's endpoints ``spec`` acts on (for a fault on nodes:
        how many of its nodes it names)."""
        if rules.endpoint_of(spec.kind) == "node":
            with self._lock:
                return sum(1 for n in self.nodes if n in spec.target_nodes)
        kind = ENDPOINT_WORDS.get(spec.placement)
        if kind is None:
            return 0
        with self._lock:
            return sum(1 for e in self.endpoints[kind].values() if e["topic"] == spec.topic
                       and (not spec.target_nodes or e["node"] in spec.target_nodes))

    def _install(self, body: dict[str, Any]) -> dict[str, Any]:
        spec = FaultSpec.from_wire(body["fault"])
        with self._lock:
            if self.removed.get(spec.fault_id, -1) >= spec.generation:
                return {"fault_id": spec.fault_id, "status": "already_removed"}
            current = self.faults.get(spec.fault_id)
            same_topic = [f for f in self.faults.values() if f.topic == spec.topic
                          and f.placement == spec.placement and f.fault_id != spec.fault_id]
        if current is not None and current.generation >= spec.generation:
            return dict(self._matches(current), status="already_installed")
        rules.validate(spec, same_topic)
        to_shim = False
        if self._acts_here(spec):
            unsupported = native_kind(spec, same_topic)
            to_shim = unsupported is None
            if to_shim:
                for line in schedule_lines(spec):
                    self.request(line)
                self.request(shim_install(spec))
                with self._lock:
                    self.in_shim.add(spec.fault_id)
                origin = spec.params.get(SCHEDULE_ORIGIN)
                if origin is not None:  # a (re)sync after the entry: counting already
                    self.request(start_line(spec.fault_id, float(origin)))
            elif self._endpoint_count(spec):
                raise ShimError(f"rmw_faultplane cannot apply {unsupported} yet "
                                f"(native process {self.pid})")
        if current is not None and not to_shim:
            # A move to where the shim does not act: its old install must not go on
            # faulting beside the new placement; what it counted is kept.
            self._take_out_of_shim(current)
        with self._lock:
            self.faults[spec.fault_id] = spec
            self.revision += 1
        return dict(self._matches(spec), status="installed", **self.describe())

    def _take_out_of_shim(self, spec: FaultSpec) -> None:
        """Remove ``spec`` from the shim, if it is there, keeping its counters in
        ``carried``."""
        with self._lock:
            if spec.fault_id not in self.in_shim:
                return
            self.in_shim.discard(spec.fault_id)
        counted, _released = self._shim_remove(spec)
        with self._lock:
            self.carried[spec.fault_id] = add_counts(self.carried.get(spec.fault_id, {}),
                                                     counted)

    def _shim_remove(self, spec: FaultSpec) -> tuple[dict[str, int], int]:
        """The shim's ``remove`` of ``spec``: its last counters, and how many held
        responses it released (delay_responses' drain: ``+drained:``)."""
        words = self.request(f"remove {spec.fault_id}")
        drained = [w for w in words if w.startswith(DRAINED_WORD)]
        counted = self._parse_counters([w for w in words if w not in drained],
                                       spec).get(spec.fault_id, self._zero_counters())
        return counted, int(drained[0][len(DRAINED_WORD):]) if drained else 0

    def _start_schedule(self, body: dict[str, Any]) -> dict[str, Any]:
        """As the Python agent's: the fault's schedule counts from ``origin``, the wall
        time the entry's barrier returned; the shim is told it (``start``)."""
        fault_id = str(body["fault_id"])
        origin = finite_number("schedule origin", body.get("origin"))
        with self._lock:
            spec = self.faults.get(fault_id)
            if spec is not None:
                spec.params[SCHEDULE_ORIGIN] = origin
            in_shim = fault_id in self.in_shim
        if spec is None:
            return {"fault_id": fault_id, "status": "absent"}
        if in_shim:
            self.request(start_line(fault_id, origin))
        return {"fault_id": fault_id, "status": "started"}

    def _remove(self, body: dict[str, Any]) -> dict[str, Any]:
        fault_id, generation = str(body["fault_id"]), int(body.get("generation", 0))
        with self._lock:
            self.removed[fault_id] = max(self.removed.get(fault_id, -1), generation)
            spec = self.faults.pop(fault_id, None)
            in_shim = fault_id in self.in_shim
            self.in_shim.discard(fault_id)
            carried = self.carried.pop(fault_id, {})
            if spec is not None:
                self.revision += 1
        if spec is None:
            return {"fault_id": fault_id, "status": "absent", **self.describe()}
        counters = add_counts(self._zero_counters(), carried)
        released, drain_s = 0, 0.0
        if in_shim:
            counted, released = self._shim_remove(spec)
            counters = add_counts(counters, counted)
            if released:  # delay_responses' held responses, on the drain's pace
                drain_s = self._wait_responses_drained(spec)
                counters["drained"] = released
        return {"fault_id": fault_id, "status": "removed", "counters": counters,
                "released": released, "drain_s": drain_s, **self.describe()}

    def _wait_responses_drained(self, spec: FaultSpec) -> float:
        """As the Python agent's removal of a delay: the shim drains the service's held
        responses within max_drain_ms (delay_responses.c); wait for the last, at most
        max_drain_ms + rules.DRAIN_SLACK_S; how long it took."""
        started = time.monotonic()
        deadline = started + rules.max_drain_s(spec.params) + rules.DRAIN_SLACK_S
        held = int(self.request(f"held {spec.topic}")[0])
        while held and time.monotonic() < deadline:
            time.sleep(0.005)  # the shim's drain is a few ms to max_drain_ms long
            held = int(self.request(f"held {spec.topic}")[0])
        if held:
            log.warning("faultplane: %s still held %d responses %.1f s after its "
                        "delay_responses was removed (native process %d)", spec.topic, held,
                        time.monotonic() - started, self.pid)
        return round(time.monotonic() - started, 4)

    @staticmethod
    def _zero_counters() -> dict[str, int]:
        return dict.fromkeys(rules.COUNTER_NAMES, 0)

    def _parse_counters(self, words: list[str],
                        removed: FaultSpec | None = None) -> dict[str, dict[str, int]]:
        """The shim's counters (``removed``: the fault just removed, no longer listed)."""
        with self._lock:
            specs = [*self.faults.values(), *([removed] if removed else [])]
        partitions = {s.fault_id for s in specs if s.kind == PARTITION}
        return {fault_id: dict(self._zero_counters(), **counted)
                for fault_id, counted in shim_counters([w for w in words if w],
                                                       partitions).items()}

    def counters(self) -> dict[str, dict[str, int]]:
        with self._lock:
            ids, in_shim = list(self.faults), set(self.in_shim)
        from_shim = self._parse_counters(self.request("counters")) if in_shim else {}
        # One control line holds about 20 faults' counters: the rest are asked one by one,
        # never reported as zeros.
        for fault_id in sorted(in_shim & set(ids) - set(from_shim)):
            from_shim.update(self._parse_counters(self.request(f"counters {fault_id}")))
        with self._lock:
            carried = {fid: dict(c) for fid, c in self.carried.items()}
        return {fid: add_counts(from_shim.get(fid, self._zero_counters()),
                                carried.get(fid, {})) for fid in ids}

    def _matches(self, spec: FaultSpec) -> dict[str, Any]:
        if spec.kind == PARTITION:  # the receiving nodes here: the shim cuts at them
            with self._lock:
                return {"cut_nodes": sum(1 for n in self.nodes if n in spec.target_nodes)}
        count = self._endpoint_count(spec) if self._acts_here(spec) else 0
        if spec.placement in SERVICE_ROLES.values():  # as the Python agent's: servers, clients
            return {f"{spec.placement}s": count}
        if spec.placement == "publisher":
            return {"publishers": count, "subscriptions": 0}
        return {"publishers": 0, "subscriptions": count}

    def describe(self) -> dict[str, Any]:
        with self._lock:
            specs, revision = list(self.faults.values()), self.revision
        # No counters, as a Python agent's (fault_table.FaultTable.describe).
        return {"faults": [dict(s.to_wire(), **self._matches(s)) for s in specs],
                "faults_revision": revision}

    def state(self) -> dict[str, Any]:
        with self._lock:
            body: dict[str, Any] = {
                "nodes": sorted(self.nodes),
                "publishers": sorted(self.endpoints["pub"].values(), key=repr),
                "subscriptions": sorted(self.endpoints["sub"].values(), key=repr),
                "services": sorted(({"node": e["node"], "service": e["topic"],
                                     "type": e["type"], "index": e["index"], "role": role}
                                    for word, role in SERVICE_ROLES.items()
                                    for e in self.endpoints[word].values()), key=repr),
            }
        body.update({"agent": self.agent_id, "pid": self.pid, "host": socket.gethostname(),
                     "argv": self.argv, "in_process": False, "native": True,
                     "runs_python": False})
        body.update(self.describe())
        return body

    def coordinator_changed(self, alive: bool) -> None:
        if not alive:
            if self.local_commands is not None:
                self.local_commands.coordinator_present(False)
            self.tap.clear()  # the shim's clear turns its tap off too
            with self._lock:
                self.faults.clear()
                self.in_shim.clear()
                self.carried.clear()
                self.revision += 1
            try:
                self.request("clear")
            except ShimError as exc:
                log.warning("native process %d: %s", self.pid, exc)
            return
        try:
            self._sync()
        finally:
            self.session.mark_state_dirty()
            self.send("synced")
            if self.local_commands is not None:  # joined: commands may come locally
                self.local_commands.coordinator_present(True)

    def _resync(self) -> None:
        try:
            self._sync()
        except Exception:  # the next coordinator token event syncs again
            log.warning("native process %d: resync failed", self.pid, exc_info=True)
        finally:
            self.session.mark_state_dirty()

    def _sync(self) -> None:
        fetched = self.session.fetch_fault_set()
        if fetched is None:
            log.warning("faultplane coordinator did not send its fault set")
            return
        wanted = {s.fault_id: s for s in fetched[0]}
        with self._lock:
            stale = [fid for fid in self.faults if fid not in wanted]
        for fault_id in stale:
            self._remove({"fault_id": fault_id, "generation": self.faults[fault_id].generation})
        for spec in wanted.values():
            try:
                self._install({"fault": spec.to_wire()})
            except (ShimError, ValueError) as exc:
                log.warning("native process %d: %s not installed: %s", self.pid,
                            spec.fault_id, exc)


class Relay:
    """Accepts the shims' connections on ``socket_path`` and runs one agent for each."""

    def __init__(self, socket_path: str, endpoint: str, session_id: str,
                 secret: bytes) -> None:
        self.socket_path = socket_path
        self._endpoint, self._session_id, self._secret = endpoint, session_id, secret
        self._processes: list[NativeProcess] = []
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._listener: socket.socket | None = None
        self._host_line = ""

    def serve(self) -> None:
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        previous = os.umask(0o177)
        try:
            listener.bind(self.socket_path)
        finally:
            os.umask(previous)
        os.chmod(self.socket_path, 0o600)
        listener.listen(64)
        self._listener = listener
        threading.Thread(target=self._ping, daemon=True, name="faultplane-relay-ping").start()
        while not self._stopped.is_set():
            try:
                conn, _ = listener.accept()
            except OSError:
                break
            threading.Thread(target=self._admit, args=(conn,), daemon=True,
                             name="faultplane-relay-admit").start()

    def _admit(self, conn: socket.socket) -> None:
        pid, uid = peer_credentials(conn)
        if uid != os.geteuid():
            log.warning("relay refused a connection from uid %d (pid %d)", uid, pid)
            conn.close()
            return
        conn.settimeout(SHIM_TIMEOUT_S)
        try:
            first = b""
            while b"\n" not in first and len(first) < MAX_LINE:
                chunk = conn.recv(256)
                if not chunk:
                    break
                first += chunk
        except OSError:
            first = b""
        conn.settimeout(None)
        hello, _, rest = first.partition(b"\n")
        if hello.split() == [b"tap", str(pid).encode()]:
            self._admit_tap(conn, pid, rest)
            return
        if hello.split() != [b"hello", str(pid).encode()]:
            log.warning("relay refused pid %d: it did not say hello as itself", pid)
            conn.close()
            return
        process = NativeProcess(conn, pid, self._endpoint, self._session_id, self._secret,
                                self._gone, self._tell_peers, self._tell_host)
        with self._lock:
            others = list(self._processes)
            self._processes.append(process)
            host_line = self._host_line
        for line in [*([host_line] if host_line else []), *(o.peer_line() for o in others)]:
            process.send(line)
        process.start(rest)

    def _admit_tap(self, conn: socket.socket, pid: int, rest: bytes) -> None:
        """A shim's tap channel (relay_tap.py): for the process connected as that pid."""
        with self._lock:
            process = next((p for p in self._processes if p.pid == pid), None)
        if process is None:
            log.warning("relay refused a tap channel from pid %d: no such native process", pid)
            conn.close()
            return
        process.tap.attach(conn, rest)

    def _gone(self, process: NativeProcess) -> None:
        with self._lock:
            if process in self._processes:
                self._processes.remove(process)
        self._tell_peers(process, gone=True)

    def _tell_host(self, line: str) -> None:
        """Every shim hears this host's id in Fast DDS GIDs (``host <b2> <b3>``), which a
        shim with a publisher found: its peers' pids in GIDs are told apart from other
        hosts' with it."""
        with self._lock:
            self._host_line = line
            processes = list(self._processes)
        for process in processes:
            process.send(line)

    def _tell_peers(self, process: NativeProcess, gone: bool = False) -> None:
        """Every other shim hears ``process``'s nodes (or that it is gone)."""
        line = process.peer_line(gone)
        with self._lock:
            others = [p for p in self._processes if p is not process]
        for other in others:
            other.send(line)

    def _ping(self) -> None:
        while not self._stopped.wait(PING_INTERVAL_S):
            with self._lock:
                processes = list(self._processes)
            for process in processes:
                process.send("ping")

    def stop(self) -> None:
        self._stopped.set()
        if self._listener is not None:
            self._listener.close()
        with self._lock:
            processes, self._processes = list(self._processes), []
        for process in processes:
            process.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m faultplane_agent.relay")
    parser.add_argument("--socket", required=True, help="the Unix socket to listen on")
    args = parser.parse_args(argv)
    logging.basicConfig(level=os.environ.get(protocol.ENV_LOG_LEVEL, "WARNING").upper(),
                        format="[faultplane relay %(levelname)s] %(message)s")
    endpoint = os.environ.get(protocol.ENV_ENDPOINT)
    session_id = os.environ.get(protocol.ENV_SESSION)
    secret = protocol.read_secret()
    if not endpoint or not session_id or secret is None:
        print("faultplane relay: needs FAULTPLANE_ENDPOINT, FAULTPLANE_SESSION and the "
              "secret (FAULTPLANE_SECRET_FILE)", file=sys.stderr)
        return 2
    relay = Relay(args.socket, endpoint, session_id, secret)

    def stop(signum: int, frame: object) -> None:
        relay.stop()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    relay.serve()
    relay.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
