"""pause_node with real node processes: SIGSTOP/SIGCONT, silence, faults across a pause,
kill of a paused node, the guardian's resume after the test process dies."""

from __future__ import annotations

import json
import os
import signal
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import psutil
import pytest

from faultplane import (
    Coordinator,
    NodePausedHandle,
    corrupt_topic,
    drop_messages,
    kill_node,
    mcap_capture,
    pause_node,
)
from faultplane.launcher import ChildProcess
from faultplane.processes import AmbiguousNodeError
from tests.detached import detached_processes
from tests.helpers import PYTHON, node_script, wait_until

pytestmark = pytest.mark.system

TOPIC = "/pz"
TALKER = "/pz_talker"
LEASE_S = 1.0  # the Zenoh lease of every peer (zenoh_link)


@dataclass
class Msg:
    seq: int
    pub_ns: int
    marks: str


class Listener:
    """A listener.py's file, parsed: ``<seq>[marks]:<publish ns> <receive ns>``."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def msgs(self) -> list[Msg]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            data = line.split(" ", 1)[0]
            head, _, stamp = data.partition(":")
            ns, *marks = stamp.split("+")  # corrupt_topic below appends "+<mark>"
            if head.isdigit() and ns.isdigit():
                out.append(Msg(int(head), int(ns), "".join(marks)))
        return out

    def after(self, t: float) -> list[Msg]:
        return [m for m in self.msgs() if m.pub_ns > t * 1e9]


@dataclass
class Graph:
    talker: ChildProcess
    listeners: dict[str, Listener]  # "agent", "no agent"


@pytest.fixture(scope="module")
def graph(faultplane_module: Coordinator, tmp_path_factory: pytest.TempPathFactory
          ) -> Iterator[Graph]:
    coord = faultplane_module
    out = tmp_path_factory.mktemp("pause")
    listeners = {"agent": Listener(out / "agent.txt"), "no agent": Listener(out / "plain.txt")}
    for i, (kind, listener) in enumerate(listeners.items()):
        coord.spawn([PYTHON, node_script("listener.py"), "--out", str(listener.path),
                     "--topic", TOPIC, "--name", f"pz_listener{i}"], agent=kind == "agent")
    talker = coord.spawn([PYTHON, node_script("talker.py"), "--topic", TOPIC, "--rate", "50",
                          "--stamp", "--name", "pz_talker", "--wait-subscribers", "2"])
    coord.wait_for([TALKER, "/pz_listener0"], timeout=60)
    for kind, listener in listeners.items():
        wait_until(partial(lambda tail: len(tail.msgs()) > 5, listener), 30,
                   f"messages at the listener with {kind}")
    yield Graph(talker, listeners)


def quiet_for(graph: Graph, since: float, window: float) -> bool:
    """True if no listener received a message published after ``since`` within ``window``
    seconds (returns False as soon as one does)."""
    deadline = time.monotonic() + window
    while time.monotonic() < deadline:
        if any(listener.after(since) for listener in graph.listeners.values()):
            return False
        time.sleep(0.02)
    return True


def flowing_after(graph: Graph, t: float, what: str, count: int = 5) -> dict[str, list[Msg]]:
    for kind, listener in graph.listeners.items():
        wait_until(partial(lambda tail: len(tail.after(t)) >= count, listener), 15,
                   f"{count} messages published after {what} at the listener with {kind}")
    return {kind: listener.after(t) for kind, listener in graph.listeners.items()}


def test_pause_stops_the_process_and_silences_its_topic_everywhere(
        faultplane_module: Coordinator, graph: Graph, tmp_path: Path) -> None:
    coord = faultplane_module
    events: list[dict[str, Any]] = []
    coord.add_event_listener(events.append)
    proc = psutil.Process(graph.talker.pid)
    with mcap_capture(tmp_path / "pz.mcap", topics=[TOPIC]) as cap, \
            pause_node(TALKER) as handle:
        assert isinstance(handle, NodePausedHandle)
        assert handle.pid == graph.talker.pid and handle.hosted_nodes == [TALKER]
        assert handle.paused and handle.paused_at is not None and handle.resumed_at is None
        assert proc.status() == psutil.STATUS_STOPPED
        cpu_before = proc.cpu_times()
        # Loopback delivery of what was sent before the stop takes milliseconds.
        assert quiet_for(graph, handle.paused_at, 1.5), "a message published during the pause"
        cpu_after = proc.cpu_times()
        assert (cpu_after.user, cpu_after.system) == (cpu_before.user, cpu_before.system)
    coord.remove_event_listener(events.append)
    assert not handle.paused and handle.resumed_at is not None
    assert proc.status() != psutil.STATUS_STOPPED
    flowing_after(graph, handle.resumed_at, "the resume")
    # CPU time counts in clock ticks (10 ms): a light talker may need a moment for one.
    wait_until(lambda: sum(proc.cpu_times()[:2]) > cpu_after.user + cpu_after.system, 15,
               "the talker's CPU time to advance after the resume")
    names = [e["event"] for e in events if e["event"].startswith("node_")]
    assert names == ["node_pause", "node_resume"]
    assert events[-1]["pid"] == handle.pid and events[-1]["resynced"] is True
    assert [e["event"] for e in cap.events if e["event"].startswith("node_")] == names


def add_mark(mark: str) -> Any:
    def mutate(msg: Any) -> Any:
        return type(msg)(data=msg.data + mark)
    return mutate


@pytest.mark.parametrize("past_the_lease", [False, True], ids=["shorter", "longer"])
def test_faults_across_a_pause_converge_at_resume(
        faultplane_module: Coordinator, graph: Graph, past_the_lease: bool) -> None:
    """Publisher placement (the talker has an agent): every fault sits in the paused
    process. Ended during the pause: never applied after it; opened: applied after it."""
    coord = faultplane_module
    start = time.time()
    before = corrupt_topic(TOPIC, add_mark("+B"))
    with before:
        wait_until(lambda: [m for kind in graph.listeners for m in graph.listeners[kind].after(
            start) if "B" in m.marks], 15, "messages marked by the fault open before the pause")
        with pause_node(TALKER) as handle:
            if past_the_lease:
                wait_until(lambda: handle.lease_expired, 10,
                           "the paused agent's lease to expire (agent_lost)")
            before.__exit__(None, None, None)  # ends during the pause
            entered = time.monotonic()
            with drop_messages(TOPIC, 1.0) as dropped:
                pass  # opened and closed during the pause
            during = corrupt_topic(TOPIC, add_mark("+D"))
            during.__enter__()  # opened during the pause, open at its end
            barriers_s = time.monotonic() - entered
            assert handle.agent_id not in {a["agent"] for a in dropped.agents}
            if not past_the_lease:
                assert not handle.lease_expired, "the short pause outlived the lease"
        exited = time.time()
    try:
        assert handle.resynced
        assert barriers_s < coord.fault_set.ack_timeout, "a barrier waited for the paused agent"
        got = flowing_after(graph, exited, "the pause block's exit", count=10)
        for kind, msgs in got.items():
            assert all("D" in m.marks and "B" not in m.marks for m in msgs), (kind, msgs[:3])
        after_resume = {k: [m for m in v.msgs() if m.pub_ns > (handle.resumed_at or 0) * 1e9]
                        for k, v in graph.listeners.items()}
        for kind, msgs in after_resume.items():
            seqs = [m.seq for m in msgs]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), (
                f"the drop that ended during the pause was applied at {kind}: {seqs[:20]}")
    finally:
        during.__exit__(None, None, None)
    assert all(not ids for ids in coord.installed_faults().values())


def test_killing_a_paused_node(faultplane_module: Coordinator, tmp_path: Path) -> None:
    coord = faultplane_module
    child = coord.spawn([PYTHON, node_script("talker.py"), "--topic", "/pk", "--rate", "5",
                         "--name", "pk_talker"])
    coord.wait_for(["/pk_talker"], timeout=60)
    with mcap_capture(tmp_path / "pk.mcap", topics=["/pk"]) as cap:
        with pause_node("/pk_talker") as paused:
            with kill_node("/pk_talker", wait_for_exit=3.0) as killed:
                assert killed.exited_at is not None and killed.returncode is not None
            assert not child.is_running()
    assert paused.resumed_at is None and not paused.resynced
    timeline = [e["event"] for e in cap.events if str(e["event"]).startswith("node_")]
    assert timeline == ["node_pause", "node_kill", "node_exit"]  # no resume: it is gone


def test_bad_input_leaves_nothing(faultplane_module: Coordinator, graph: Graph) -> None:
    with pytest.raises(ValueError, match="node"):
        pause_node("no_slash")
    with pytest.raises(TypeError):
        pause_node(7)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="coordinator"):
        pause_node(TALKER, coordinator="run")  # type: ignore[arg-type]
    with pytest.raises(LookupError, match="not on the ROS graph"), pause_node("/nobody"):
        pytest.fail("the block must not run")
    assert psutil.Process(graph.talker.pid).status() != psutil.STATUS_STOPPED


def test_two_processes_with_the_name_are_ambiguous(faultplane_module: Coordinator) -> None:
    coord = faultplane_module
    twins = [coord.spawn([PYTHON, node_script("talker.py"), "--topic", "/pt", "--rate", "5",
                          "--name", "pt_twin"]) for _ in range(2)]
    wait_until(lambda: sum("/pt_twin" in a.nodes for a in coord.agents()) == 2, 60,
               "both twins' agents")
    with pytest.raises(AmbiguousNodeError) as ambiguous, pause_node("/pt_twin"):
        pytest.fail("the block must not run")
    assert {c.pid for c in ambiguous.value.candidates} == {t.pid for t in twins}
    for twin in twins:
        assert psutil.Process(twin.pid).status() != psutil.STATUS_STOPPED
        twin.process.terminate()


# A coordinator in its own process that pauses a node it did not start, then waits.
COORDINATOR_PROCESS = textwrap.dedent("""
    import pathlib, sys, threading, time
    from faultplane import Coordinator, pause_node
    run = pathlib.Path(sys.argv[1])
    coord = Coordinator(run_dir=run, in_process_agent=False).start()
    (run / "ready").write_text("1")
    deadline = time.monotonic() + 60
    while "/pg_talker" not in coord.graph.node_names() and time.monotonic() < deadline:
        time.sleep(0.1)
    with pause_node("/pg_talker", coordinator=coord) as handle:
        (run / "paused").write_text(str(handle.pid))
        threading.Event().wait()
