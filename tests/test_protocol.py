"""The signed envelope: what agents accept and what they refuse."""

from __future__ import annotations

import hashlib
import hmac
import json
import time

import pytest

from faultplane_agent import protocol

SECRET = b"k" * 32


def test_round_trip() -> None:
    payload = protocol.sign(SECRET, "s1", protocol.CMD_INSTALL, {"x": 1})
    env = protocol.verify(SECRET, "s1", payload)
    assert (env.sid, env.kind, env.body) == ("s1", protocol.CMD_INSTALL, {"x": 1})


@pytest.mark.parametrize("mangle, reason", [
    (lambda p: p.replace(b'"x":1', b'"x":2'), "bad signature"),
    (lambda p: b"not json", "malformed"),
    (lambda p: json.dumps({"env": {}}).encode(), "malformed"),
])
def test_tampered_messages_are_refused(mangle, reason) -> None:  # type: ignore[no-untyped-def]
    payload = protocol.sign(SECRET, "s1", protocol.CMD_INSTALL, {"x": 1})
    with pytest.raises(protocol.ProtocolError, match=reason):
        protocol.verify(SECRET, "s1", mangle(payload))


def test_signatures_are_keyed_blake2b_of_the_canonical_envelope() -> None:
    # Not HMAC-SHA256: an agent verifies a command moments after waking up, where
    # OpenSSL's HMAC costs about three times as much CPU (docs/performance.md, 4.).
    outer = json.loads(protocol.sign(SECRET, "s1", protocol.CMD_INSTALL, {"x": 1}))
    canonical = json.dumps(outer["env"], sort_keys=True, separators=(",", ":")).encode()
    assert outer["sig"] == hashlib.blake2b(canonical, key=SECRET, digest_size=32).hexdigest()
    frame = protocol.sign_frame(SECRET, "s1", {"n": 1}, b"data")
    assert frame[-32:] == hashlib.blake2b(frame[:-32], key=SECRET, digest_size=32).digest()
    long_secret = b"s" * 100  # beyond BLAKE2b's 64-byte key: hashed to one
    payload = protocol.sign(long_secret, "s1", protocol.CMD_INSTALL, {"x": 1})
    assert protocol.verify(long_secret, "s1", payload).body == {"x": 1}


def test_another_protocol_version_is_named_before_its_signature_is_checked() -> None:
    # A party of another faultplane version (version 2 signed with HMAC-SHA256) is told
    # why, not "bad signature".
    env = {"v": 2, "sid": "s1", "id": "m1", "ts": time.time(), "kind": "install",
           "body": {}}
    canonical = json.dumps(env, sort_keys=True, separators=(",", ":")).encode()
    sig = hmac.new(SECRET, canonical, hashlib.sha256).hexdigest()
    payload = json.dumps({"env": env, "sig": sig}).encode()
    with pytest.raises(protocol.ProtocolError, match="unsupported protocol version 2") as info:
        protocol.verify(SECRET, "s1", payload)
    assert info.value.msg_id is None, "its signature does not hold: nothing to name"
    # Signed as this version signs, another version's refusal names the message.
    sig = protocol.mac(SECRET, canonical)
    payload = json.dumps({"env": env, "sig": sig}).encode()
    with pytest.raises(protocol.ProtocolError, match="unsupported protocol version") as info:
        protocol.verify(SECRET, "s1", payload)
    assert info.value.msg_id == "m1"


def test_other_secret_other_session_stale_and_replay_are_refused() -> None:
    payload = protocol.sign(SECRET, "s1", protocol.CMD_INSTALL, {})
    with pytest.raises(protocol.ProtocolError, match="bad signature"):
        protocol.verify(b"other" * 8, "s1", payload)
    with pytest.raises(protocol.ProtocolError, match="another session"):
        protocol.verify(SECRET, "s2", payload)
    old = protocol.sign(SECRET, "s1", protocol.CMD_INSTALL, {}, ts=time.time() - 120)
    with pytest.raises(protocol.ProtocolError, match="stale"):
        protocol.verify(SECRET, "s1", old)
    guard = protocol.ReplayGuard()
    protocol.verify(SECRET, "s1", payload, replay_guard=guard)
    with pytest.raises(protocol.ProtocolError, match="replayed"):
        protocol.verify(SECRET, "s1", payload, replay_guard=guard)


def test_keys_are_scoped_by_session_and_parse_back() -> None:
    key = protocol.agent_command_key("abc", "12-ff")
    assert key.startswith("faultplane/abc/")
    assert protocol.agent_id_from_key(key) == "12-ff"
    assert protocol.agent_id_from_key(protocol.agent_token_key("abc", "7-aa")) == "7-aa"


