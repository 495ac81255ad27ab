"""Nobody but the run's coordinator drives its agents; see docs/security.md."""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import os
import pickle
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from faultplane import ChildProcess, Coordinator, corrupt_topic, drop_messages
from faultplane_agent import protocol
from faultplane_agent.zenoh_link import peer_config
from tests.helpers import PYTHON, make_test_certs, node_script, serving, wait_until
from tests.system.test_reliability import (
    Stranger,
    Stream,
    agent_of,
    assert_nothing_installed,
    marker,
    start_streams,
    stranger,
)

pytestmark = [pytest.mark.system, pytest.mark.adversarial]

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)


class _Touch:
    """Unpickling this creates ``path``: proof that somebody unpickled it."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> tuple[Any, tuple[str, str]]:
        return (open, (self.path, "w"))


def pickle_bomb(path: Path) -> str:
    """A mutator blob (as corrupt_topic ships them) whose unpickling touches ``path``."""
    return base64.b64encode(pickle.dumps(_Touch(path))).decode("ascii")


def _sign_raw(secret: bytes, env: dict[str, Any]) -> bytes:
    """Sign an arbitrary envelope (e.g. one with another protocol version)."""
    canonical = json.dumps(env, sort_keys=True, separators=(",", ":")).encode()
    sig = protocol.mac(secret, canonical)
    return json.dumps({"env": env, "sig": sig}).encode()


def _rejections(acks: list[dict[str, Any]]) -> set[str]:
    assert acks, "no agent answered: the stranger's command did not reach them"
    assert not [a for a in acks if a["reply_ok"] or a.get("ok")], acks
    return {str(a.get("error", "")) for a in acks}


def test_stranger_commands_are_rejected_logged_and_never_executed(
        faultplane: Coordinator, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    s = Stream(faultplane, tmp_path, "sec")
    start_streams(faultplane, s)
    sid, secret = faultplane.session_id, faultplane._secret
    agents = faultplane.control.agent_ids()
    bomb_file = tmp_path / "unpickled"
    bomb = pickle_bomb(bomb_file)
    fault = protocol.FaultSpec(fault_id="x", kind="corrupt", topic=s.topic).to_wire()
    body = {"fault": fault, "mutator": bomb}
    now = time.time()
    signed = protocol.sign(secret, sid, protocol.CMD_INSTALL, body)
    tampered = signed.replace(b'"fault_id":"x"', b'"fault_id":"y"')
    assert tampered != signed
    # The previous protocol version: no recipients.
    v1 = {"v": 1, "sid": sid, "id": "v1", "ts": now, "kind": protocol.CMD_INSTALL, "body": body}
    cases: list[tuple[str, bytes, str]] = [
        ("empty", b"", "malformed"),
        ("not-json", b"\x80garbage", "malformed"),
        ("unsigned", json.dumps({"env": json.loads(signed)["env"]}).encode(), "malformed"),
        ("empty-signature", json.dumps({"env": json.loads(signed)["env"], "sig": ""}).encode(),
         "bad signature"),
        ("mis-signed", protocol.sign(b"\x00" * 32, sid, protocol.CMD_INSTALL, body),
         "bad signature"),
        ("tampered", tampered, "bad signature"),
        ("stale", protocol.sign(secret, sid, protocol.CMD_INSTALL, body, ts=now - 3600),
         "stale"),
        ("from-the-future", protocol.sign(secret, sid, protocol.CMD_INSTALL, body,
                                          ts=now + 3600), "stale"),
        ("foreign-session", protocol.sign(secret, "0123456789abcdef", protocol.CMD_INSTALL,
                                          body), "another session"),
        ("other-version", _sign_raw(secret, v1), "unsupported protocol version"),
        ("unaddressed", signed, "not addressed to this agent"),
        ("addressed-to-another", protocol.sign(secret, sid, protocol.CMD_INSTALL, body,
                                               to=["1-00000000"]),
         "not addressed to this agent"),
    ]
    caplog.set_level(logging.WARNING, logger="faultplane.agent.session")
    with stranger(faultplane.endpoint, secret) as client:
        client.wait_for_agents(sid, len(agents))
        for name, payload, reason in cases:
            errors = _rejections(client.command(sid, payload))
            assert all(reason in e for e in errors), (name, errors)
        # Replay: a valid command (here a harmless one) works once, never twice.
        noop = protocol.sign(secret, sid, protocol.CMD_COUNTERS, {}, to=agents)
        assert {a["agent"] for a in client.command(sid, noop) if a["reply_ok"]} == agents
        errors = _rejections(client.command(sid, noop))
        assert all("replayed" in e for e in errors), errors
        assert not bomb_file.exists(), "an agent unpickled a mutator it should have refused"
        assert_nothing_installed(faultplane)
        # Positive control: the same blob, signed with the run's secret, is unpickled.
        talker = next(a.agent_id for a in faultplane.agents() if a.pid == s.talker.pid)
        acks = client.command(sid, protocol.sign(secret, sid, protocol.CMD_INSTALL, body,
                                                 to=[talker]), agent=talker)
        assert [a.get("ok") for a in acks] == [False], acks  # unpickled, then refused
        assert bomb_file.exists(), "the detector does not work: nothing was unpickled"
    assert_nothing_installed(faultplane)
    # Each rejection was logged, and not executed, by every agent.
    reasons = [reason for _, _, reason in cases] + ["replayed"]
    in_process = [r.getMessage() for r in caplog.records
                  if "rejected a command" in r.getMessage()]
    for reason in reasons:
        assert any(reason in m for m in in_process), f"in-process agent did not log {reason}"
    for child in [s.talker, *s.listeners]:
        logged = [line for line in child.log_tail(400).splitlines()
                  if "faultplane agent rejected a command" in line]
        for reason in reasons:
            assert any(reason in line for line in logged), f"{child.name} did not log {reason}"
    s.assert_intact_after(time.time_ns())


@contextlib.contextmanager
def _answering_fault_set_queries_first(coord: Coordinator, payloads: list[bytes],
                                       joining: list[ChildProcess]) -> Iterator[None]:
    """A party with transport access answers every fault-set query with ``payloads``.

    The coordinator's own answer goes out only once the joining agent (``joining[0]``,
    spawned inside) has refused them all (within its 2 s fetch timeout), so they are
    surely looked at before the genuine one.
    """
    import zenoh

    sid = coord.session_id
    answered = threading.Event()
    real_provider = coord.fault_set.snapshot

    def after_the_stranger() -> tuple[list[dict[str, Any]], dict[str, str]]:
        deadline = time.monotonic() + 1.5
        while _fault_set_rejections(joining) < len(payloads) and time.monotonic() < deadline:
            time.sleep(0.01)
        return real_provider()

    coord.control.set_fault_set_provider(after_the_stranger)
    try:
        with stranger(coord.endpoint, coord._secret) as client:
            queryable = client.session.declare_queryable(protocol.fault_set_key(sid),
                                                         zenoh.handlers.FifoChannel(16))

            def answer(query: Any) -> None:
                for payload in payloads:
                    query.reply(protocol.fault_set_key(sid), payload)
                answered.set()

            try:
                with serving(queryable, answer):
                    yield
                    assert answered.is_set(), "the stranger's queryable never got the query"
                    wait_until(lambda: _fault_set_rejections(joining) >= len(payloads), 20,
                               f"the joining agent's {len(payloads)} rejections of the "
                               f"stranger's fault sets")
            finally:
                queryable.undeclare()
    finally:
        coord.control.set_fault_set_provider(real_provider)


def _fault_set_rejections(joining: list[ChildProcess]) -> int:
    return joining[0].log_tail(50).count("rejected a fault set") if joining else 0


def test_a_forged_fault_set_is_refused_before_anything_is_unpickled(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """A stranger answers the fault-set query of a joining agent first; it is ignored."""
    s = Stream(faultplane, tmp_path, "forged")
    start_streams(faultplane, s)
    sid = faultplane.session_id
    bomb_file = tmp_path / "unpickled"
    forged_fault = protocol.FaultSpec(fault_id="forged", kind="drop", topic=s.topic,
                                      params={"rate": 1.0, "seed": 1}).to_wire()
    forged = {"faults": [forged_fault], "mutators": {"forged": pickle_bomb(bomb_file)}}
    payloads = [
        json.dumps({"env": {"v": protocol.PROTOCOL_VERSION, "sid": sid, "id": "f1",
                            "ts": time.time(), "kind": protocol.MSG_FAULT_SET,
                            "body": forged}}).encode(),
        protocol.sign(b"\x01" * 32, sid, protocol.MSG_FAULT_SET, forged),
    ]
    joining: list[ChildProcess] = []
    with _answering_fault_set_queries_first(faultplane, payloads, joining):
        joining.append(faultplane.spawn([PYTHON, node_script("talker.py"), "--topic",
                                         s.topic, "--name", "forged_late"]))
        faultplane.wait_for(["/forged_late"], 60)
    assert not bomb_file.exists(), "a forged mutator was unpickled"
    assert_nothing_installed(faultplane)


def test_a_joining_agent_refuses_a_genuine_fault_set_captured_earlier(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """The coordinator's real answer to another agent's request, replayed, is refused.

    A party that reads the wire (plain TCP, or transport access) keeps a genuine fault
    set sent while a drop was open, and answers a later agent's fetch with it after the
    block ended: that agent takes its faults only from the answer to its own request.
    (Before, it installed the ended drop: its talker's stream went to nothing.)
    """
    s = Stream(faultplane, tmp_path, "replayed_set")
    start_streams(faultplane, s)
    sid, secret = faultplane.session_id, faultplane._secret
    talker = next(a.agent_id for a in faultplane.agents() if a.pid == s.talker.pid)
    with drop_messages(s.topic, 1.0) as handle, stranger(faultplane.endpoint, secret) as tap:
        # What an agent's fetch and the coordinator's answer look like on the wire.
        request = protocol.sign(secret, sid, protocol.QUERY_FAULT_SET, {"agent": talker})
        answers = [raw for ok, raw in tap.get(protocol.fault_set_key(sid), request) if ok]
    assert answers, "the coordinator did not answer the fault-set request"
    captured = answers[0]
    assert handle.fault_id in {f["fault_id"] for f in protocol.verify(
        secret, sid, captured, max_age_s=None).body["faults"]}
    joining: list[ChildProcess] = []
    with _answering_fault_set_queries_first(faultplane, [captured], joining):
        joining.append(faultplane.spawn(
            [PYTHON, node_script("talker.py"), "--stamp", "--prefix", "late", "--rate", "100",
             "--topic", s.topic, "--name", "replayed_set_late"]))
        faultplane.wait_for(["/replayed_set_late"], 60)
    logged = joining[0].log_tail(50)
    assert "rejected a fault set: not addressed to this agent" in logged, logged
    assert_nothing_installed(faultplane)
    _assert_flowing(s, "late", time.time_ns())


def _assert_flowing(s: Stream, prefix: str, t_ns: int, count: int = 20) -> None:
    """``count`` consecutive messages of talker ``prefix`` published after ``t_ns`` arrive."""
    def enough() -> list[Any]:
        got = [m for m in s.tails[0].after(t_ns) if m.prefix == prefix]
        return got if len(got) >= count else []
    got = wait_until(enough, 30, f"{count} messages of talker {prefix!r} on {s.topic}")
    seqs = [m.seq for m in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"{prefix}: gaps in {seqs}"


@pytest.fixture
def commands_over_zenoh(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every command signed on Zenoh (no local command socket, for the coordinators and
    agents started from now on): what the tests that capture commands on the wire need."""
    monkeypatch.setenv(protocol.ENV_LOCAL_COMMANDS, "0")


def test_two_concurrent_runs_cannot_drive_each_other(commands_over_zenoh: None,
                                                     tmp_path: Path) -> None:
    """Run two's real commands, and commands for run one signed with run two's secret."""
    import zenoh

    with Coordinator(in_process_agent=False) as one, Coordinator(in_process_agent=False) as two:
        s1 = Stream(one, tmp_path, "iso_one")
        s2 = Stream(two, tmp_path, "iso_two")
        start_streams(one, s1)
        start_streams(two, s2)
        one_agents = one.control.agent_ids()
        captured: list[bytes] = []
        # Run two's credentials do not even open a transport to run one.
        with pytest.raises(zenoh.ZError):
            Stranger(one.endpoint, two._secret)
        # Past that layer (a party with run one's transport credentials), the signatures.
        with stranger(two.endpoint, two._secret) as tap, \
                stranger(one.endpoint, one._secret) as attacker:
            # A client on run two's network sees what run two's coordinator sends.
            queryable = tap.session.declare_queryable(
                protocol.agent_command_key(two.session_id, "*"), zenoh.handlers.FifoChannel(64))
            tap.wait_for_agents(two.session_id, len(two.control.agent_ids()))
            with corrupt_topic(s2.topic, marker("two"), coordinator=two) as handle:
                s2.wait_after(time.time_ns(), 3, "run two's own corruption",
                              accept=lambda m: m.marks == ("two",))
                assert {a["pid"] for a in handle.agents} <= {c.pid for c in two.children()}

            def drain() -> list[bytes]:
                while (query := queryable.try_recv()) is not None:
                    if query.payload is not None:
                        captured.append(query.payload.to_bytes())
                    query.drop()
                return [p for p in captured if b'"install"' in p]
            installs = wait_until(drain, 10, "run two's install command, captured")
            queryable.undeclare()
            install = installs[0]
            # The mutator travels inside the HMAC: change one byte of it and it fails.
            envelope = json.loads(install)
            blob = envelope["env"]["body"]["mutator"]
            assert blob and protocol.verify(two._secret, two.session_id, install,
                                            max_age_s=None).body["mutator"] == blob
            flipped = blob[:10] + ("A" if blob[10] != "A" else "B") + blob[11:]
            envelope["env"]["body"]["mutator"] = flipped
            with pytest.raises(protocol.ProtocolError, match="bad signature"):
                protocol.verify(two._secret, two.session_id, json.dumps(envelope).encode())
            # Run two's real command, delivered to run one's agents, and a command for
            # run one's (guessed) session id signed with run two's secret.
            attacker.wait_for_agents(one.session_id, len(one_agents))
            guessed = protocol.sign(two._secret, one.session_id, protocol.CMD_INSTALL,
                                    json.loads(install)["env"]["body"])
            for payload in (install, guessed):
                acks = attacker.command(one.session_id, payload)
                assert {a["agent"] for a in acks} == one_agents
                assert all(not a["reply_ok"] and "bad signature" in a["error"] for a in acks)
        # And run two's coordinator itself never reaches run one's agents.
        assert not one_agents & two.control.agent_ids()
        result = two.control.command(protocol.CMD_COUNTERS, {}, set(), 1.0)
        assert not set(result.acks) & one_agents
        assert_nothing_installed(one)
        s1.assert_intact_after(time.time_ns())


def test_secret_is_private_to_the_run(tmp_path: Path) -> None:
    """0600 even over a planted file or symlink; children get a path, never the value."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    planted = run_dir / "secret"
    planted.write_text("planted")
    planted.chmod(0o644)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.write_text("")
    with Coordinator(run_dir=run_dir, in_process_agent=False) as coord:
        mode = stat.S_IMODE(os.stat(coord.secret_file).st_mode)
        assert mode == 0o600, f"the secret file has mode {mode:o}"
        assert coord.secret_file.read_text() == coord._secret.hex()
        env = coord.env()
        assert env[protocol.ENV_SECRET_FILE] == str(coord.secret_file)
        assert protocol.ENV_SECRET not in env
        child = coord.spawn([PYTHON, node_script("talker.py"), "--name", "sec_env"])
        coord.wait_for(["/sec_env"], 60)
        environ = Path(f"/proc/{child.pid}/environ").read_bytes().split(b"\0")
        assert not [e for e in environ if e.startswith(protocol.ENV_SECRET.encode() + b"=")]
        assert coord._secret.hex().encode() not in b"\0".join(environ)
    # A symlink planted where the secret goes is replaced, not written through.
    run_dir2 = tmp_path / "run2"
    run_dir2.mkdir()
    (run_dir2 / "secret").symlink_to(elsewhere)
    with Coordinator(run_dir=run_dir2, in_process_agent=False) as coord:
        assert not coord.secret_file.is_symlink()
        assert stat.S_IMODE(os.stat(coord.secret_file).st_mode) == 0o600
    assert elsewhere.read_text() == "", "the secret was written through a planted symlink"


def test_replay_guard_refuses_a_replay_however_many_messages_came_between() -> None:
    secret, sid = b"s" * 32, "sid"
    guard = protocol.ReplayGuard(capacity=64)
    first = protocol.sign(secret, sid, protocol.CMD_INSTALL, {})
    protocol.verify(secret, sid, first, replay_guard=guard)
    for _ in range(200):  # more than the guard remembers, within the staleness window
        protocol.verify(secret, sid, protocol.sign(secret, sid, protocol.CMD_COUNTERS, {}),
                        replay_guard=guard)
    with pytest.raises(protocol.ProtocolError, match="replayed"):
        protocol.verify(secret, sid, first, replay_guard=guard)
    # New messages are still accepted.
    protocol.verify(secret, sid, protocol.sign(secret, sid, protocol.CMD_COUNTERS, {}),
                    replay_guard=guard)


def test_the_coordinator_listens_on_loopback_only_by_default() -> None:
    import psutil

    with Coordinator(in_process_agent=False) as coord:
        assert coord.endpoint.startswith("tcp/127.0.0.1:"), coord.endpoint
        port = int(coord.endpoint.rsplit(":", 1)[1])
        listening = [c for c in psutil.Process().net_connections("inet")
                     if c.status == psutil.CONN_LISTEN and c.laddr.port == port]
        assert listening and all(c.laddr.ip == "127.0.0.1" for c in listening), listening
        others = [a.address for addrs in psutil.net_if_addrs().values() for a in addrs
                  if a.family == socket.AF_INET and not a.address.startswith("127.")]
        for address in others:  # not reachable through the machine's other interfaces
            with pytest.raises(OSError), socket.create_connection((address, port), 1):
                pass


# ---------------------------------------------------------------------- TLS


def _make_certs(directory: Path) -> dict[str, Path]:
    return make_test_certs(directory)


def _tls_config(endpoint: str, tls: dict[str, Any], *, listen: bool) -> Any:
    """faultplane's own peer configuration, plus ``transport.link.tls`` settings."""
    conf = peer_config(listen=[endpoint]) if listen else peer_config(connect=[endpoint])
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def test_mutual_tls_between_peers_with_faultplanes_config(tmp_path: Path) -> None:
    """The Python binding does TLS and mTLS with faultplane's peer configuration."""
    import zenoh

    certs = _make_certs(tmp_path)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint = f"tls/127.0.0.1:{port}"
    server = zenoh.open(_tls_config(endpoint, {
        "root_ca_certificate": str(certs["ca"]),
        "listen_certificate": str(certs["server"]),
        "listen_private_key": str(certs["server_key"]),
        "enable_mtls": True}, listen=True))
    secret, sid = os.urandom(32), "tls-session"
    queryable = server.declare_queryable("faultplane/tls/ping", zenoh.handlers.FifoChannel(8))

    def echo(query: Any) -> None:
        env = protocol.verify(secret, sid, query.payload.to_bytes())
        query.reply("faultplane/tls/ping",
                    protocol.sign(secret, sid, protocol.MSG_ACK, {"echo": env.id}))

    def ping(tls: dict[str, Any], attempts_s: float) -> str | None:
        client = zenoh.open(_tls_config(endpoint, tls, listen=False))
        try:
            deadline = time.monotonic() + attempts_s
            while time.monotonic() < deadline:
                request = protocol.sign(secret, sid, protocol.CMD_COUNTERS, {})
                for reply in client.get("faultplane/tls/ping", zenoh.handlers.FifoChannel(4),
                                        payload=request, timeout=0.5):
                    if reply.ok is not None:
                        env = protocol.verify(secret, sid, reply.ok.payload.to_bytes())
                        return str(env.body["echo"])
                time.sleep(0.1)  # the TLS link is still being set up (or refused)
            return None
        finally:
            client.close()  # type: ignore[no-untyped-call]

    def trusted(cert: Path, key: Path) -> dict[str, Any]:
        return {"root_ca_certificate": str(certs["ca"]), "connect_certificate": str(cert),
                "connect_private_key": str(key), "enable_mtls": True}

    try:
        with serving(queryable, echo):
            assert ping(trusted(certs["client"], certs["client_key"]), 15), \
                "a client with a certificate of the run's CA could not talk over TLS"
            # Refused: no client certificate, a certificate of another CA, a server of
            # another CA (the client trusts only the rogue CA).
            assert ping({"root_ca_certificate": str(certs["ca"])}, 1.5) is None
            assert ping(trusted(certs["rogue"], certs["rogue_key"]), 1.5) is None
            assert ping({"root_ca_certificate": str(certs["rogue_ca"]),
                         "connect_certificate": str(certs["rogue"]),
                         "connect_private_key": str(certs["rogue_key"]),
                         "enable_mtls": True}, 1.5) is None
    finally:
        queryable.undeclare()
        server.close()  # type: ignore[no-untyped-call]


def test_a_whole_run_over_mutual_tls(tmp_path: Path) -> None:
    """Coordinator, child agents and `faultplane status` all talk over mTLS."""
    from faultplane import drop_messages
    from tests.helpers import received
    certs = _make_certs(tmp_path)
    listen_tls = {"root_ca_certificate": str(certs["ca"]),
                  "listen_certificate": str(certs["server"]),
                  "listen_private_key": str(certs["server_key"]), "enable_mtls": True}
    agent_tls = {"root_ca_certificate": str(certs["ca"]),
                 "connect_certificate": str(certs["client"]),
                 "connect_private_key": str(certs["client_key"]), "enable_mtls": True}
    out = tmp_path / "tls_listener.txt"
    with Coordinator(tls=listen_tls, agent_tls=agent_tls, run_dir=tmp_path / "run") as coord:
        assert coord.endpoint.startswith("tls/127.0.0.1:")
        talker = coord.spawn([PYTHON, node_script("talker.py"), "--rate", "100",
                              "--name", "tls_talker"])
        coord.spawn([PYTHON, node_script("listener.py"), "--out", str(out),
                     "--name", "tls_listener"])
        agents = coord.wait_for(["/tls_talker", "/tls_listener"], timeout=60)
        assert any(a.pid == talker.pid for a in agents)
        with drop_messages("/chatter", 1.0) as dropped:
            wait_until(lambda: dropped.read_counters().dropped >= 20, 30, "20 drops over TLS")
        status = subprocess.run([PYTHON, "-m", "faultplane.cli", "status", "--json",
                                 "--session-file", str(coord.run_dir / "session.json")],
                                capture_output=True, text=True, timeout=60)
        assert status.returncode == 0, status.stderr
        assert any("/tls_talker" in a["nodes"] for a in json.loads(status.stdout)["agents"])
        wait_until(lambda: len(received(out)) > 0, 30, "messages after the drop")


# ---------------------------------------------------------------------- transport


class _Eavesdropper:
    """Liveliness, publications and commands of run ``sid``, as a party on the wire sees
    them (drained by a thread of its own, queries dropped unanswered at once)."""

    def __init__(self, session: Any, sid: str) -> None:
        import zenoh

        fifo = zenoh.handlers.FifoChannel
        self.session = session
        self.seen: dict[str, list[Any]] = {"tokens": [], "publications": [], "commands": []}
        self._receivers = {
            "tokens": session.liveliness().declare_subscriber(f"faultplane/{sid}/**",
                                                              fifo(256), history=True),
            "publications": session.declare_subscriber(f"faultplane/{sid}/**", fifo(4096)),
            "commands": session.declare_queryable(protocol.agent_command_key(sid, "*"),
                                                  fifo(256)),
        }
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.wait(0.005):
            for name, receiver in self._receivers.items():
                while (item := receiver.try_recv()) is not None:
                    self.seen[name].append(item)
                    drop = getattr(item, "drop", None)
                    if drop is not None:
                        drop()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for receiver in self._receivers.values():
            receiver.undeclare()
        self.session.close()


def test_a_process_without_the_runs_secret_cannot_open_a_session(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """No credentials, or another run's: no session, no liveliness, no state, no commands.

    Before, a Zenoh client with no credentials at all opened a session on the loopback
    endpoint, read the agents' ids from liveliness and their state (argv included), and
    received every signed command through a queryable on ``agent/*/cmd``.
    """
    import zenoh

    from faultplane_agent.zenoh_link import connect_auth

    s = Stream(faultplane, tmp_path, "auth")
    start_streams(faultplane, s)
    sid = faultplane.session_id

    def client(auth: dict[str, str] | None) -> Any:
        conf: dict[str, Any] = {"mode": "client",
                                "connect": {"endpoints": [faultplane.endpoint]},
                                "scouting": {"multicast": {"enabled": False}}}
        if auth is not None:
            conf["transport"] = {"auth": {"usrpwd": auth}}
        return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))

    # A client's open needs the transport: refused with no, wrong or another run's
    # credentials.
    for auth in (None, {"user": protocol.TRANSPORT_USER, "password": "guess"},
                 connect_auth(os.urandom(32))):
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            client(auth).close()
    # A peer's open returns at once (it keeps retrying): it never gets a transport and
    # sees nothing, while a client with the run's credentials, opened after it, sees
    # everything.
    outsiders = [_Eavesdropper(zenoh.open(peer_config(connect=[faultplane.endpoint])), sid),
                 _Eavesdropper(zenoh.open(peer_config(connect=[faultplane.endpoint],
                                                      auth=connect_auth(os.urandom(32)))),
                               sid)]
    opened = time.monotonic()
    insider = _Eavesdropper(client(connect_auth(faultplane._secret)), sid)
    try:
        wait_until(lambda: insider.seen["tokens"], 10, "the insider's view of the tokens")
        with drop_messages(s.topic, 1.0):  # commands
            pass
        # A state publication: an agent that joins publishes its state (a command's ack
        # carries what changed, so the drop block above published none).
        faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "auth_late",
                          "--ros-args", "-r", "__node:=auth_late"])
        # By then the outsiders have had 3 s of connect retries (0.1-0.5 s apart).
        wait_until(lambda: all(insider.seen.values()) and time.monotonic() - opened > 3.0,
                   20, "the insider's tokens, publications and commands")
        assert [ok for ok, _ in _get(insider.session, protocol.agent_state_key(sid, "*"))
                if ok], "the authenticated party does not reach the agents' states"
        for outsider in outsiders:
            assert not outsider.session.info.peers_zid(), "an outsider has a transport"
            assert not outsider.session.info.routers_zid(), "an outsider has a transport"
            assert not any(outsider.seen.values()), \
                f"an outsider saw { {k: len(v) for k, v in outsider.seen.items()} }"
            assert not _get(outsider.session, protocol.agent_state_key(sid, "*"))
            assert not _get(outsider.session, protocol.status_key(sid))
    finally:
        for party in [*outsiders, insider]:
            party.close()
    assert_nothing_installed(faultplane)


