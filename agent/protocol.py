"""The wire protocol shared by the coordinator and every agent.

One module, imported by both sides (the coordinator imports it from here, never the
reverse): the environment variables that hand a run to a child process, the Zenoh key
space, the signed envelope every message travels in, and the fault description.

Everything on the wire is JSON inside a signed envelope::

    {"env": {"v": 3, "sid": ..., "id": ..., "ts": ..., "kind": ..., "body": {...},
             "to": [agent ids], "re": "<id of the message answered>"},
     "sig": hex(keyed BLAKE2b-256 of canonical_json(env), key secret)}

``to`` (commands) names the agents a command is for, ``re`` (replies) the message a
reply answers: a command captured on the wire is refused by every agent it did not name
(e.g. one that joined later), and a reply is accepted only as the answer to its request.
The Zenoh transport itself is authenticated with a password derived from the same secret
(:func:`transport_password`), so a process without the secret cannot even connect.

ROS names never appear in key expressions (they are not valid keys: leading ``/``,
``//``, ``*``...); they travel only inside payloads.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import socket
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Container, Iterable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

try:
    import orjson
except ImportError:  # an interpreter without it gets no agent (the bootstrap says why)
    orjson = None  # type: ignore[assignment]

# 2: commands name their recipients (``to``), replies the message they answer (``re``).
# 3: signatures are keyed BLAKE2b-256 instead of HMAC-SHA256.
PROTOCOL_VERSION = 3

# Environment handed to a child: the agent does nothing unless ENV_SESSION and
# ENV_ENDPOINT are both set.
ENV_ENDPOINT = "FAULTPLANE_ENDPOINT"
ENV_SESSION = "FAULTPLANE_SESSION"
ENV_SECRET = "FAULTPLANE_SECRET"
ENV_SECRET_FILE = "FAULTPLANE_SECRET_FILE"
ENV_DISABLE = "FAULTPLANE_DISABLE"
ENV_LOG_LEVEL = "FAULTPLANE_LOG_LEVEL"
# A JSON file with Zenoh's transport.link.tls settings for the agent's connection.
ENV_TLS_CONFIG = "FAULTPLANE_TLS_CONFIG"
# Comma-separated extra executable names the agent stays out of.
ENV_DENY = "FAULTPLANE_DENY"
# Seconds a new process's first publishes and takes may wait for the active faults.
ENV_STARTUP_GATE = "FAULTPLANE_STARTUP_GATE_S"
# The host name an agent reports (default socket.gethostname()): what ``faultplane host
# --name`` gives the processes it starts, so that they and it name the same host.
ENV_HOST_NAME = "FAULTPLANE_HOST_NAME"
# The coordinator's local command socket (a Unix stream socket in its 0700 run
# directory): an agent on the same host takes its commands there once it has joined.
ENV_COMMAND_SOCKET = "FAULTPLANE_COMMAND_SOCKET"
# "0": no local command socket (the coordinator opens none, an agent connects to none).
ENV_LOCAL_COMMANDS = "FAULTPLANE_LOCAL_COMMANDS"
# "0": both ends of that socket read and write frames in Python, not in
# faultplane_agent._local_io (C; the same frames, see LOCAL_IO).
ENV_LOCAL_IO = "FAULTPLANE_LOCAL_IO"

# Commands older (or further in the future) than this are rejected as stale.
MAX_COMMAND_AGE_S = 30.0

KEY_ROOT = "faultplane"


class ProtocolError(ValueError):
    """A message that is malformed, unsigned, mis-signed, replayed, stale or foreign.

    ``msg_id`` is the refused message's id when its signature was valid (the message is
    genuine, e.g. stale or not addressed to us), so a refusal can name what it answers;
    None when nothing in the message can be trusted.
    """

    def __init__(self, reason: str, msg_id: str | None = None) -> None:
        super().__init__(reason)
        self.msg_id = msg_id


# --------------------------------------------------------------------------- keys


def key_prefix(session_id: str) -> str:
    return f"{KEY_ROOT}/{session_id}"


def coordinator_token_key(session_id: str) -> str:
    """Liveliness token of the coordinator; agents treat its loss as fail-safe."""
    return f"{key_prefix(session_id)}/alive/coordinator"


def agent_token_key(session_id: str, agent_id: str) -> str:
    """Liveliness token of one agent (``agent_id`` is ``<pid>-<nonce>``)."""
    return f"{key_prefix(session_id)}/alive/agent/{agent_id}"


def agent_tokens_selector(session_id: str) -> str:
    return f"{key_prefix(session_id)}/alive/agent/*"


def agent_command_key(session_id: str, agent_id: str = "*") -> str:
    """Queryable each agent serves for commands; ``*`` addresses all of them."""
    return f"{key_prefix(session_id)}/agent/{agent_id}/cmd"


def agent_state_key(session_id: str, agent_id: str = "*") -> str:
    """Queryable (full state on request) and publication (state on change) of an agent."""
    return f"{key_prefix(session_id)}/agent/{agent_id}/state"


def agent_event_key(session_id: str, agent_id: str = "*") -> str:
    """Publication of agent-side events (mutator errors, overflow warnings)."""
    return f"{key_prefix(session_id)}/agent/{agent_id}/event"


def agent_tap_key(session_id: str, agent_id: str = "*") -> str:
    """Publication of tapped messages (as published, before any fault; see tap.py)."""
    return f"{key_prefix(session_id)}/agent/{agent_id}/tap"


def fault_set_key(session_id: str) -> str:
    """Coordinator queryable: the active fault set, for agents that (re)connect."""
    return f"{key_prefix(session_id)}/coordinator/faults"


def status_key(session_id: str) -> str:
    """Coordinator queryable: a status snapshot, for ``faultplane status``."""
    return f"{key_prefix(session_id)}/coordinator/status"


def host_token_key(session_id: str, host: str = "*") -> str:
    """Liveliness token of a host agent (``faultplane host``), named by its host."""
    return f"{key_prefix(session_id)}/alive/host/{host}"


def host_command_key(session_id: str, host: str = "*") -> str:
    """Queryable of a host agent: process control on its host (spawn, signal, ...)."""
    return f"{key_prefix(session_id)}/host/{host}/cmd"


# A host name as a key chunk: what socket.gethostname() gives on common systems.
HOST_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789.-_")


def check_host_name(name: object) -> str:
    """``name`` if it can name a host agent (letters, digits, ``.``, ``-``, ``_``)."""
    if not isinstance(name, str) or not name or not set(name) <= HOST_NAME_CHARS \
            or len(name) > 253:
        raise ValueError(f"invalid host name {name!r}: letters, digits, '.', '-' and '_' "
                         f"only (1..253 characters)")
    return name


def agent_id_from_key(key: str) -> str:
    """The agent id inside any agent key (token, cmd, state, event)."""
    parts = key.split("/")
    if "agent" not in parts:
        raise ProtocolError(f"not an agent key: {key!r}")
    i = parts.index("agent")
    if i + 1 >= len(parts):
        raise ProtocolError(f"not an agent key: {key!r}")
    return parts[i + 1]


def new_agent_id(pid: int | None = None) -> str:
    return f"{os.getpid() if pid is None else pid}-{secrets.token_hex(4)}"


def new_session_id() -> str:
    return secrets.token_hex(8)


def new_secret() -> bytes:
    return secrets.token_bytes(32)


# The Zenoh transport's user/password authentication (transport.auth.usrpwd): every
# party that holds the run's secret derives the same password; nobody else can.
TRANSPORT_USER = "faultplane"


def transport_password(secret: bytes) -> str:
    """The run's Zenoh transport password: HMAC-SHA256(secret, "zenoh-auth"), hex."""
    return hmac.new(secret, b"zenoh-auth", hashlib.sha256).hexdigest()


