"""The local command socket's routing and batches, in one process (no agents): a client
socket of this test stands for an agent whose announced pid is this process's."""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

from faultplane.local_commands import LocalCommands, send_all
from faultplane_agent import protocol
from tests.helpers import wait_until


def connect(local: LocalCommands, agent: str, pid: int | None = None) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(str(local.path))
    sock.sendall(protocol.encode_local_frame(
        {"hello": 1, "sid": "sid", "agent": agent, "pid": os.getpid() if pid is None else pid}))
    return sock


def read_message(sock: socket.socket) -> dict[str, object]:
    reader = protocol.LocalFrameReader()
    sock.settimeout(5.0)
    while True:
        got = reader.feed(sock.recv(65536))
        if got:
            return got[0]


def test_a_command_and_its_ack_go_through_a_batch(local: LocalCommands) -> None:
    assert os.stat(local.path).st_mode & 0o777 == 0o600
    agent = connect(local, "a1")
    wait_until(lambda: local.route("a1", os.getpid()), 5, "the connection routed")
    assert local.route("a1", os.getpid() + 1) is None  # another announced pid: not routed
    batch = local.open_batch()
    connection = local.route("a1", os.getpid())
    assert connection is not None
    batch.send({"a1": connection}, {"id": "m1", "ts": 1.0, "kind": "install", "body": {},
                                    "to": ["a1"]})
    command = read_message(agent)
    assert command["id"] == "m1" and command["to"] == ["a1"]
    agent.sendall(protocol.encode_local_frame({"re": "other", "ts": 2.0, "body": {}}))
    agent.sendall(protocol.encode_local_frame({"re": "m1", "ts": 2.0, "body": {"ok": True}}))
    batch.wait(5.0)
    acks, broken = batch.take()
    assert acks == [("a1", {"re": "m1", "ts": 2.0, "body": {"ok": True}})] and not broken
    assert local.commands_sent("a1") == 1
    batch.close()
    agent.close()


def test_acks_are_routed_by_their_leading_re_and_decoded_by_the_waiter(
        local: LocalCommands) -> None:
    """The socket's thread routes an ack by the ``re`` it begins with, undecoded; one
    that begins otherwise is decoded to be routed; the waiter decodes, and an ack that
    does not decode ends its connection (the command then goes over Zenoh)."""
    assert protocol.local_ack_reference(protocol.encode_local_ack("m9", {})[4:]) == "m9"
    assert protocol.local_ack_reference(b'{"ts":1,"re":"m9"}') is None
    assert protocol.local_ack_reference(b'{"re":"' + b"x" * 80) is None  # no end in sight
    agents = {name: connect(local, name) for name in ("a5", "a6")}
    wait_until(lambda: all(local.route(a, os.getpid()) for a in agents), 5,
               "both connections routed")
    connections = {a: local.route(a, os.getpid()) for a in agents}
    batch = local.open_batch()
    batch.send({a: c for a, c in connections.items() if c is not None},
               {"id": "m5", "ts": 1.0, "kind": "install", "body": {}, "to": sorted(agents)})
    for sock in agents.values():
        read_message(sock)
    agents["a5"].sendall(protocol.encode_local_frame({"ts": 2.0, "re": "m5", "body": {}}))
    broken_ack = b'{"re":"m5",' + b"not json"
    agents["a6"].sendall(len(broken_ack).to_bytes(4, "big") + broken_ack)
    batch.wait(5.0)
    acks, broken = batch.take()
    assert acks == [("a5", {"ts": 2.0, "re": "m5", "body": {}})] and not broken
    wait_until(lambda: local.route("a6", os.getpid()) is None, 5,
               "the connection of the ack that does not decode dropped")
    assert local.route("a5", os.getpid()) is not None
    batch.close()
    for sock in agents.values():
        sock.close()


def test_a_closed_connection_wakes_its_batch_as_broken(local: LocalCommands) -> None:
    agent = connect(local, "a2")
    wait_until(lambda: local.route("a2", os.getpid()), 5, "the connection routed")
    connection = local.route("a2", os.getpid())
    assert connection is not None
    batch = local.open_batch()
    batch.send({"a2": connection}, {"id": "m2", "ts": 1.0, "kind": "remove", "body": {},
                                    "to": ["a2"]})
    read_message(agent)
    agent.sendall(b"\x00\x00\x00\x10{\"re\"")  # half an ack, then gone
    agent.close()
    batch.wait(5.0)
    assert batch.take() == ([], {"a2"})
    assert local.route("a2", os.getpid()) is None
    batch.close()


def test_a_hello_that_lies_about_its_pid_is_closed(local: LocalCommands) -> None:
    liar = connect(local, "a3", pid=1)
    liar.settimeout(5.0)
    assert liar.recv(1) == b""
    assert "a3" not in local.connected_agents()


def test_only_the_trusted_relay_speaks_for_another_pid(local: LocalCommands) -> None:
    # This process stands for the relay: trusted, its hello may name a native pid, and
    # the connection is routed for that pid only (never for the relay's own).
    local.trust_relay(os.getpid())
    native = connect(local, "n1", pid=424242)
    wait_until(lambda: local.route("n1", 424242), 5, "the relay's connection routed")
    assert local.route("n1", os.getpid()) is None
    for bad in (0, -5, True, "424242"):  # not a pid: refused even from the relay
        refused = connect(local, "n2", pid=bad)  # type: ignore[arg-type]
        refused.settimeout(5.0)
        assert refused.recv(1) == b"", bad
        refused.close()
    # A relay started since replaces it: this process may no longer speak for others,
    # and its connection made before is still the one pid's only.
    local.trust_relay(os.getpid() + 100000)
    liar = connect(local, "n3", pid=424243)
    liar.settimeout(5.0)
    assert liar.recv(1) == b""
    assert "n3" not in local.connected_agents() and "n2" not in local.connected_agents()
    assert local.route("n1", 424242) is not None
    native.close()


def test_a_frame_larger_than_the_socket_buffer_is_written_whole_or_times_out() -> None:
    # The coordinator's connections are non-blocking: a send waits for room only when
    # the buffer is full, and gives up after its timeout (an agent that stopped reading).
    writer, reader = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    with writer, reader:
        writer.setblocking(False)
        frame = bytes(range(256)) * 16384  # 4 MiB: many times a Unix socket's buffer
        received = bytearray()

        def drain() -> None:
            while len(received) < len(frame):
                received.extend(reader.recv(1 << 20))

        draining = threading.Thread(target=drain)
        draining.start()
        send_all(writer, frame, timeout=30.0)
        draining.join(30.0)
        assert bytes(received) == frame
        started = time.monotonic()
        with pytest.raises(TimeoutError, match="no room to write"):
            send_all(writer, frame, timeout=0.2)  # nobody reads any more
        assert time.monotonic() - started < 5.0