def _get(session: Any, key: str, payload: bytes | None = None) -> list[tuple[bool, bytes]]:
    import zenoh

    out = []
    for reply in session.get(key, zenoh.handlers.FifoChannel(64), payload=payload,
                             target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE, timeout=1.0):
        sample = reply.ok if reply.ok is not None else reply.err
        if sample is not None:
            out.append((reply.ok is not None, sample.payload.to_bytes()))
    return out


def test_a_captured_install_replayed_into_an_agent_that_joined_later_is_refused(
        commands_over_zenoh: None, faultplane: Coordinator, tmp_path: Path) -> None:
    """Second layer: a party with transport access captures an install and replays it.

    Every command names its recipients: the agents that got it refuse the replay as
    replayed, one that joined after the block refuses it as not addressed to it. (Before,
    the later agent installed the ended fault: ``installed_faults()`` listed it while
    ``active_faults()`` was empty, and the new talker's stream went from 100 messages a
    second to none until the coordinator stopped.)
    """
    import zenoh

    s = Stream(faultplane, tmp_path, "capture")
    start_streams(faultplane, s)
    sid, secret = faultplane.session_id, faultplane._secret
    captured: list[bytes] = []
    with stranger(faultplane.endpoint, secret) as attacker:
        queryable = attacker.session.declare_queryable(protocol.agent_command_key(sid, "*"),
                                                       zenoh.handlers.FifoChannel(256))
        attacker.wait_for_agents(sid, len(faultplane.control.agent_ids()))
        stop = threading.Event()

        def capture() -> None:  # answers nothing: the barrier does not wait for it
            while not stop.is_set():
                query = queryable.try_recv()
                if query is None:
                    stop.wait(0.005)
                    continue
                if query.payload is not None:
                    captured.append(query.payload.to_bytes())
                query.drop()

        thread = threading.Thread(target=capture, daemon=True)
        thread.start()
        try:
            with drop_messages(s.topic, 1.0) as handle:
                pass
            installs = wait_until(lambda: [p for p in captured if b'"install"' in p], 10,
                                  "the block's install command, captured")
        finally:
            stop.set()
            thread.join(5)
            queryable.undeclare()
        before = faultplane.control.agent_ids()
        late = faultplane.spawn([PYTHON, node_script("talker.py"), "--stamp", "--prefix",
                                 "late", "--rate", "100", "--topic", s.topic, "--name",
                                 "capture_late"])
        faultplane.wait_for(["/capture_late"], 60)
        late_agent = next(a.agent_id for a in faultplane.agents() if a.pid == late.pid)
        _assert_flowing(s, "late", time.time_ns())
        replayed_ns = time.time_ns()
        acks = {a["agent"]: a for a in attacker.command(sid, installs[0])}
        assert set(acks) == before | {late_agent}, acks
        assert not [a for a in acks.values() if a["reply_ok"] or a.get("ok")], acks
        for agent, ack in acks.items():
            reason = "not addressed to this agent" if agent == late_agent else "replayed"
            assert reason in ack["error"], (agent, ack)
    assert handle.fault_id not in {f.fault_id for f in faultplane.active_faults()}
    assert_nothing_installed(faultplane)
    _assert_flowing(s, "late", replayed_ns)
    assert "rejected a command: not addressed to this agent" in late.log_tail(50)