def read_secret(environ: dict[str, str] | os._Environ[str] | None = None) -> bytes | None:
    """The session secret from ``FAULTPLANE_SECRET`` (hex) or ``FAULTPLANE_SECRET_FILE``."""
    env = os.environ if environ is None else environ
    value = env.get(ENV_SECRET)
    if value:
        return bytes.fromhex(value.strip())
    path = env.get(ENV_SECRET_FILE)
    if path:
        with open(path, encoding="ascii") as fh:
            return bytes.fromhex(fh.read().strip())
    return None


# --------------------------------------------------------------------------- envelope


def _canonical(obj: Any) -> bytes:
    # orjson: the same bytes on both sides (sorted keys, no spaces), ten times faster than
    # json.dumps (every agent command is verified and its ack signed). It writes NaN as
    # null, which no check takes for a number: parameters are checked before signing.
    return orjson.dumps(obj, option=orjson.OPT_SORT_KEYS)


def _mac_digest(secret: bytes, data: bytes) -> bytes:
    # Keyed BLAKE2b (RFC 7693: its keyed mode is a MAC; CPython's own C, no OpenSSL): an
    # agent verifies each command moments after waking up, when HMAC-SHA256 through
    # OpenSSL costs about 100 µs of cold CPU and this about 30 (docs/performance.md, 4.).
    # Its key is at most 64 bytes: a longer secret is hashed to one.
    key = secret if len(secret) <= 64 else hashlib.blake2b(secret).digest()
    return hashlib.blake2b(data, key=key, digest_size=32).digest()


