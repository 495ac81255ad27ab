"""The local command socket: same-host agents take their commands on a Unix socket.

Real processes throughout (talkers and listeners with agents, the coordinator's own
socket); the attacker-style tests connect to the socket from this test process (the same
uid, another pid) or from a process of another uid, or break a connection mid-barrier.
See docs/security.md ("The local command socket") and coordinator/local_commands.py.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterable
from pathlib import Path

import pytest

from faultplane import Coordinator, drop_messages
from faultplane.local_commands import LocalCommands, LocalConnection
from faultplane_agent import protocol
from tests.helpers import FAULTPLANE, PYTHON, node_script, shell_env, wait_until
from tests.system.test_reliability import Stream, agent_of, assert_nothing_installed, start_streams

pytestmark = pytest.mark.system

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)


def local_of(coord: Coordinator) -> LocalCommands:
    local = coord.control.local_commands
    assert local is not None, "the coordinator opened no local command socket"
    return local


def wait_connected(coord: Coordinator, agents: set[str], timeout: float = 30.0) -> None:
    local = local_of(coord)
    wait_until(lambda: agents <= local.connected_agents(), timeout,
               f"agents {sorted(agents - local.connected_agents())} connected to the "
               f"local command socket")


def sent_counts(coord: Coordinator, agents: set[str]) -> dict[str, int]:
    local = local_of(coord)
    return {a: local.commands_sent(a) for a in agents}


def stream_agents(coord: Coordinator, stream: Stream) -> set[str]:
    return {agent_of(coord, p.pid) for p in [stream.talker, *stream.listeners]}


def connected_stream(coord: Coordinator, tmp_path: Path, name: str
                     ) -> tuple[Stream, set[str], str]:
    """A stream whose agents are all on the local socket: it, its agents, the talker's."""
    s = Stream(coord, tmp_path, name)
    start_streams(coord, s)
    agents = stream_agents(coord, s)
    wait_connected(coord, agents)
    return s, agents, agent_of(coord, s.talker.pid)


def test_same_host_agents_take_the_barrier_commands_over_the_local_socket(
        faultplane: Coordinator, tmp_path: Path) -> None:
    s, agents, _ = connected_stream(faultplane, tmp_path, "loc")
    assert faultplane.env()[protocol.ENV_COMMAND_SOCKET] == str(local_of(faultplane).path)
    counts = [sent_counts(faultplane, agents)]
    with drop_messages(s.topic, 1.0, seed=3) as fault:
        counts.append(sent_counts(faultplane, agents))  # the install
        installed = faultplane.installed_faults()
        assert all(fault.fault_id in installed[a] for a in agents), installed
        counts.append(sent_counts(faultplane, agents))  # the question
        fault.read_counters()
        assert s.talker.pid in fault.counters.per_process, fault.counters
        counts.append(sent_counts(faultplane, agents))  # the counters
    counts.append(sent_counts(faultplane, agents))  # the removal
    for a in agents:  # each command went to each agent once, on the socket
        assert [c[a] for c in counts] == list(range(counts[0][a], counts[0][a] + 5)), counts
    assert_nothing_installed(faultplane)
    s.assert_intact_after(time.time_ns())