@pytest.mark.parametrize("local_commands", ["0", "1"], ids=["zenoh", "local"])
def test_an_agent_joining_as_a_block_opens_gets_the_fault_its_install_did_not_name(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, local_commands: str) -> None:
    """The race the recipients list opens, closed: the install names only known agents.

    The joining agent's token is held back at the coordinator while its fault-set request
    is in and a block enters: the install does not name it (over Zenoh's wildcard it
    reaches it and it refuses it; with the known agents on the local command socket, it
    goes to each by itself and never reaches it), and the fault set it gets, read only
    once its token is in, has the fault.
    """
    monkeypatch.setenv(protocol.ENV_LOCAL_COMMANDS, local_commands)
    from faultplane.control import ControlPlane

    hold_tokens, release = threading.Event(), threading.Event()
    fetch_arrived = threading.Event()
    real_token_sample = ControlPlane._token_sample
    real_verified_query = ControlPlane._verified_query

    def held_token_sample(self: ControlPlane, sample: Any) -> None:
        import zenoh

        if hold_tokens.is_set() and sample.kind == zenoh.SampleKind.PUT:
            release.wait(10)
        real_token_sample(self, sample)

    def noted_query(self: ControlPlane, query: Any, what: str) -> Any:
        if what == "fault-set" and hold_tokens.is_set():
            fetch_arrived.set()
        return real_verified_query(self, query, what)

    monkeypatch.setattr(ControlPlane, "_token_sample", held_token_sample)
    monkeypatch.setattr(ControlPlane, "_verified_query", noted_query)
    with Coordinator(in_process_agent=False) as coord:
        s = Stream(coord, tmp_path, "joining")
        start_streams(coord, s)
        local = coord.control.local_commands
        if local is not None:  # the known agents take the install locally
            known = coord.control.agent_ids()
            wait_until(lambda: known <= local.connected_agents(), 30,
                       "the known agents on the local command socket")
        hold_tokens.set()
        # A listener: a new publisher would make the placement watch move the fault (a
        # new install, naming every agent known by then), which would hide the race.
        late = coord.spawn([PYTHON, node_script("listener.py"), "--out",
                            str(tmp_path / "joining_late.txt"), "--topic", s.topic,
                            "--name", "joining_late"])
        try:
            wait_until(fetch_arrived.is_set, 60, "the joining agent's fault-set request")
            with drop_messages(s.topic, 1.0, coordinator=coord) as handle:
                release.set()
                hold_tokens.clear()
                coord.wait_for(["/joining_late"], 30)
                late_agent = next(a.agent_id for a in coord.agents() if a.pid == late.pid)
                assert late_agent not in {a["agent"] for a in handle.agents}
                assert coord.installed_faults()[late_agent] == [handle.fault_id]
                assert (handle.placement, handle._block.spec.generation) == ("publisher", 0)
            refused = "rejected a command: not addressed to this agent" in late.log_tail(50)
            assert refused == (local_commands == "0"), late.log_tail(50)
        finally:
            release.set()
        assert_nothing_installed(coord)
        s.assert_intact_after(time.time_ns())


