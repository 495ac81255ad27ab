"""faultplane_agent.relay's NativeProcess against a stand-in shim on a socket pair: what
it hands the shim when a fault moves, and the counters it keeps across the move."""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Iterator

import pytest

from faultplane_agent import protocol
from faultplane_agent.relay import NativeProcess

SECRET = b"s" * 32
# What the stand-in shim answers a ``remove``: the fault's counters (seen, dropped, ...).
REMOVED_COUNTS = "10:4:0:0:0:0:0"


class Shim:
    """The shim's side of the control connection: every line it was sent, ``ok`` to each,
    a removed fault's counters, and the counters of what it holds."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.lines: list[str] = []
        self.holds: set[str] = set()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        buffer = b""
        while True:
            try:
                chunk = self.sock.recv(4096)
            except OSError:  # the test closed its end meanwhile
                return
            if not chunk:
                return
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                self._answer(line.decode().split(" "))

    def _answer(self, words: list[str]) -> None:
        command, req, rest = words[0], words[1], words[2:]
        self.lines.append(" ".join([command, *rest]))
        extra = ""
        if command == "install":
            self.holds.add(rest[0])
        elif command == "remove":
            self.holds.discard(rest[0])
            extra = f" {rest[0]}:{REMOVED_COUNTS}"
        elif command == "counters":
            extra = "".join(f" {fid}:1:1:0:0:0:0:0" for fid in sorted(self.holds))
        self.sock.sendall(f"ack {req} ok{extra}\n".encode())


@pytest.fixture
def native() -> Iterator[tuple[NativeProcess, Shim]]:
    relay_end, shim_end = socket.socketpair()
    process = NativeProcess(relay_end, os.getpid(), "tcp/127.0.0.1:9", "sid", SECRET,
                            on_gone=lambda process: None)
    shim = Shim(shim_end)
    process.read_shim(b"")
    try:
        yield process, shim
    finally:
        shim_end.close()
        relay_end.close()


def command(process: NativeProcess, kind: str, body: dict[str, object]) -> dict[str, object]:
    return process.handle_command(protocol.Envelope(
        sid="sid", id=protocol.new_message_id(), ts=0.0, kind=kind, body=body,
        to=(process.agent_id,)))


def spec(generation: int, **changes: object) -> dict[str, object]:
    wire = protocol.FaultSpec("f1", "drop", "/chatter", {"rate": 0.5, "seed": 7},
                              generation=generation).to_wire()
    return wire | changes


@pytest.mark.parametrize("moved", [
    {"target_pids": [os.getpid() + 1]},  # to other processes only
    {"kind": "delay_responses", "topic": "/svc", "placement": "client",
     "params": {"ms": 10.0}},  # to a placement the shim cannot take (none there)
], ids=["other-processes", "placement-the-shim-cannot-take"])
def test_a_move_to_where_the_shim_does_not_act_takes_the_old_install_out_and_keeps_its_counts(
        native: tuple[NativeProcess, Shim], moved: dict[str, object]) -> None:
    process, shim = native
    first = spec(1) if "kind" not in moved else spec(1, kind="delay_responses", topic="/svc",
                                                     placement="server",
                                                     params={"ms": 10.0})
    command(process, protocol.CMD_INSTALL, {"fault": first})
    assert [line.split()[0] for line in shim.lines] == ["install"] and shim.holds == {"f1"}
    command(process, protocol.CMD_INSTALL, {"fault": first | moved | {"generation": 2}})
    assert shim.lines[-1] == "remove f1" and shim.holds == set(), shim.lines
    counted = command(process, protocol.CMD_COUNTERS, {})["counters"]
    assert counted["f1"]["seen"] == 10 and counted["f1"]["dropped"] == 4, counted  # type: ignore[index]
    removed = command(process, protocol.CMD_REMOVE, {"fault_id": "f1", "generation": 2})
    assert removed["counters"]["seen"] == 10, removed  # type: ignore[index]
    assert shim.lines[-1] == "remove f1" and len(shim.lines) == 2, shim.lines  # not again


def test_a_move_the_shim_takes_replaces_its_install_in_place(
        native: tuple[NativeProcess, Shim]) -> None:
    process, shim = native
    command(process, protocol.CMD_INSTALL, {"fault": spec(1)})
    command(process, protocol.CMD_INSTALL, {"fault": spec(2, placement="subscriber")})
    assert [line.split()[:3] for line in shim.lines] == [["install", "f1", "drop"],
                                                         ["install", "f1", "droprx"]]
    counted = command(process, protocol.CMD_COUNTERS, {})["counters"]
    assert counted["f1"]["seen"] == 1, counted  # the shim's own, nothing carried  # type: ignore[index]
