"""kill_node with real node processes: signals, exits, lookups, respawns."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import psutil
import pytest

from faultplane import Coordinator, NodeKilledHandle, drop_messages, kill_node
from faultplane.processes import AmbiguousNodeError
from tests.helpers import PYTHON, node_script, wait_until

pytestmark = pytest.mark.system

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)


# Two nodes in one process, as in a component container.
CONTAINER = textwrap.dedent("""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    rclpy.init()
    executor = SingleThreadedExecutor()
    for name in ("comp_a", "comp_b"):
        executor.add_node(rclpy.create_node(name))
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
""")

# A watchdog outside faultplane: restarts its command whenever it exits.
WATCHDOG = textwrap.dedent("""
    import subprocess, sys, time
    while True:
        subprocess.run(sys.argv[1:])
        time.sleep(0.3)
""")


def talker(node: str, *extra: str) -> list[str]:
    """A plain rclpy talker (examples/nodes/talker.py) named by a ``__node`` remap."""
    return [PYTHON, node_script("talker.py"), "--rate", "5", "--topic", f"/{node}_chatter",
            *extra, "--ros-args", "-r", f"__node:={node}"]


def record_events(coord: Coordinator) -> list[dict[str, Any]]:
    events: list[dict[str, Any]] = []
    coord.add_event_listener(events.append)
    return events


def node_events(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [e for e in list(events) if str(e.get("event", "")).startswith("node_")]


def hosted_by_an_agent(coord: Coordinator, name: str) -> bool:
    return any(name in a.nodes for a in coord.agents())


def test_sigterm_kills_a_plain_rclpy_node(faultplane: Coordinator) -> None:
    child = faultplane.spawn(talker("victim"))
    faultplane.wait_for(["/victim"], timeout=30)
    pid = child.pid
    events = record_events(faultplane)
    with kill_node("/victim") as handle:
        assert isinstance(handle, NodeKilledHandle)
        assert handle.pid == pid
        assert handle.signal == signal.SIGTERM
        assert handle.source == "agent"
        assert handle.hosted_nodes == ["/victim"] and not handle.whole_process
        assert not child.is_running() and not psutil.pid_exists(pid)
        assert handle.returncode == child.returncode
        assert handle.started_at is not None and handle.exited_at is not None
        assert handle.started_at <= handle.exited_at
        wait_until(lambda: "/victim" not in faultplane.graph.node_names(), 15,
                   "the graph to drop /victim")
        assert handle.active and not handle.respawned
    assert not handle.active and not handle.respawned and handle.respawn_latency is None
    kill, exit_ = node_events(events)
    assert kill["event"] == "node_kill" and kill["pid"] == pid and kill["name"] == "/victim"
    assert kill["signal"] == signal.SIGTERM and kill["time"] == handle.started_at
    assert exit_["event"] == "node_exit" and exit_["pid"] == pid
    assert exit_["returncode"] == child.returncode


def test_lookup_failures_signal_nothing(faultplane: Coordinator) -> None:
    bystander = faultplane.spawn(talker("bystander"))
    twins = [faultplane.spawn(talker("twin"), name=f"twin{i}") for i in (1, 2)]
    faultplane.wait_for(["/bystander", "/twin"], timeout=30)
    wait_until(lambda: {a.pid for a in faultplane.agents() if "/twin" in a.nodes}
               == {t.pid for t in twins}, 30, "both twins' agents")
    events = record_events(faultplane)

    with pytest.raises(LookupError) as missing, kill_node("/no_such_node",
                                                          discovery_timeout=0.5):
        pytest.fail("the block must not run")
    message = str(missing.value)
    assert "/no_such_node" in message and "/bystander" in message and "/twin" in message

    with pytest.raises(AmbiguousNodeError) as ambiguous, kill_node("/twin"):
        pytest.fail("the block must not run")
    assert {c.pid for c in ambiguous.value.candidates} == {t.pid for t in twins}
    for twin in twins:
        assert f"pid {twin.pid}" in str(ambiguous.value)

    for child in (bystander, *twins):
        assert child.is_running() and child.restarts == 0
    assert node_events(events) == []


def test_node_ignoring_sigterm_is_an_error_and_still_torn_down() -> None:
    with Coordinator() as coord:
        stubborn = coord.spawn(talker("stubborn", "--ignore-sigterm"))
        escalated = coord.spawn(talker("escalated", "--ignore-sigterm"))
        coord.wait_for(["/stubborn", "/escalated"], timeout=30)
        started = time.monotonic()
        with pytest.raises(RuntimeError) as info, kill_node("/stubborn", wait_for_exit=1.0,
                                                            coordinator=coord):
            pytest.fail("the block must not run")
        assert time.monotonic() - started >= 1.0
        message = str(info.value)
        assert f"pid {stubborn.pid}" in message and "SIGTERM" in message
        assert "status" in message and "escalate=True" in message
        assert stubborn.is_running(), "kill_node must not escalate on its own"

        with kill_node("/escalated", wait_for_exit=0.5, escalate=True,
                       coordinator=coord) as handle:
            assert handle.escalated and handle.pid == escalated.pid
            assert handle.returncode == -signal.SIGKILL
            assert handle.exit_signal == signal.SIGKILL
        stubborn_pid = stubborn.pid
    assert not psutil.pid_exists(stubborn_pid), "the stubborn node survived teardown"
    assert stubborn.returncode is not None


def test_node_without_an_agent_is_found_and_killed(faultplane: Coordinator) -> None:
    spawned = faultplane.spawn(talker("bare_spawned"), agent=False)
    proc = subprocess.Popen(talker("bare_popen"), env=faultplane.env(agent=False),
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        faultplane.wait_for_graph(["/bare_spawned", "/bare_popen"], timeout=30)
        agent_pids = {a.pid for a in faultplane.agents()}
        assert spawned.pid not in agent_pids and proc.pid not in agent_pids

        with kill_node("/bare_spawned") as handle:
            assert handle.source == "child" and handle.pid == spawned.pid
            assert not spawned.is_running()
            assert handle.returncode == spawned.returncode

        # Not a coordinator child and no agent: only the psutil scan can find it.
        with kill_node("/bare_popen", signal.SIGINT) as handle:
            assert handle.source == "cmdline" and handle.pid == proc.pid
            assert handle.hosted_nodes == ["/bare_popen"]
            assert handle.returncode is not None  # our child: read, not reaped
            assert psutil.Process(proc.pid).status() == psutil.STATUS_ZOMBIE
        assert proc.wait(10) == handle.returncode  # the test reaps its own child
        assert not psutil.pid_exists(proc.pid)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_respawning_child_comes_back(faultplane: Coordinator) -> None:
    child = faultplane.spawn(talker("phoenix"), respawn=True, respawn_delay=0.5)
    faultplane.wait_for(["/phoenix"], timeout=30)
    events = record_events(faultplane)
    first = child.pid

    # Default: the node must stay down, so the respawn fails the block at exit.
    with pytest.raises(AssertionError) as info, kill_node("/phoenix") as handle:
        wait_until(lambda: handle.respawn_latency is not None, 30, "the respawn of /phoenix")
        assert handle.respawned and handle.pid == first
        assert handle.respawned_pid == child.pid != first
        assert handle.respawn_evidence in ("child", "agent")
        assert handle.respawn_visibility in ("agent", "graph")  # whichever saw it first
        assert handle.respawn_latency is not None
        assert 0.5 <= handle.respawn_latency < 30  # respawn_delay, then a node start
    message = str(info.value)
    assert "came back" in message and f"pid {handle.respawned_pid}" in message

    # expect_respawn=True passes; the new run gets the agent and the active faults.
    faultplane.wait_for(["/phoenix"], timeout=30)  # on the graph too, not only its agent
    with drop_messages("/phoenix_chatter", 0.0) as fault:
        second = child.pid
        with kill_node("/phoenix", signal.SIGKILL, expect_respawn=True) as again:
            pass
        assert again.returncode == -signal.SIGKILL
        assert again.respawned and again.respawned_pid == child.pid != second
        assert again.respawn_latency is not None and again.respawn_latency >= 0.5
        wait_until(lambda: any(a.pid == again.respawned_pid
                               and any(f.get("fault_id") == fault.fault_id for f in a.faults)
                               for a in faultplane.agents()), 15,
                   "the respawned agent to report the active drop fault")

    kinds = [(e["event"], e["pid"]) for e in node_events(events)]
    assert kinds == [("node_kill", first), ("node_exit", first),
                     ("node_respawn", handle.respawned_pid), ("node_kill", second),
                     ("node_exit", second), ("node_respawn", again.respawned_pid)]
    respawn = node_events(events)[2]
    assert respawn["latency"] == handle.respawn_latency and respawn["old_pid"] == first


def test_respawn_without_an_agent_is_seen_despite_the_stale_graph_entry(
        faultplane: Coordinator) -> None:
    child = faultplane.spawn(talker("lazarus"), agent=False, respawn=True, respawn_delay=0.2)
    faultplane.wait_for_graph(["/lazarus"], timeout=30)
    first = child.pid
    # SIGKILL: the old entry stays on the graph (lease), so it is no evidence of life.
    with kill_node("/lazarus", signal.SIGKILL, expect_respawn=True) as handle:
        pass
    assert handle.respawned and handle.respawned_pid == child.pid != first
    assert handle.respawn_evidence in ("child", "psutil")
    assert handle.respawn_visibility == "graph"
    assert handle.respawn_latency is not None and handle.respawn_latency >= 0.2


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_sigint_and_sigkill(faultplane: Coordinator, sig: signal.Signals) -> None:
    name = f"victim_{sig.name.lower()}"
    child = faultplane.spawn(talker(name))
    faultplane.wait_for([f"/{name}"], timeout=30)
    pid = child.pid
    with kill_node(f"/{name}", sig) as handle:
        assert handle.pid == pid and handle.signal == sig
        assert not psutil.pid_exists(pid)
        assert handle.returncode == child.returncode
        if sig == signal.SIGKILL:
            assert handle.returncode == -signal.SIGKILL
            assert handle.exit_signal == signal.SIGKILL
        else:
            assert handle.returncode in (0, -signal.SIGINT)
        wait_until(lambda: not hosted_by_an_agent(faultplane, f"/{name}"), 15,
                   "the agent of the killed node to be gone")
    assert not handle.respawned


def test_expect_respawn_fails_if_the_node_stays_down(faultplane: Coordinator) -> None:
    faultplane.spawn(talker("lazybones"))
    faultplane.wait_for(["/lazybones"], timeout=30)
    with pytest.raises(AssertionError, match="did not come back"), kill_node(
            "/lazybones", expect_respawn=True, respawn_timeout=1.0) as handle:
        pass
    assert not handle.respawned


def test_a_component_container_is_signalled_as_a_whole(faultplane: Coordinator,
                                                        tmp_path: Path) -> None:
    script = tmp_path / "container.py"
    script.write_text(CONTAINER)
    child = faultplane.spawn([PYTHON, str(script)])
    faultplane.wait_for(["/comp_a", "/comp_b"], timeout=30)
    with kill_node("/comp_a") as handle:
        assert handle.pid == child.pid and handle.whole_process
        assert sorted(handle.hosted_nodes) == ["/comp_a", "/comp_b"]
        assert not child.is_running()


def test_a_watchdog_outside_the_coordinator_brings_the_node_back(
        faultplane: Coordinator, tmp_path: Path) -> None:
    script = tmp_path / "watchdog.py"
    script.write_text(WATCHDOG)
    watchdog = subprocess.Popen([PYTHON, str(script), *talker("revenant")],
                                env=faultplane.env(agent=False), start_new_session=True,
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
    try:
        faultplane.wait_for_graph(["/revenant"], timeout=30)
        with kill_node("/revenant", expect_respawn=True) as handle:
            # The watchdog's command line names the node too: the node is in its child.
            assert handle.source == "cmdline" and handle.pid != watchdog.pid
            assert handle.returncode is None  # not our child: its parent reaped it
        assert handle.respawned and handle.respawn_evidence == "psutil"
        assert handle.respawn_visibility == "graph" and handle.respawn_latency is not None
        assert handle.respawned_pid is not None
        assert psutil.Process(handle.respawned_pid).ppid() == watchdog.pid
    finally:
        os.killpg(watchdog.pid, signal.SIGKILL)
        watchdog.wait(10)


def test_a_node_of_the_test_process_itself_is_refused(faultplane: Coordinator) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("in_test_process", context=context)
    try:
        faultplane.wait_for(["/in_test_process"], timeout=30)
        with pytest.raises(RuntimeError, match=r"this \(test\) process"), kill_node(
                "/in_test_process"):
            pytest.fail("the block must not run")
    finally:
        node.destroy_node()
        context.try_shutdown()


@pytest.mark.parametrize("agent", [True, False], ids=["agent", "no-agent"])
def test_a_child_the_test_started_itself_keeps_its_exit_status(faultplane: Coordinator,
                                                              agent: bool) -> None:
    """kill_node must not reap a ``subprocess.Popen`` child: its status is the test's."""
    name = f"own_popen_{'agent' if agent else 'bare'}"
    proc = subprocess.Popen(talker(name), env=faultplane.env(agent=agent),
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        if agent:
            faultplane.wait_for([f"/{name}"], timeout=30)
        else:
            faultplane.wait_for_graph([f"/{name}"], timeout=30)
        with kill_node(f"/{name}", signal.SIGKILL) as handle:
            assert handle.pid == proc.pid
        assert handle.returncode == -signal.SIGKILL
        assert proc.wait(10) == -signal.SIGKILL, "kill_node reaped the test's own child"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_an_exit_interrupted_while_waiting_for_the_respawn_leaves_no_watch(
        faultplane: Coordinator) -> None:
    from tests.system.test_reliability import interrupt_when

    faultplane.spawn(talker("never_back"))
    faultplane.wait_for(["/never_back"], timeout=30)
    leaving = threading.Event()
    with interrupt_when(leaving.is_set, signal.SIGINT, "the end of the block"), \
            pytest.raises(KeyboardInterrupt):
        with kill_node("/never_back", expect_respawn=True, respawn_timeout=30) as handle:
            leaving.set()  # the exit now waits up to 30 s for a respawn that never comes
    watches = [t.name for t in threading.enumerate() if t.name.startswith("faultplane-respawn")]
    assert not watches, f"respawn watches still running: {watches}"
    assert not handle.active


# Hosts /<base> on its first run, /<base>_v2 on every later one (runs counted in a file).
SHIFTY = textwrap.dedent("""
    import pathlib, sys
    import rclpy
    from rclpy.executors import ExternalShutdownException
    runs, base = pathlib.Path(sys.argv[1]), sys.argv[2]
    n = int(runs.read_text()) + 1 if runs.exists() else 1
    runs.write_text(str(n))
    rclpy.init()
    node = rclpy.create_node(base if n == 1 else f"{base}_v2")
    # Says it spins: rclpy can miss a SIGTERM that comes before its executor waits.
    node.create_timer(0.05, pathlib.Path(f"{runs}.spinning").touch)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
""")


@pytest.mark.parametrize("sig, agent", [(signal.SIGKILL, True), (signal.SIGKILL, False),
                                        (signal.SIGTERM, True)],
                         ids=["SIGKILL-agent", "SIGKILL-no-agent", "SIGTERM-agent"])
def test_a_respawn_that_hosts_another_node_is_not_the_node_back(
        faultplane: Coordinator, tmp_path: Path, agent: bool, sig: signal.Signals) -> None:
    script = tmp_path / "shifty.py"
    script.write_text(SHIFTY)
    children = {}
    for base in ("driver", "pilot"):
        # Without an agent only a command line names a node: a remap that applies to the
        # first run's node alone (node-specific), so every run's command line names it.
        children[base] = faultplane.spawn(
            [PYTHON, str(script), str(tmp_path / f"{base}.runs"), base, "--ros-args", "-r",
             f"{base}:__node:={base}"], respawn=True, respawn_delay=0.2, agent=agent)
    if agent:
        faultplane.wait_for(["/driver", "/pilot"], timeout=30)
    else:
        faultplane.wait_for_graph(["/driver", "/pilot"], timeout=30)
    for base in ("driver", "pilot"):
        wait_until((tmp_path / f"{base}.runs.spinning").exists, 30, f"/{base} to spin")
    first = children["driver"].pid
    with pytest.raises(AssertionError, match="did not come back") as info, kill_node(
            "/driver", sig, expect_respawn=True, respawn_timeout=3) as handle:
        # The supervisor restarts it at once; the new run hosts /driver_v2.
        faultplane.wait_for_graph(["/driver_v2"], timeout=30)
    assert children["driver"].pid != first and not handle.respawned
    assert "/driver_v2" in str(info.value), info.value
    # Without expect_respawn: the node stayed down, so no error.
    with kill_node("/pilot", sig) as stays:
        faultplane.wait_for_graph(["/pilot_v2"], timeout=30)
    assert not stays.respawned and children["pilot"].restarts == 1


def test_a_node_of_the_test_process_without_its_agent_is_refused_too() -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    with Coordinator(in_process_agent=False) as coord:
        context = Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("in_test_bare", context=context)
        try:
            coord.wait_for_graph(["/in_test_bare"], timeout=30)
            with pytest.raises(RuntimeError, match=r"this \(test\) process"), kill_node(
                    "/in_test_bare", coordinator=coord, discovery_timeout=10):
                pytest.fail("the block must not run")
        finally:
            node.destroy_node()
            context.try_shutdown()