def test_a_fake_agent_token_fails_a_block_within_one_ack_timeout(tmp_path: Path) -> None:
    """A token with no agent behind it: BarrierTimeout after ack_timeout, not twice that.

    Before, the rollback of the failed install waited for the fake agent again, as long.
    """
    from faultplane import BarrierTimeout

    ack_timeout = 2.0
    with Coordinator(in_process_agent=False, ack_timeout=ack_timeout) as coord:
        s = Stream(coord, tmp_path, "fake")
        start_streams(coord, s)
        real = coord.control.agent_ids()
        fake = "1-fakefake"
        with stranger(coord.endpoint, coord._secret) as party:
            token = party.session.liveliness().declare_token(
                protocol.agent_token_key(coord.session_id, fake))
            wait_until(lambda: fake in coord.control.agent_ids(), 10, "the fake agent's token")
            started = time.monotonic()
            with pytest.raises(BarrierTimeout) as failed, \
                    drop_messages(s.topic, 1.0, coordinator=coord):
                pass
            failed_s = time.monotonic() - started
            token.undeclare()
        print(f"block failed {failed_s:.2f} s after entry (ack_timeout {ack_timeout} s)")
        assert failed.value.missing == [fake], failed.value
        assert failed_s < 1.5 * ack_timeout, (
            f"the failed entry took {failed_s:.2f} s with ack_timeout {ack_timeout} s")
        coord.control.wait(lambda: fake not in coord.control.agent_ids(), 10)
        assert coord.control.agent_ids() == real
        assert_nothing_installed(coord)
        s.assert_intact_after(time.time_ns())