def test_commands_name_their_recipients_and_replies_their_request() -> None:
    command = protocol.sign(SECRET, "s1", protocol.CMD_INSTALL, {}, to=["a", "b"])
    assert protocol.verify(SECRET, "s1", command, recipient="b").to == ("a", "b")
    with pytest.raises(protocol.ProtocolError, match="not addressed") as refused:
        protocol.verify(SECRET, "s1", command, recipient="c")
    assert refused.value.msg_id == json.loads(command)["env"]["id"]  # genuine: named
    unaddressed = protocol.sign(SECRET, "s1", protocol.CMD_INSTALL, {})
    with pytest.raises(protocol.ProtocolError, match="not addressed"):
        protocol.verify(SECRET, "s1", unaddressed, recipient="a")
    reply = protocol.sign(SECRET, "s1", protocol.MSG_ACK, {}, re="q1")
    assert protocol.verify(SECRET, "s1", reply, reply_to={"q1"}).re == "q1"
    with pytest.raises(protocol.ProtocolError, match="another request"):
        protocol.verify(SECRET, "s1", reply, reply_to={"q2"})
    forged = protocol.sign(b"other" * 8, "s1", protocol.CMD_INSTALL, {}, to=["a"])
    with pytest.raises(protocol.ProtocolError, match="bad signature") as refused:
        protocol.verify(SECRET, "s1", forged, recipient="a")
    assert refused.value.msg_id is None  # nothing in it can be trusted, not even its id
    guard = protocol.ReplayGuard()
    protocol.verify(SECRET, "s1", command, recipient="a", replay_guard=guard)
    with pytest.raises(protocol.ProtocolError, match="replayed") as refused:
        protocol.verify(SECRET, "s1", command, recipient="a", replay_guard=guard)
    assert refused.value.msg_id is None  # a replay's refusal answers nothing


def test_the_transport_password_derives_from_the_secret() -> None:
    assert protocol.transport_password(SECRET) == protocol.transport_password(SECRET)
    assert protocol.transport_password(SECRET) != protocol.transport_password(b"j" * 32)
    assert SECRET.hex() not in protocol.transport_password(SECRET)


def test_a_clock_sample_keeps_the_tightest_round_trip() -> None:
    from faultplane.control import AgentInfo

    info = AgentInfo("1-ab")
    assert info.clock_offset is None and info.to_coordinator_time(5.0) == 5.0
    info.note_clock(100.0, 100.2, 110.15)   # the agent's clock is ~10 s ahead
    assert info.clock_offset == pytest.approx(10.05)
    assert info.clock_uncertainty == pytest.approx(0.1)
    info.note_clock(200.0, 201.0, 205.0)    # a slower round trip says less: ignored
    assert info.clock_offset == pytest.approx(10.05)
    info.note_clock(300.0, 300.002, 310.0)  # a tighter one wins
    assert info.clock_offset == pytest.approx(9.999)
    assert info.clock_uncertainty == pytest.approx(0.001)
    assert info.to_coordinator_time(410.0) == pytest.approx(400.001)


def test_host_names_are_key_chunks() -> None:
    assert protocol.check_host_name("robot-1.local") == "robot-1.local"
    for bad in ("", "a/b", "robot*", "two words", 3):
        with pytest.raises(ValueError, match="invalid host name"):
            protocol.check_host_name(bad)


def test_local_frames_are_cut_from_a_stream_in_any_pieces() -> None:
    frames = [protocol.encode_local_frame({"n": i, "body": {"x": "y" * i}}) for i in range(5)]
    stream = b"".join(frames)
    reader = protocol.LocalFrameReader()
    got = []
    for i in range(0, len(stream), 3):  # three bytes at a time: every frame in pieces
        got += reader.feed(stream[i:i + 3])
    assert [m["n"] for m in got] == list(range(5))
    assert not reader.partial
    assert reader.feed(frames[0][:5]) == [] and reader.partial


@pytest.mark.parametrize("raw, reason", [
    ((protocol.LOCAL_FRAME_MAX + 1).to_bytes(4, "big"), "local frame of"),
    (b"\x00\x00\x00\x03}}}", "malformed local frame"),
    (b"\x00\x00\x00\x02[]", "not an object"),
])
def test_bad_local_frames_are_refused(raw: bytes, reason: str) -> None:
    with pytest.raises(protocol.ProtocolError, match=reason):
        protocol.LocalFrameReader().feed(raw)
