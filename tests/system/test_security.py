"""Nobody but the run's coordinator drives its agents; see docs/security.md."""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import logging
import os
import pickle
import shutil
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from faultplane import ChildProcess, Coordinator, corrupt_topic
from faultplane_agent import protocol
from faultplane_agent.zenoh_link import peer_config
from tests.helpers import PYTHON, node_script, wait_until
from tests.system.test_reliability import (
    Stream,
    assert_nothing_installed,
    marker,
    start_streams,
    stranger,
)

pytestmark = pytest.mark.system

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
    sig = hmac.new(secret, canonical, hashlib.sha256).hexdigest()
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
    v2 = {"v": 2, "sid": sid, "id": "v2", "ts": now, "kind": protocol.CMD_INSTALL, "body": body}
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
        ("other-version", _sign_raw(secret, v2), "unsupported protocol version"),
    ]
    caplog.set_level(logging.WARNING, logger="faultplane.agent.session")
    with stranger(faultplane.endpoint) as client:
        client.wait_for_agents(sid, len(agents))
        for name, payload, reason in cases:
            errors = _rejections(client.command(sid, payload))
            assert all(reason in e for e in errors), (name, errors)
        # Replay: a valid command (here a harmless one) works once, never twice.
        noop = protocol.sign(secret, sid, protocol.CMD_COUNTERS, {})
        assert {a["agent"] for a in client.command(sid, noop) if a["reply_ok"]} == agents
        errors = _rejections(client.command(sid, noop))
        assert all("replayed" in e for e in errors), errors
        assert not bomb_file.exists(), "an agent unpickled a mutator it should have refused"
        assert_nothing_installed(faultplane)
        # Positive control: the same blob, signed with the run's secret, is unpickled.
        talker = next(a.agent_id for a in faultplane.agents() if a.pid == s.talker.pid)
        acks = client.command(sid, signed, agent=talker)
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