def mac(secret: bytes, data: bytes) -> str:
    """The signature of ``data`` under ``secret`` (hex keyed BLAKE2b-256), as envelopes
    carry it in ``sig``."""
    return _mac_digest(secret, data).hex()


def _loads(payload: bytes | memoryview) -> Any:
    return orjson.loads(payload)


@dataclass(frozen=True)
class Envelope:
    """One verified message: who sent it for which session, when, and what."""

    sid: str
    id: str
    ts: float
    kind: str
    body: dict[str, Any]
    to: tuple[str, ...] | None = None  # a command's recipients (agent ids)
    re: str | None = None  # the id of the message a reply answers


class ReplayGuard:
    """Remembers recently seen message ids so a replayed message is refused.

    At most ``capacity`` ids are kept. Forgetting one raises a floor to its message's
    timestamp, and a message no newer than the floor is refused as well: a replay is
    never accepted, however many messages came in between (within the staleness window,
    only a message overtaken by ``capacity`` newer ones would be refused wrongly).
    """

    def __init__(self, capacity: int = 4096) -> None:
        self._seen: OrderedDict[str, float] = OrderedDict()  # id -> the message's ts
        self._capacity = capacity
        self._floor = float("-inf")
        self._lock = threading.Lock()

    def check_and_remember(self, msg_id: str, ts: float | None = None) -> bool:
        """True the first time ``msg_id`` (sent at ``ts``) is seen, False on a replay."""
        stamp = time.time() if ts is None else ts
        with self._lock:
            if msg_id in self._seen or stamp <= self._floor:
                return False
            self._seen[msg_id] = stamp
            while len(self._seen) > self._capacity:
                _, forgotten = self._seen.popitem(last=False)
                self._floor = max(self._floor, forgotten)
            return True


def new_message_id() -> str:
    return secrets.token_hex(8)


def sign(secret: bytes, session_id: str, kind: str, body: dict[str, Any],
         msg_id: str | None = None, ts: float | None = None, *,
         to: Iterable[str] | None = None, re: str | None = None) -> bytes:
    """Serialise and sign a message for ``session_id``.

    ``to``: the agent ids a command is for (agents refuse commands that do not name
    them); ``re``: the id of the message this one answers.
    """
    env: dict[str, Any] = {
        "v": PROTOCOL_VERSION,
        "sid": session_id,
        "id": msg_id or new_message_id(),
        "ts": time.time() if ts is None else ts,
        "kind": kind,
        "body": body,
    }
    if to is not None:
        env["to"] = sorted(to)
    if re is not None:
        env["re"] = re
    return _canonical({"env": env, "sig": mac(secret, _canonical(env))})


