"""faultplane_agent.relay_tap with a socket pair for the shim's tap channel and a stand-in
Zenoh session: the frames forwarded as a Python agent's, the shim's words, bad channels."""

from __future__ import annotations

import logging
import socket
from typing import Any

import pytest

from faultplane_agent import protocol
from faultplane_agent.relay_tap import MAX_PAYLOAD, NativeTap
from tests.helpers import wait_until

SECRET = b"s" * 32


class Session:
    """What NativeTap reads of an AgentSession, and a Zenoh session recording its puts."""

    session_id = "sess"
    agent_id = "42-abcd"
    dormant = False

    def __init__(self) -> None:
        self.zenoh_session = self
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes, **kwargs: Any) -> None:
        self.puts.append((key, payload))


class Shim:
    """The shim's side of ``tap`` commands: its answers, and the words it was sent."""

    def __init__(self) -> None:
        self.words: list[str] = []
        self.answer = ["0", "0"]

    def request(self, words: str) -> list[str]:
        self.words.append(words)
        return self.answer


@pytest.fixture
def tap() -> tuple[NativeTap, Session, Shim]:
    session, shim = Session(), Shim()
    return NativeTap(session, SECRET, 42, shim.request), session, shim


def frame(topic: str, seq: int, data: bytes) -> bytes:
    return f"{topic} std_msgs/msg/String /talker#0 {seq} 1700000000{seq:09d} {len(data)}\n" \
        .encode() + data


def test_frames_are_forwarded_as_a_python_agents_tap(
        tap: tuple[NativeTap, Session, Shim]) -> None:
    native, session, shim = tap
    native.command({"tap_id": "t1", "enable": True, "topics": ["/chatter"]})
    assert shim.words == ["tap /chatter"]
    relay_end, shim_end = socket.socketpair()
    payload = b"\x00\x01\x00\x00" + bytes(range(40))
    data = frame("/chatter", 1, payload) + frame("/other", 2, b"x")
    half = len(data) // 2  # what the relay read past the hello, then the socket's
    native.attach(relay_end, data[:half])
    shim_end.sendall(data[half:] + frame("/chatter", 3, b"yz"))
    wait_until(lambda: len(session.puts) == 2, 10, "two forwarded frames")
    for (key, signed), seq in zip(session.puts, (1, 3), strict=True):
        assert key == protocol.agent_tap_key("sess", "42-abcd")
        header, message = protocol.verify_frame(SECRET, "sess", signed)
        assert header == {"sid": "sess", "agent": "42-abcd", "pid": 42, "n": 1 if seq == 1 else 2,
                          "topic": "/chatter", "type": "std_msgs/msg/String",
                          "publisher": "/talker#0", "seq": seq,
                          "time_ns": 1700000000 * 10**9 + seq}
        assert message == (payload if seq == 1 else b"yz")
    shim.answer = ["3", "5"]
    assert native.command({"tap_id": "t1", "enable": False}) == {"tap_id": "t1", "taps": 0,
                                                                 "dropped": 5}
    assert shim.words[-1] == "tap -"
    shim_end.close()
    native.close()


def test_the_shim_words_for_the_wanted_topics(tap: tuple[NativeTap, Session, Shim]) -> None:
    native, _, shim = tap
    native.command({"tap_id": "a", "enable": True, "topics": ["/b", "/a"]})
    native.command({"tap_id": "b", "enable": True, "topics": None})
    native.command({"tap_id": "b", "enable": False})
    native.command({"tap_id": "c", "enable": True, "topics": [f"/t{n}" for n in range(200)]})
    native.command({"tap_id": "a", "enable": False})
    native.command({"tap_id": "c", "enable": False})
    assert shim.words[:3] == ["tap /a,/b", "tap *", "tap /a,/b"]
    assert shim.words[3:] == ["tap *", "tap *", "tap -"]  # too long a list: every topic
    shim.answer = ["x"]
    with pytest.raises(ValueError, match="another build"):
        native.command({"tap_id": "d", "enable": True, "topics": None})
    shim.answer = ["0", "0"]  # the refused enable left nothing open
    native.command({"tap_id": "e", "enable": True, "topics": ["/e"]})
    assert shim.words[-1] == "tap /e"


@pytest.mark.parametrize("bad", [
    b"/chatter std_msgs/msg/String /talker#0 1 2\n",
    b"/chatter std_msgs/msg/String /talker#0 x 2 3\n",
    f"/chatter t /talker#0 1 2 {MAX_PAYLOAD + 1}\n".encode(),
    b"/chatter " + b"t" * 3000 + b" /talker#0 1 2 3\n",
])
def test_a_channel_of_another_form_is_closed_saying_so(
        tap: tuple[NativeTap, Session, Shim], bad: bytes,
        caplog: pytest.LogCaptureFixture) -> None:
    native, session, _ = tap
    native.command({"tap_id": "t", "enable": True, "topics": None})
    relay_end, shim_end = socket.socketpair()
    caplog.set_level(logging.WARNING, "faultplane.agent.relay")
    native.attach(relay_end, b"")
    shim_end.sendall(bad)
    wait_until(lambda: "tap channel closed" in caplog.text, 10, "the channel refused")
    assert session.puts == []
    shim_end.close()