""")


def test_test_process_sigkilled_during_a_pause_the_guardian_resumes_the_node(
        tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    script = tmp_path / "coordinator_process.py"
    script.write_text(COORDINATOR_PROCESS)
    # Ended and reaped however the test ends, their Fast DDS files removed after (the
    # coordinator, SIGKILLed, does not).
    with detached_processes(tmp_path) as detached:
        coordinator = detached.popen([PYTHON, str(script), str(run_dir)], "coordinator")
        wait_until((run_dir / "ready").exists, 60, "the coordinator process to start")
        session = json.loads((run_dir / "session.json").read_text())
        env = {k: v for k, v in os.environ.items() if not k.startswith("FAULTPLANE_")}
        env.update(ROS_DOMAIN_ID=str(session["domain_id"]),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        # Not started by faultplane and without an agent: found by its command line.
        talker = detached.popen([PYTHON, node_script("talker.py"), "--topic", "/pg",
                                 "--rate", "20", "--ros-args", "-r", "__node:=pg_talker"],
                                "pg_talker", env)
        proc = psutil.Process(talker.pid)
        paused = run_dir / "paused"
        wait_until(lambda: paused.exists() or coordinator.poll() is not None, 60,
                   "the coordinator process to pause /pg_talker")
        assert coordinator.poll() is None, (tmp_path / "coordinator.log").read_text()[-2000:]
        assert int(paused.read_text()) == talker.pid
        assert proc.status() == psutil.STATUS_STOPPED
        coordinator.send_signal(signal.SIGKILL)
        coordinator.wait(10)
        killed = time.monotonic()
        wait_until(lambda: proc.status() != psutil.STATUS_STOPPED, 5,
                   "the guardian to resume the paused talker")
        resumed_s = time.monotonic() - killed
        assert resumed_s <= 1.0, f"resumed {resumed_s:.2f} s after the SIGKILL"
        assert talker.poll() is None, "the guardian must resume, not end, a foreign process"


def test_a_coordinator_stopped_inside_a_pause_continues_and_ends_the_node() -> None:
    with Coordinator() as coord:
        child = coord.spawn([PYTHON, node_script("talker.py"), "--topic", "/ps", "--rate", "5",
                             "--name", "ps_talker"])
        coord.wait_for(["/ps_talker"], timeout=60)
        with pause_node("/ps_talker") as paused:
            coord.stop()
        assert not child.is_running()
        # Continued before the teardown's SIGINT, it ends on that (not on the SIGKILL 5 s on).
        assert child.returncode is not None and child.returncode >= 0, child.returncode
        assert paused.resumed_at is None