def test_the_lost_agents_warning_names_only_agents_on_the_topic(
        faultplane: Coordinator, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """An agent of another topic lost during a block is listed, but not warned about."""
    on_topic = Stream(faultplane, tmp_path, "warn_on")
    elsewhere = Stream(faultplane, tmp_path, "warn_off")
    start_streams(faultplane, on_topic, elsewhere)
    victims = {c.pid: agent_of(faultplane, c.pid)
               for c in (on_topic.listeners[0], elsewhere.talker)}
    caplog.set_level(logging.WARNING, logger="faultplane.faults")
    with drop_messages(on_topic.topic, 0.0) as handle:
        for pid in victims:
            os.kill(pid, signal.SIGKILL)
        faultplane.control.wait(lambda: not set(victims.values()) &
                                faultplane.control.agent_ids(), 10)
    assert set(victims) <= {int(e["pid"]) for e in handle.lost_agents}, handle.lost_agents
    warnings = [r.getMessage() for r in caplog.records if "lost during the block" in
                r.getMessage()]
    assert len(warnings) == 1, warnings
    assert f"pid {on_topic.listeners[0].pid} " in warnings[0], warnings
    assert f"pid {elsewhere.talker.pid} " not in warnings[0], warnings
    assert "/warn_off_talker" not in warnings[0], warnings


# ---------------------------------------------------------------------- files


def test_the_run_directory_and_everything_in_it_are_private(tmp_path: Path) -> None:
    """0700 directories and 0600 files, in a given run_dir too; the session id is in
    nothing another local user can read (file names in /tmp, the ROS graph).

    Before, ``session.json`` (with the session id) and the logs were 0644 in a given
    run_dir, a default run_dir was named after the session id, and so was the
    coordinator's node on the ROS graph.
    """
    run_dir = tmp_path / "run"
    run_dir.mkdir(mode=0o755)
    run_dir.chmod(0o755)
    (run_dir / "session.json").write_text("planted")
    (run_dir / "session.json").chmod(0o644)

    def modes(root: Path) -> dict[str, str]:
        out = {".": f"{stat.S_IMODE(os.lstat(root).st_mode):o}"}
        for path in root.rglob("*"):
            out[str(path.relative_to(root))] = f"{stat.S_IMODE(os.lstat(path).st_mode):o}"
        return out

    with Coordinator(run_dir=run_dir, in_process_agent=False) as coord:
        child = coord.spawn([PYTHON, "-c", "print('hello')"], name="short", agent=False)
        assert child.wait(30) == 0
        found = modes(run_dir)
        wrong = {p: m for p, m in found.items()
                 if m != ("700" if (run_dir / p).is_dir() else "600")}
        assert not wrong, f"not private: {wrong}"
        for name in ("secret", "zenoh-auth", "session.json", "logs/short.log"):
            assert name in found, found
        assert json.loads((run_dir / "session.json").read_text())["session"] == \
            coord.session_id
        graph_names = [n for n, _ in coord.graph.node.get_node_names_and_namespaces()]
        assert any(n.startswith("_faultplane_graph_") for n in graph_names), graph_names
        assert not [n for n in graph_names if coord.session_id in n], graph_names
    with Coordinator(in_process_agent=False) as coord:
        assert coord.session_id not in str(coord.run_dir), coord.run_dir
        found = modes(coord.run_dir)
        wrong = {p: m for p, m in found.items()
                 if m != ("700" if (coord.run_dir / p).is_dir() else "600")}
        assert not wrong, f"not private: {wrong}"
    # A run_dir that is not a directory of ours is an error, not taken over.
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "elsewhere_dir", target_is_directory=True)
    (tmp_path / "elsewhere_dir").mkdir()
    with pytest.raises(ValueError, match="not a directory"):
        Coordinator(run_dir=link, in_process_agent=False).start()
