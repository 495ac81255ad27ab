"""The agent's end of the local command socket, both loops (C: ``faultplane_agent._local_io``;
Python), against the coordinator's real listener in this process: the same acks, the
same refusals, the same ends. A client here stands for an agent of this process's pid."""

from __future__ import annotations

import logging
import os
import socket
import struct
import threading
from collections.abc import Iterator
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
    if os.environ.get("CI") and protocol.ENV_LOCAL_IO not in os.environ:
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


# --------------------------------------------------------------------------- the reader
READERS = [False, True] if protocol.LOCAL_IO is not None else [False]


@pytest.fixture(params=READERS, ids=lambda in_c: "c" if in_c else "python")
def pair(request: pytest.FixtureRequest
         ) -> Iterator[tuple[protocol.LocalFrameReader, socket.socket, socket.socket]]:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    ours.setblocking(False)
    try:
        yield protocol.LocalFrameReader(in_c=request.param), ours, theirs
    finally:
        ours.close()
        theirs.close()


def read_until(reader: protocol.LocalFrameReader, sock: socket.socket, count: int
               ) -> list[tuple[str | None, bytes]]:
    frames: list[tuple[str | None, bytes]] = []

    def more() -> bool:
        got = reader.receive(sock)
        assert got is not None, "the connection ended"
        frames.extend((re, bytes(payload)) for re, payload in got)
        return len(frames) >= count
    wait_until(more, 10, f"{count} frames")
    return frames


def test_both_readers_cut_frames_and_read_the_ack_reference_alike(
        pair: tuple[protocol.LocalFrameReader, socket.socket, socket.socket]) -> None:
    reader, ours, theirs = pair
    assert reader.receive(ours) == []  # nothing there yet
    acks = [protocol.encode_local_ack("m1", {"ok": True}),
            protocol.encode_local_frame({"hello": 1, "agent": "a1"}),
            protocol.encode_local_frame({"ts": 1.0, "re": "m2"}),  # not led by its re
            protocol.encode_local_ack("é" * 3, {}),  # not ASCII: decoded instead
            protocol.encode_local_ack("x" * 70, {}),  # too long to be read ahead
            protocol.encode_local_ack("m3", {"blob": "y" * 200_000})]
    stream = b"".join(acks)
    for cut in (1, 3, 50, 65_536, 150_000):  # pieces, and several frames in one read
        theirs.sendall(stream[:cut])
        stream = stream[cut:]
    theirs.sendall(stream)
    frames = read_until(reader, ours, len(acks))
    assert [re for re, _ in frames] == ["m1", None, None, None, None, "m3"]
    assert [payload for _, payload in frames] == [a[4:] for a in acks]
    assert [re for re, _ in frames] == [protocol.local_ack_reference(a[4:]) for a in acks]
    assert not reader.partial
    theirs.close()
    wait_until(lambda: reader.receive(ours) is None, 10, "the end of the connection")


def test_both_readers_refuse_a_frame_too_large_and_keep_a_partial_one(
        pair: tuple[protocol.LocalFrameReader, socket.socket, socket.socket]) -> None:
    reader, ours, theirs = pair
    frame = protocol.encode_local_ack("m1", {})
    theirs.sendall(frame[:-1])
    wait_until(lambda: reader.receive(ours) == [] and reader.partial, 10, "a partial frame")
    theirs.sendall(frame[-1:] + struct.pack(">I", protocol.LOCAL_FRAME_MAX + 1))
    with pytest.raises(protocol.ProtocolError, match="at most"):
        wait_until(lambda: reader.receive(ours), 10, "the refusal")


def test_a_reader_in_c_where_it_is_not_built_is_refused() -> None:
    if protocol.LOCAL_IO is not None:
        assert protocol.LocalFrameReader(in_c=True) is not None
    else:
        with pytest.raises(ValueError, match="not in use"):
            protocol.LocalFrameReader(in_c=True)