def verify(secret: bytes, session_id: str, payload: bytes, *,
           replay_guard: ReplayGuard | None = None,
           max_age_s: float | None = MAX_COMMAND_AGE_S,
           recipient: str | None = None,
           reply_to: Container[str] | None = None) -> Envelope:
    """Check a payload's signature, session, age, addressing and novelty; return it.

    ``recipient``: the message must name it in ``to`` (a command for this agent);
    ``reply_to``: the message must answer (``re``) one of these message ids.
    Raises ProtocolError naming the first check that failed; nothing in the payload is
    trusted (or unpickled by callers) before this returns.
    """
    try:
        outer = _loads(payload)
        env = outer["env"]
        sig = outer["sig"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ProtocolError(f"malformed message: {exc}") from None
    if not isinstance(env, dict) or not isinstance(sig, str):
        raise ProtocolError("malformed message: envelope or signature of wrong type")
    signed = hmac.compare_digest(mac(secret, _canonical(env)), sig)
    # Before "bad signature": a party of another faultplane version may sign differently,
    # and is told why. The refusal names the message only if its signature holds.
    if env.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(f"unsupported protocol version {env.get('v')!r}",
                            str(env.get("id", "")) if signed else None)
    if not signed:
        raise ProtocolError("bad signature")
    msg_id = str(env.get("id", ""))  # genuine from here on: refusals may name it
    if env.get("sid") != session_id:
        raise ProtocolError(f"message for another session {env.get('sid')!r}", msg_id)
    ts = float(env.get("ts", 0.0))
    if max_age_s is not None and abs(time.time() - ts) > max_age_s:
        raise ProtocolError(f"stale message (age {time.time() - ts:.1f} s)", msg_id)
    to = env.get("to")
    if to is not None and not (isinstance(to, list) and all(isinstance(a, str) for a in to)):
        raise ProtocolError("malformed message: recipients are not a list of ids", msg_id)
    if recipient is not None and recipient not in (to or ()):
        raise ProtocolError("not addressed to this agent", msg_id)
    re = env.get("re")
    if reply_to is not None and (not isinstance(re, str) or re not in reply_to):
        raise ProtocolError("reply to another request", msg_id)
    if replay_guard is not None and not replay_guard.check_and_remember(msg_id, ts):
        # Not named: the first copy was the one answered; a refusal bound to it would
        # let whoever replays a command fail the barrier its genuine copy belongs to.
        raise ProtocolError(f"replayed message {msg_id}")
    body = env.get("body")
    if not isinstance(body, dict):
        raise ProtocolError("malformed message: body is not an object", msg_id)
    return Envelope(sid=str(env["sid"]), id=msg_id, ts=ts, kind=str(env["kind"]), body=body,
                    to=tuple(to) if to is not None else None,
                    re=re if isinstance(re, str) else None)


# --------------------------------------------------------------------------- frames

# A binary message (a tapped ROS message: raw CDR that JSON would bloat), signed too:
# magic, 4-byte big-endian header length, canonical JSON header (with the session id),
# the data, then the keyed BLAKE2b-256 of everything before it (:func:`mac`'s, raw).
FRAME_MAGIC = b"FPF2"  # 2: keyed BLAKE2b-256 (1: HMAC-SHA256)


def sign_frame(secret: bytes, session_id: str, header: dict[str, Any], data: bytes) -> bytes:
    """Serialise and sign a binary frame for ``session_id``."""
    head = _canonical(dict(header, sid=session_id))
    body = b"".join((FRAME_MAGIC, len(head).to_bytes(4, "big"), head, data))
    return body + _mac_digest(secret, body)


def verify_frame(secret: bytes, session_id: str, payload: bytes) -> tuple[dict[str, Any], bytes]:
    """Check a frame's signature and session; return its header and data."""
    if len(payload) < 40 or payload[:4] != FRAME_MAGIC:
        raise ProtocolError("malformed frame")
    body, sig = payload[:-32], payload[-32:]
    if not hmac.compare_digest(_mac_digest(secret, body), sig):
        raise ProtocolError("bad frame signature")
    size = int.from_bytes(body[4:8], "big")
    try:
        header = _loads(body[8:8 + size])
    except ValueError as exc:
        raise ProtocolError(f"malformed frame header: {exc}") from None
    if not isinstance(header, dict) or header.get("sid") != session_id:
        raise ProtocolError("frame for another session")
    return header, body[8 + size:]


# --------------------------------------------------------------------------- local frames

# The local command socket's framing: a 4-byte big-endian length, then one JSON object
# (orjson). Nothing is signed there: the kernel authenticates the peer (SO_PEERCRED on
# the coordinator's side, the socket's owner and directory mode on the agent's).
LOCAL_FRAME_MAX = 64 * 1024 * 1024  # a command carrying a mutator can be large


_LOCAL_LENGTH = struct.Struct(">I")
# An ack's payload begins with its ``re`` (encode_local_ack), so the coordinator's socket
# thread can route it to the waiting command without decoding it (the waiter decodes).
_ACK_PREFIX = b'{"re":"'


# The local frames' codec. faultplane_agent._local_io (the socket's ends in C) is handed
# these and frames as the functions below do: a 4-byte big-endian length, the JSON
# payload; an ack's {"re", "ts", "body"} in that order (tests/test_local_io.py).
# (Without orjson, a Python missing the agent's dependencies, they are None: no agent
# runs there, and this module must still import to say so.)
local_loads: Callable[[bytes | memoryview], Any] = orjson.loads if orjson else None  # type: ignore[assignment]
local_dumps: Callable[[Any], bytes] = orjson.dumps if orjson else None  # type: ignore[assignment]


def _load_local_io() -> ModuleType | None:
    if os.environ.get(ENV_LOCAL_IO, "1").strip() == "0":
        return None
    try:
        from . import _local_io  # type: ignore[attr-defined]
    except ImportError:  # not built (no compiler): the Python code of the same steps
        return None
    # A build older than its source (an editable install not rebuilt): the Python path.
    return _local_io if all(hasattr(_local_io, n) for n in ("serve", "receive")) else None


LOCAL_IO: ModuleType | None = _load_local_io()
"""``faultplane_agent._local_io``: the local command socket's loops in C (the agent's
``serve``, the coordinator's ``receive``), since a command's cost on a small machine is
its code run cold (docs/performance.md); None where it is not built or
``FAULTPLANE_LOCAL_IO=0``, and the same steps run in Python."""


def encode_local_frame(message: dict[str, Any]) -> bytes:
    """One frame of the local command socket."""
    data = local_dumps(message)
    return _LOCAL_LENGTH.pack(len(data)) + data


def encode_local_ack(re: str, body: dict[str, Any]) -> bytes:
    """The frame of an ack answering command ``re``: its payload begins with ``re``
    (:func:`local_ack_reference` reads it back without decoding the rest)."""
    return encode_local_frame({"re": re, "ts": time.time(), "body": body})


def local_ack_reference(payload: memoryview | bytes) -> str | None:
    """The ``re`` an ack payload begins with, read without decoding it; None if it does
    not begin so (then decode it, :func:`decode_local_frame`). Only a routing hint: the
    decoded ack is checked again."""
    if bytes(payload[:7]) != _ACK_PREFIX:
        return None
    end = bytes(payload[7:71]).find(b'"')
    if end <= 0:
        return None
    try:
        return bytes(payload[7:7 + end]).decode("ascii")
    except UnicodeDecodeError:
        return None


def decode_local_frame(payload: memoryview | bytes) -> dict[str, Any]:
    """One local frame's message; ProtocolError if it is not a JSON object."""
    try:
        message = _loads(payload)
    except ValueError as exc:
        raise ProtocolError(f"malformed local frame: {exc}") from None
    if not isinstance(message, dict):
        raise ProtocolError("malformed local frame: not an object")
    return message


def _check_local_size(size: int) -> None:
    if size > LOCAL_FRAME_MAX:
        raise ProtocolError(f"local frame of {size} bytes (at most {LOCAL_FRAME_MAX})")


class LocalFrameReader:
    """Cuts a byte stream from the local command socket into its messages (a frame may
    arrive in pieces; a partial one waits for the rest)."""

    def __init__(self, *, in_c: bool | None = None) -> None:
        """``in_c``: whether :meth:`receive` reads in C (default: where
        :data:`LOCAL_IO` is built; True where it is not is a ValueError)."""
        if in_c and LOCAL_IO is None:
            raise ValueError("faultplane_agent._local_io is not in use in this process")
        self._local_io = LOCAL_IO if in_c is None or in_c else None
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[dict[str, Any]]:
        """The messages completed by ``data``; ProtocolError for a frame that is not one
        (too large, not a JSON object): the stream cannot be trusted after it."""
        return [decode_local_frame(raw) for raw in self.frames(data)]

    def frames(self, data: bytes) -> list[memoryview | bytes]:
        """The frames' payloads (not decoded) completed by ``data``; ProtocolError for a
        frame too large. :func:`decode_local_frame` decodes one."""
        if not self._buffer and len(data) >= 4:
            # The usual case, one whole frame per read: no copy into the buffer.
            size = _LOCAL_LENGTH.unpack_from(data)[0]
            if size == len(data) - 4:
                _check_local_size(size)
                return [memoryview(data)[4:]]
        self._buffer += data
        frames: list[memoryview | bytes] = []
        while len(self._buffer) >= 4:
            size = _LOCAL_LENGTH.unpack_from(self._buffer)[0]
            _check_local_size(size)
            if len(self._buffer) < 4 + size:
                break
            frames.append(bytes(self._buffer[4:4 + size]))
            del self._buffer[:4 + size]
        return frames

    def receive(self, sock: socket.socket) -> list[tuple[str | None, memoryview | bytes]] | None:
        """One read of the non-blocking ``sock``: each frame it completes, with the ``re``
        its payload begins with (:func:`local_ack_reference`: None for a hello, or an
        ack to decode first); [] if nothing was there; None at the connection's end.
        ProtocolError for a frame too large. In C where :data:`LOCAL_IO` is built."""
        fd = sock.fileno()
        if fd < 0:
            return None
        if self._local_io is not None:
            try:
                frames: list[tuple[str | None, memoryview | bytes]] | None = (
                    self._local_io.receive(fd, self._buffer, LOCAL_FRAME_MAX))
            except ValueError as exc:
                raise ProtocolError(str(exc)) from None
            return frames
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            return None
        if not data:
            return None
        return [(local_ack_reference(f), f) for f in self.frames(data)]

    @property
    def partial(self) -> bool:
        """Whether a frame was begun and not finished."""
        return bool(self._buffer)


# --------------------------------------------------------------------------- kinds

# coordinator -> agent (queries on agent_command_key)
CMD_INSTALL = "install"
CMD_REMOVE = "remove"
CMD_COUNTERS = "counters"  # read counters of installed faults
CMD_TAP = "tap"            # forward what is published, before the faults (mcap_capture)
CMD_START_SCHEDULE = "start_schedule"  # a fault's schedules count from this wall time
# coordinator -> host agent (queries on host_command_key; the reply is an ack)
CMD_SPAWN = "spawn"              # start a process on the host (the run's environment)
CMD_SIGNAL = "signal"            # a signal to a process of the host
CMD_PROCESS = "process"          # a process's state (alive, status, create time, exit)
CMD_STOP_CHILDREN = "stop_children"  # end what this run started on the host
CMD_CLOCK = "clock"              # the host's time.time(), for the clock offset
CMD_FIND_NODE = "find_node"      # the host's processes whose command line names a node
# agent -> coordinator
MSG_ACK = "ack"
MSG_STATE = "state"
MSG_EVENT = "event"
MSG_FAULT_SET = "fault_set"
QUERY_FAULT_SET = "get_fault_set"
QUERY_STATUS = "get_status"
MSG_STATUS = "status"


# Parameters the coordinator adds for the agents (drop's per-block salt, whether the seed
# was chosen by the user): not part of what the user asked for, so not shown to them.
# ``schedule_origin``: the wall time a fault's schedules count from (schedules.py).
INTERNAL_PARAMS = frozenset({"salt", "seed_given", "schedule_origin"})


@dataclass
class FaultSpec:
    """A fault as it travels to the agents.

    ``placement`` is ``"publisher"`` (fault inside the publishing process) or
    ``"subscriber"`` (fault at every agent-equipped subscription, because some publisher
    of the topic has no agent). ``targets`` narrows the fault to some nodes (fully
    qualified names) or pids; empty means the whole graph.
    """

    fault_id: str
    kind: str
    topic: str
    params: dict[str, Any] = field(default_factory=dict)
    placement: str = "publisher"
    target_nodes: list[str] = field(default_factory=list)
    target_pids: list[int] = field(default_factory=list)
    generation: int = 0
    # Wall time (ns) the fault's entry barrier began; 0 once the fault moved. A late
    # joiner's subscriptions fault what was published since (queued during its startup).
    entered_ns: int = 0

    def to_wire(self) -> dict[str, Any]:
        # By hand: dataclasses.asdict deep-copies, the costliest step of an agent's ack.
        # The parameters are JSON values nobody mutates: a shallow copy is enough.
        return {"fault_id": self.fault_id, "kind": self.kind, "topic": self.topic,
                "params": dict(self.params), "placement": self.placement,
                "target_nodes": list(self.target_nodes),
                "target_pids": list(self.target_pids), "generation": self.generation,
                "entered_ns": self.entered_ns}

    def public_params(self) -> dict[str, Any]:
        """The parameters as the user sees them (the seed included), internal ones left out."""
        return {k: v for k, v in self.params.items() if k not in INTERNAL_PARAMS}

    @classmethod
    def from_wire(cls, data: dict[str, Any]) -> FaultSpec:
        return cls(
            fault_id=str(data["fault_id"]),
            kind=str(data["kind"]),
            topic=str(data["topic"]),
            params=dict(data.get("params", {})),
            placement=str(data.get("placement", "publisher")),
            target_nodes=[str(n) for n in data.get("target_nodes", [])],
            target_pids=[int(p) for p in data.get("target_pids", [])],
            generation=int(data.get("generation", 0)),
            entered_ns=int(data.get("entered_ns", 0)),
        )
