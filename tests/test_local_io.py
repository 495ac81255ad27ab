"""The agent's end of the local command socket, both loops (C: ``faultplane_agent._local_io``;
Python), against the coordinator's real listener in this process: the same acks, the
same refusals, the same ends. A client here stands for an agent of this process's pid."""

from __future__ import annotations

import logging
import os
import struct
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from faultplane.local_commands import LocalBatch, LocalCommands, LocalConnection, send_all
from faultplane_agent import local_commands, protocol
from faultplane_agent.local_commands import LocalCommandClient
from tests.helpers import wait_until

LOOPS = ["python", "c"] if local_commands.LOOP == "c" else ["python"]


class Handler:
    """The agent's handler: records each envelope, answers with its kind and body."""

    def __init__(self) -> None:
        self.envelopes: list[protocol.Envelope] = []
        self.answer_none = False

    def __call__(self, env: protocol.Envelope) -> dict[str, Any] | None:
        self.envelopes.append(env)
        return None if self.answer_none else {"ok": True, "kind": env.kind, "echo": env.body}


@pytest.fixture
def local(tmp_path: Path) -> Iterator[LocalCommands]:
    directory = tmp_path / "run"
    directory.mkdir(mode=0o700)
    commands = LocalCommands(directory, "sid")
    commands.start()
    try:
        yield commands
    finally:
        commands.close()


@pytest.fixture(params=LOOPS)
def client(request: pytest.FixtureRequest, local: LocalCommands
           ) -> Iterator[tuple[LocalCommandClient, Handler]]:
    handler = Handler()
    agent = LocalCommandClient(str(local.path), "sid", "a1", handler, loop=request.param)
    agent.start()
    agent.coordinator_present(True)
    try:
        yield agent, handler
    finally:
        agent.close()


def connection_of(local: LocalCommands) -> LocalConnection:
    def routed() -> LocalConnection | None:
        found = local.route("a1", os.getpid())
        return found if found is not None and found.open else None
    return wait_until(routed, 10, "the agent's connection routed")


def command(msg_id: str, body: dict[str, Any] | None = None, **fields: Any) -> dict[str, Any]:
    return {"id": msg_id, "ts": 1.5, "kind": "install", "body": body or {}, "to": ["a1"],
            **fields}


def send_and_take(local: LocalCommands, message: dict[str, Any]
                  ) -> tuple[LocalBatch, list[tuple[str, dict[str, Any]]]]:
    batch = local.open_batch()
    batch.send({"a1": connection_of(local)}, message)
    batch.wait(10.0)
    acks, broken = batch.take()
    assert not broken, "the connection broke"
    batch.close()
    return batch, acks


def test_the_loop_in_use_is_c_where_built() -> None:
    assert local_commands.LOOP in ("c", "python")
    if os.environ.get("CI") and local_commands.ENV_LOCAL_IO not in os.environ:
        assert local_commands.LOOP == "c", "faultplane_agent._local_io was not built"
    with pytest.raises(ValueError, match="no 'fortran' loop"):
        LocalCommandClient("/nowhere", "sid", "a1", Handler(), loop="fortran")


def test_both_loops_answer_a_command_alike(local: LocalCommands,
                                          client: tuple[LocalCommandClient, Handler]) -> None:
    agent, handler = client
    _, acks = send_and_take(local, command("m1", {"fault": {"x": [1, 2.5, None]}},
                                           to=["a1", 7]))
    assert [(a, ack["re"], ack["body"]) for a, ack in acks] == [
        ("a1", "m1", {"ok": True, "kind": "install", "echo": {"fault": {"x": [1, 2.5, None]}}})]
    assert isinstance(acks[0][1]["ts"], float)
    env = handler.envelopes[0]
    assert (env.sid, env.id, env.ts, env.kind, env.to) == ("sid", "m1", 1.5, "install",
                                                          ("a1", "7"))
    # The ack's frame is protocol.encode_local_ack's: routed by its leading re.
    frame = protocol.encode_local_ack("m1", acks[0][1]["body"])
    assert frame[4:11] == b'{"re":"' and protocol.local_ack_reference(frame[4:]) == "m1"
    assert agent.connections == 1