def test_a_forged_fault_set_is_refused_before_anything_is_unpickled(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """A stranger answers the fault-set query of a joining agent first; it is ignored."""
    import zenoh

    s = Stream(faultplane, tmp_path, "forged")
    start_streams(faultplane, s)
    sid = faultplane.session_id
    bomb_file = tmp_path / "unpickled"
    forged_fault = protocol.FaultSpec(fault_id="forged", kind="drop", topic=s.topic,
                                      params={"rate": 1.0, "seed": 1}).to_wire()
    forged = {"faults": [forged_fault], "mutators": {"forged": pickle_bomb(bomb_file)}}
    payloads = [
        json.dumps({"env": {"v": 1, "sid": sid, "id": "f1", "ts": time.time(),
                            "kind": protocol.MSG_FAULT_SET, "body": forged}}).encode(),
        protocol.sign(b"\x01" * 32, sid, protocol.MSG_FAULT_SET, forged),
    ]
    answered = threading.Event()
    real_provider = faultplane._fault_set
    joining: list[ChildProcess] = []

    def rejections() -> int:
        return joining[0].log_tail(50).count("rejected a fault set") if joining else 0

    def after_the_stranger() -> tuple[list[dict[str, Any]], dict[str, str]]:
        # The genuine answer goes out once the joining agent has refused both forged ones
        # (within its 2 s fetch timeout): so the forged answers are surely looked at.
        deadline = time.monotonic() + 1.5
        while rejections() < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        return real_provider()

    faultplane.control.set_fault_set_provider(after_the_stranger)
    with stranger(faultplane.endpoint) as client:
        queryable = client.session.declare_queryable(protocol.fault_set_key(sid),
                                                     zenoh.handlers.FifoChannel(16))

        stop = threading.Event()

        def serve() -> None:
            while not stop.is_set():
                query = queryable.try_recv()
                if query is None:
                    stop.wait(0.005)
                    continue
                for payload in payloads:
                    query.reply(protocol.fault_set_key(sid), payload)
                query.drop()
                answered.set()

        server = threading.Thread(target=serve, daemon=True)
        server.start()
        joining.append(faultplane.spawn([PYTHON, node_script("talker.py"), "--topic",
                                         s.topic, "--name", "forged_late"]))
        faultplane.wait_for(["/forged_late"], 60)
        assert answered.is_set(), "the stranger's queryable never got the fault-set query"
        wait_until(lambda: rejections() >= 2, 20,
                   "the joining agent's two rejections of the forged fault sets")
        stop.set()
        server.join(5)
        queryable.undeclare()
    faultplane.control.set_fault_set_provider(real_provider)
    assert not bomb_file.exists(), "a forged mutator was unpickled"
    assert_nothing_installed(faultplane)


def test_two_concurrent_runs_cannot_drive_each_other(tmp_path: Path) -> None:
    """Run two's real commands, and commands for run one signed with run two's secret."""
    import zenoh

    with Coordinator(in_process_agent=False) as one, Coordinator(in_process_agent=False) as two:
        s1 = Stream(one, tmp_path, "iso_one")
        s2 = Stream(two, tmp_path, "iso_two")
        start_streams(one, s1)
        start_streams(two, s2)
        one_agents = one.control.agent_ids()
        captured: list[bytes] = []
        with stranger(two.endpoint) as tap, stranger(one.endpoint) as attacker:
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
    """A throw-away CA, and a server and a client certificate it signed (openssl CLI)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("the openssl command is not installed: no certificates for the TLS test")
    paths = {n: directory / f"{n}.pem" for n in ("ca", "server", "client", "rogue_ca",
                                                 "rogue")}
    keys = {n: directory / f"{n}.key" for n in paths}

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], check=True, capture_output=True, timeout=60)

    ext = directory / "leaf.ext"
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature,keyEncipherment\n"
                   "extendedKeyUsage=serverAuth,clientAuth\n")
    for ca in ("ca", "rogue_ca"):
        run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(keys[ca]), "-out", str(paths[ca]), "-days", "1",
            "-subj", f"/CN=faultplane test {ca}")
    for leaf, ca in (("server", "ca"), ("client", "ca"), ("rogue", "rogue_ca")):
        csr = directory / f"{leaf}.csr"
        run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(keys[leaf]), "-out", str(csr), "-subj", "/CN=localhost")
        run("x509", "-req", "-in", str(csr), "-CA", str(paths[ca]), "-CAkey", str(keys[ca]),
            "-CAcreateserial", "-out", str(paths[leaf]), "-days", "1", "-extfile", str(ext))
    return {**paths, **{f"{n}_key": k for n, k in keys.items()}}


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

    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            query = queryable.try_recv()
            if query is None:
                stop.wait(0.005)
                continue
            env = protocol.verify(secret, sid, query.payload.to_bytes())
            query.reply("faultplane/tls/ping",
                        protocol.sign(secret, sid, protocol.MSG_ACK, {"echo": env.id}))
            query.drop()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()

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
        assert ping(trusted(certs["client"], certs["client_key"]), 15), \
            "a client with a certificate of the run's CA could not talk over TLS"
        # Refused: no client certificate, a certificate of another CA, a server of
        # another CA (the client trusts only the rogue CA).
        assert ping({"root_ca_certificate": str(certs["ca"])}, 1.5) is None
        assert ping(trusted(certs["rogue"], certs["rogue_key"]), 1.5) is None
        assert ping({"root_ca_certificate": str(certs["rogue_ca"]),
                     "connect_certificate": str(certs["rogue"]),
                     "connect_private_key": str(certs["rogue_key"]), "enable_mtls": True},
                    1.5) is None
    finally:
        stop.set()
        thread.join(5)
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
            wait_until(lambda: dropped.counters.dropped >= 20, 30, "20 drops over TLS")
        status = subprocess.run([PYTHON, "-m", "faultplane.cli", "status", "--json",
                                 "--session-file", str(coord.run_dir / "session.json")],
                                capture_output=True, text=True, timeout=60)
        assert status.returncode == 0, status.stderr
        assert any("/tls_talker" in a["nodes"] for a in json.loads(status.stdout)["agents"])
        wait_until(lambda: len(received(out)) > 0, 30, "messages after the drop")