def test_local_commands_off_by_environment(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(protocol.ENV_LOCAL_COMMANDS, "0")
    with Coordinator() as coord:
        assert coord.control.local_commands is None
        assert protocol.ENV_COMMAND_SOCKET not in coord.env()
        assert not list(coord.run_dir.glob("*.sock"))
        s = Stream(coord, tmp_path, "off")
        start_streams(coord, s)
        with drop_messages(s.topic, 1.0, seed=3, coordinator=coord) as fault:
            installed = coord.installed_faults()
            assert all(fault.fault_id in ids for ids in installed.values()), installed
        assert_nothing_installed(coord)


def _hello(agent_id: str, pid: int, sid: str) -> bytes:
    return protocol.encode_local_frame({"hello": 1, "sid": sid, "agent": agent_id,
                                        "pid": pid})


def _closed_by_peer(sock: socket.socket, timeout: float) -> bool:
    sock.settimeout(timeout)
    try:
        return sock.recv(1) == b""
    except TimeoutError:
        return False
    except OSError:
        return True


def test_a_stranger_on_the_local_socket_is_refused_and_changes_nothing(
        faultplane: Coordinator, tmp_path: Path) -> None:
    s, agents, talker = connected_stream(faultplane, tmp_path, "strl")
    path, sid = str(local_of(faultplane).path), faultplane.session_id

    # Same uid, another pid: a hello naming the talker's agent with the talker's pid is
    # a lie the kernel sees through (closed); with its own pid it is kept, never routed.
    liar = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    liar.connect(path)
    liar.sendall(_hello(talker, s.talker.pid, sid))
    assert _closed_by_peer(liar, 10.0), "a hello claiming another pid was not refused"
    liar.close()
    impostor = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    impostor.connect(path)
    impostor.sendall(_hello(talker, os.getpid(), sid))
    # Half a frame, then gone; a frame announcing 2 GiB; garbage that is not JSON.
    half = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    half.connect(path)
    half.sendall(_hello(talker, os.getpid(), sid)[:7])
    half.close()
    huge = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    huge.connect(path)
    huge.sendall((2 ** 31).to_bytes(4, "big") + b"{")
    assert _closed_by_peer(huge, 10.0), "a frame over the size limit did not end it"
    huge.close()
    garbage = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    garbage.connect(path)
    garbage.sendall(b"\x00\x00\x00\x03}}}")
    assert _closed_by_peer(garbage, 10.0), "a frame that is not JSON did not end it"
    garbage.close()

    before = sent_counts(faultplane, agents)
    with drop_messages(s.topic, 1.0, seed=3) as fault:
        installed = faultplane.installed_faults()
        assert all(fault.fault_id in installed[a] for a in agents), installed
    after = sent_counts(faultplane, agents)
    assert all(after[a] == before[a] + 3 for a in agents), (before, after)
    assert not _closed_by_peer(impostor, 0.5), "the impostor's connection was closed"
    impostor.settimeout(0.5)
    with pytest.raises(TimeoutError):
        impostor.recv(1)  # nothing was ever routed to it
    impostor.close()
    assert_nothing_installed(faultplane)


def test_another_uid_cannot_reach_the_local_socket(faultplane: Coordinator) -> None:
    if os.getuid() != 0:
        pytest.skip("needs root to become another uid")
    path = str(local_of(faultplane).path)
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover (the child)
        os.close(read)
        try:
            os.setgid(65534)
            os.setuid(65534)
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                sock.connect(path)
                outcome = "connected"
            except PermissionError:
                outcome = "denied"
        except BaseException as exc:
            outcome = f"error {exc!r}"
        os.write(write, outcome.encode())
        os._exit(0)
    os.close(write)
    os.waitpid(pid, 0)
    with os.fdopen(read, "rb") as pipe:
        assert pipe.read() == b"denied"


def test_a_connection_that_breaks_mid_barrier_is_retried_over_zenoh(
        faultplane: Coordinator, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    s, agents, talker = connected_stream(faultplane, tmp_path, "brk")
    local = local_of(faultplane)
    send_frames = local.send_frames
    broken: list[str] = []

    def half_then_break(connections: Iterable[LocalConnection],
                        frame: bytes) -> list[LocalConnection]:
        rest = []
        for connection in connections:
            if connection.agent_id != talker or broken:
                rest.append(connection)
                continue
            # Half of the install reaches the talker's agent, then the connection ends.
            connection.sock.sendall(frame[: len(frame) // 2])
            connection.sock.shutdown(socket.SHUT_RDWR)
            broken.append(connection.agent_id)
        return send_frames(rest, frame)

    monkeypatch.setattr(local, "send_frames", half_then_break)
    started = time.monotonic()
    with drop_messages(s.topic, 1.0, seed=3) as fault:
        assert broken == [talker]
        assert time.monotonic() - started < faultplane.ack_timeout, "waited for the timeout"
        installed = faultplane.installed_faults()
        assert all(fault.fault_id in installed[a] for a in agents), installed
        # The agent reconnects while the coordinator is there; the removal goes locally.
        wait_connected(faultplane, {talker})
        sent = local.commands_sent(talker)
    assert local.commands_sent(talker) == sent + 1
    assert_nothing_installed(faultplane)
    s.assert_intact_after(time.time_ns())


def all_threads_stopped(pid: int) -> bool:
    """Whether every thread of ``pid`` is in the stopped state (``T`` in its stat)."""
    states = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/stat") as stat:
                states.append(stat.read().rsplit(")", 1)[1].split()[0])
        except OSError:
            continue  # ended meanwhile
    return bool(states) and all(state in ("T", "t") for state in states)


def test_an_agent_killed_mid_command_is_reported_lost(
        faultplane: Coordinator, tmp_path: Path) -> None:
    s, _, talker = connected_stream(faultplane, tmp_path, "kil")
    local = local_of(faultplane)
    with drop_messages(s.topic, 1.0, seed=3):
        # Stopped (not by pause_node: the coordinator does not know), then killed while
        # the removal waits for its ack on the socket.
        os.kill(s.talker.pid, signal.SIGSTOP)
        # Every thread stopped before the removal is sent (a signal is taken by each
        # thread on its way back to user space: one still running could answer it).
        wait_until(lambda: all_threads_stopped(s.talker.pid), 10, "the talker stopped")
        sent = local.commands_sent(talker)
        killer = threading.Thread(target=lambda: (
            wait_until(lambda: local.commands_sent(talker) > sent, 30,
                       "the removal sent to the stopped talker"),
            os.kill(s.talker.pid, signal.SIGKILL)))
        killer.start()
        started = time.monotonic()
    killer.join(30)
    assert time.monotonic() - started < faultplane.ack_timeout, "waited for the timeout"
    assert talker in faultplane.control.lost_agents()
    assert_nothing_installed(faultplane)


FORKER = """
import json, os, sys, time
import rclpy, faultplane_agent
from std_msgs.msg import String
ready, fork_now, out = sys.argv[1:4]
rclpy.init()
node = rclpy.create_node("local_forker")
pub = node.create_publisher(String, "/local_fork", 10)
agent = faultplane_agent.current()
while not os.path.exists(fork_now):
    rclpy.spin_once(node, timeout_sec=0.02)
    pub.publish(String(data="x"))
pid = os.fork()
if pid == 0:
    # The parent's connection stays the parent's: the child's client is dormant.
    dormant = agent.local_commands is not None and agent.session.dormant
    open(out + ".child.tmp", "w").write(json.dumps({"dormant": dormant}))
    os.replace(out + ".child.tmp", out + ".child")  # whole when it appears
    time.sleep(60)
    os._exit(0)
open(out + ".tmp", "w").write(json.dumps({"child": pid}))
os.replace(out + ".tmp", out)  # whole when it appears: the test reads it then
try:
    while True:
        rclpy.spin_once(node, timeout_sec=0.02)
        pub.publish(String(data="x"))
finally:
    os.kill(pid, 9)
"""


def test_a_forked_child_does_not_use_its_parents_local_connection(
        faultplane: Coordinator, tmp_path: Path) -> None:
    script = tmp_path / "forker.py"
    script.write_text(textwrap.dedent(FORKER))
    ready, fork_now, out = tmp_path / "ready", tmp_path / "fork", tmp_path / "out.json"
    forker = faultplane.spawn([PYTHON, str(script), str(ready), str(fork_now), str(out)])
    faultplane.wait_for(["/local_forker"], timeout=30)
    wait_until(lambda: faultplane.graph.publishers("/local_fork"), 30,
               "the forker's publisher on the graph")
    agent = agent_of(faultplane, forker.pid)
    wait_connected(faultplane, {agent})
    fork_now.touch()
    child = wait_until(lambda: out.exists() and json.loads(out.read_text())["child"], 30,
                       "the forker's child")
    child_report = Path(str(out) + ".child")
    wait_until(child_report.exists, 30, "the child's report")
    assert json.loads(child_report.read_text()) == {"dormant": True}
    local = local_of(faultplane)
    for _ in range(2):  # commands go to the parent, on its connection, and it answers
        sent = local.commands_sent(agent)
        with drop_messages("/local_fork", 1.0, seed=3) as fault:
            assert fault.fault_id in faultplane.installed_faults()[agent]
        assert local.commands_sent(agent) == sent + 3
    assert agent in local.connected_agents()
    assert child not in {a.pid for a in faultplane.agents()}
    assert_nothing_installed(faultplane)
    # The parent dies, the child lives on: the connection ends with the parent (the
    # child closed its copy of the descriptor), so nothing is routed to a dead end.
    try:
        os.kill(forker.pid, signal.SIGKILL)
        wait_until(lambda: agent not in local.connected_agents(), 10,
                   "the dead parent's connection closed although its child lives")
    finally:
        os.kill(child, signal.SIGKILL)



def test_a_process_started_by_faultplane_run_takes_its_commands_locally(
        faultplane: Coordinator, tmp_path: Path) -> None:
    session_file = faultplane.run_dir / "session.json"
    assert json.loads(session_file.read_text())["command_socket"] == str(
        local_of(faultplane).path)
    proc = subprocess.Popen([FAULTPLANE, "run", "--session-file", str(session_file), "--",
                             PYTHON, node_script("talker.py"), "--name", "local_run_talker",
                             "--topic", "/local_run"], env=shell_env())
    try:
        faultplane.wait_for(["/local_run_talker"], timeout=30)
        agent = agent_of(faultplane, proc.pid)
        wait_connected(faultplane, {agent})
        wait_until(lambda: faultplane.graph.publishers("/local_run"), 30,
                   "the run talker's publisher on the graph")
        sent = local_of(faultplane).commands_sent(agent)
        with drop_messages("/local_run", 1.0) as fault:
            assert fault.fault_id in faultplane.installed_faults()[agent]
        assert local_of(faultplane).commands_sent(agent) == sent + 3
    finally:
        proc.terminate()
        proc.wait(30)