def test_an_unanswered_command_sends_nothing_and_the_next_goes_on(
        local: LocalCommands, client: tuple[LocalCommandClient, Handler]) -> None:
    agent, handler = client
    handler.answer_none = True  # a replay, say: not answered
    batch = local.open_batch()
    batch.send({"a1": connection_of(local)}, command("m1"))
    wait_until(lambda: handler.envelopes, 10, "the command handled")
    assert batch.waiting_for() == {"a1"}
    batch.close()
    handler.answer_none = False
    _, acks = send_and_take(local, command("m2"))
    assert [ack["re"] for _, ack in acks] == ["m2"] and agent.connections == 1


@pytest.mark.parametrize("bad", [{"id": 5}, {"kind": None}, {"body": []}, {"ts": "now"},
                                 {"to": "a1"}])
def test_a_malformed_command_is_warned_about_and_skipped(
        local: LocalCommands, client: tuple[LocalCommandClient, Handler],
        caplog: pytest.LogCaptureFixture, bad: dict[str, Any]) -> None:
    agent, handler = client
    caplog.set_level(logging.WARNING, "faultplane.agent.local_commands")
    connection = connection_of(local)
    send_all(connection.sock, protocol.encode_local_frame({**command("m1"), **bad}), 10.0)
    wait_until(lambda: "malformed local command" in caplog.text, 10, "the warning")
    _, acks = send_and_take(local, command("m2"))
    assert [ack["re"] for _, ack in acks] == ["m2"]
    assert [env.id for env in handler.envelopes] == ["m2"] and agent.connections == 1


@pytest.mark.parametrize(("raw", "why"), [
    (struct.pack(">I", 5) + b"{nope", "malformed local frame"),
    (struct.pack(">I", 4) + b"[12]", "not an object"),
    (struct.pack(">I", protocol.LOCAL_FRAME_MAX + 1), "at most"),
])
def test_a_frame_that_is_not_a_command_ends_the_connection_and_it_is_made_again(
        local: LocalCommands, client: tuple[LocalCommandClient, Handler],
        caplog: pytest.LogCaptureFixture, raw: bytes, why: str) -> None:
    agent, handler = client
    caplog.set_level(logging.WARNING, "faultplane.agent.local_commands")
    first = connection_of(local)
    send_all(first.sock, raw, 10.0)
    wait_until(lambda: why in caplog.text, 10, f"a warning saying {why!r}")
    wait_until(lambda: agent.connections == 2, 10, "the agent connected again")
    wait_until(lambda: not first.open, 10, "the first connection dropped by its coordinator")
    _, acks = send_and_take(local, command("m2"))
    assert [ack["re"] for _, ack in acks] == ["m2"] and handler.envelopes[-1].id == "m2"


def test_frames_in_pieces_together_and_large_are_all_answered(
        local: LocalCommands, client: tuple[LocalCommandClient, Handler]) -> None:
    agent, handler = client
    connection = connection_of(local)
    big = {"blob": "x" * (3 * 1024 * 1024)}  # beyond one read and the first buffer
    frames = b"".join(protocol.encode_local_frame(command(f"m{i}", big if i == 1 else None))
                      for i in range(3))
    pieces = [frames[:2], frames[2:9], frames[9:70_000], frames[70_000:]]
    for piece in pieces:
        send_all(connection.sock, piece, 10.0)
    wait_until(lambda: len(handler.envelopes) == 3, 20, "the three commands handled")
    assert [env.id for env in handler.envelopes] == ["m0", "m1", "m2"]
    assert handler.envelopes[1].body == big
    _, acks = send_and_take(local, command("m3"))  # and the stream is still in step
    assert [ack["re"] for _, ack in acks] == ["m3"] and agent.connections == 1


def test_close_ends_a_loop_blocked_in_recv(local: LocalCommands,
                                           client: tuple[LocalCommandClient, Handler]) -> None:
    agent, _ = client
    connection_of(local)
    serving = [t for t in threading.enumerate() if t.name == "faultplane-agent-local"]
    assert serving, "no serving thread"
    agent.close()
    for thread in serving:
        thread.join(5.0)
    assert not any(t.is_alive() for t in serving), "the loop did not end at close"
    wait_until(lambda: local.route("a1", os.getpid()) is None, 10,
               "the connection gone at the coordinator")
