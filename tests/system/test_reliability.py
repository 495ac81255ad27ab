"""The fault injector must never be the fault: bad input, a faulty control plane, load.

Every test here backs a row of docs/reliability.md. The helpers (stamped streams, the
link proxy, a stranger's Zenoh session) are shared with test_security.py, test_fuzz.py
and test_soak.py.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

import faultplane_agent
from faultplane import (
    ChildProcess,
    Coordinator,
    FaultLimitError,
    RemoteMutatorError,
    corrupt_topic,
    delay_messages,
    drop_messages,
    drop_requests,
    duplicate_messages,
    limit_bandwidth,
    limit_rate,
    ramp,
    reorder_messages,
    steps,
)
from faultplane.events import AgentLost, Event
from faultplane.faults.block import FaultBlock, FaultHandle
from faultplane.graph import poll_graph
from faultplane_agent import protocol
from tests.detached import detached_processes
from tests.helpers import PYTHON, node_script, received, wait_until

pytestmark = [pytest.mark.system, pytest.mark.adversarial]

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)


# ---------------------------------------------------------------------- streams


@dataclass(frozen=True)
class Msg:
    """One line of listener.py's output for a ``talker.py --stamp --prefix P`` stream."""

    prefix: str
    seq: int
    pub_ns: int
    marks: tuple[str, ...]
    recv_ns: int

    @property
    def latency_ms(self) -> float:
        return (self.recv_ns - self.pub_ns) / 1e6


def parse_line(line: str) -> Msg | None:
    """``P:n:pub_ns[+mark...] recv_ns`` (markers are what the tests' mutators append)."""
    try:
        data, recv = line.rsplit(" ", 1)
        head, *marks = data.split("+")
        prefix, seq, pub = head.split(":")
        return Msg(prefix, int(seq), int(pub), tuple(marks), int(recv))
    except ValueError:
        return None


class Tail:
    """Reads a growing line-per-record file incrementally (complete lines only)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._partial = b""
        self.lines: list[str] = []

    def poll(self) -> list[str]:
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self._offset)
                chunk = fh.read()
        except FileNotFoundError:
            return []
        self._offset += len(chunk)
        data = self._partial + chunk
        *complete, self._partial = data.split(b"\n")
        new = [line.decode(errors="replace") for line in complete if line.strip()]
        self.lines.extend(new)
        return new


class StampedTail(Tail):
    """A Tail of a stamped stream, parsed into :class:`Msg`."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.msgs: list[Msg] = []

    def poll(self) -> list[str]:
        new = super().poll()
        self.msgs.extend(m for m in map(parse_line, new) if m is not None)
        return new

    def after(self, t_ns: int) -> list[Msg]:
        """Messages published after ``t_ns`` (``time.time_ns()`` of this host)."""
        self.poll()
        return [m for m in self.msgs if m.pub_ns > t_ns]


# Children print every thread's Python stack on SIGABRT (see ``stacks``).
DIAGNOSTIC_ENV = {"PYTHONFAULTHANDLER": "1"}


def stacks(child: ChildProcess, native: bool = False) -> str:
    """Python (and with ``native``, gdb's) stacks of a (stuck) child, killed for it.

    gdb stops the process while it reads it: longer than the 1 s lease, so its link to
    the coordinator is gone afterwards.
    """
    out = ["running" if child.is_running() else f"exited with {child.returncode}"]
    with contextlib.suppress(Exception):
        import psutil

        conns = psutil.Process(child.pid).net_connections("tcp")
        out.append(f"tcp: {[(c.laddr, c.raddr, c.status) for c in conns]}")
    gdb = shutil.which("gdb")
    if native and gdb and child.is_running():
        with contextlib.suppress(subprocess.SubprocessError, OSError):
            out.append(subprocess.run([gdb, "-p", str(child.pid), "-batch", "-ex",
                                       "thread apply all bt 12"], capture_output=True,
                                      text=True, timeout=60).stdout[-12000:])
    if child.is_running():
        os.kill(child.pid, signal.SIGABRT)  # faulthandler: every thread's Python stack
        child.wait(10)
    out.append(child.log_tail(120))
    return "\n".join(out)


@contextlib.contextmanager
def diagnosed(*children: ChildProcess, state: Callable[[], str] = lambda: ""
              ) -> Iterator[None]:
    """On a failure inside, add ``state()`` and the stacks of ``children`` to its message."""
    try:
        yield
    except (AssertionError, pytest.fail.Exception) as exc:
        dumps = "\n".join(f"--- stacks of {c.name} (pid {c.pid}):\n{stacks(c)}"
                          for c in children)
        raise AssertionError(f"{exc}\n{state()}\n{dumps}") from exc


class Stream:
    """A stamped talker (``talker.py --stamp``) and its listeners, on one topic."""

    def __init__(self, coord: Coordinator, tmp: Path, name: str, *, rate: float = 200.0,
                 listeners: int = 1, talker_agent: bool = True,
                 endpoint: str | None = None) -> None:
        self.coord, self.name = coord, name
        self.topic = f"/{name}"
        self.talker_node = f"/{name}_talker"
        self.listener_nodes = [f"/{name}_listener{i}" for i in range(listeners)]
        self.tails = [StampedTail(tmp / f"{name}_listener{i}.txt") for i in range(listeners)]
        base = dict(os.environ, **DIAGNOSTIC_ENV)
        self.listeners = [coord.spawn([PYTHON, node_script("listener.py"), "--out",
                                       str(t.path), "--topic", self.topic, "--name", n[1:]],
                                      name=n[1:], env=base)
                          for t, n in zip(self.tails, self.listener_nodes, strict=True)]
        argv = [PYTHON, node_script("talker.py"), "--stamp", "--prefix", name, "--rate",
                str(rate), "--topic", self.topic, "--name", self.talker_node[1:],
                "--wait-subscribers", str(listeners)]
        if endpoint is None:
            self.talker = coord.spawn(argv, agent=talker_agent, name=self.talker_node[1:],
                                      env=base)
        else:  # the talker's agent dials ``endpoint`` (a proxy) instead of the coordinator
            env = coord.env(base)
            env[protocol.ENV_ENDPOINT] = endpoint
            self.talker = coord.launcher.spawn(argv, env, name=self.talker_node[1:])
        self.period_ms = 1000.0 / rate
        self.talker_agent = talker_agent

    @property
    def nodes(self) -> list[str]:
        """The nodes that have an agent."""
        return ([self.talker_node] if self.talker_agent else []) + self.listener_nodes

    def wait_flowing(self, timeout: float = 60.0) -> None:
        since = time.time_ns()
        for tail in self.tails:
            wait_until(lambda tail=tail: tail.after(since), timeout,
                       f"messages on {self.topic} in {tail.path.name}")

    def wait_after(self, t_ns: int, count: int, what: str, timeout: float = 20.0,
                   accept: Callable[[Msg], bool] = lambda m: True) -> list[list[Msg]]:
        """Wait until every listener has ``count`` accepted messages published after t_ns."""
        out = []
        for tail in self.tails:
            def enough(tail: StampedTail = tail) -> list[Msg]:
                got = [m for m in tail.after(t_ns) if accept(m)]
                return got if len(got) >= count else []
            out.append(wait_until(enough, timeout,
                                  f"{count} {what} on {self.topic} in {tail.path.name}"))
        return out

    def assert_intact_after(self, t_ns: int, count: int = 20, timeout: float = 20.0,
                            max_latency_ms: float | None = None) -> None:
        """Everything published after ``t_ns`` arrives: consecutive, unmarked, in order."""
        for tail in self.tails:
            def enough(tail: StampedTail = tail) -> list[Msg]:
                got = tail.after(t_ns)
                return got if len(got) >= count else []
            got = wait_until(enough, timeout, f"{count} messages published on {self.topic} "
                             f"after the faults ended, in {tail.path.name}")
            seqs = [m.seq for m in got]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), (
                f"{self.topic} not intact after the faults: {_gaps(seqs)}")
            marked = [m for m in got if m.marks]
            assert not marked, f"{self.topic}: mutated after the faults ended: {marked[:3]}"
            if max_latency_ms is not None:
                slow = [m for m in got if m.latency_ms > max_latency_ms]
                assert not slow, f"{self.topic}: delayed after the faults ended: {slow[:3]}"


def _gaps(seqs: list[int]) -> str:
    gaps = [(a, b) for a, b in itertools.pairwise(seqs) if b != a + 1]
    return f"{len(gaps)} gap(s)/reorder(s), first {gaps[:5]}"


def start_streams(coord: Coordinator, *streams: Stream, timeout: float = 60.0) -> None:
    """Wait until every stream's nodes are up and its messages arrive everywhere."""
    coord.wait_for([n for s in streams for n in s.nodes], timeout)
    bare = [s.talker_node for s in streams if not s.talker_agent]
    if bare:
        coord.wait_for_graph(bare, timeout)
    for stream in streams:
        stream.wait_flowing(timeout)
        # Placement decisions need the coordinator's graph to list every publisher.
        wait_until(lambda stream=stream: coord.graph.publishers(stream.topic), timeout,
                   f"the publisher of {stream.topic} on the coordinator's ROS graph")


def assert_nothing_installed(coord: Coordinator) -> dict[str, list[str]]:
    installed = coord.installed_faults()
    leaked = {agent: ids for agent, ids in installed.items() if ids}
    assert not leaked, f"faults left installed: {leaked}"
    assert not coord.active_faults(), f"coordinator still has {coord.active_faults()}"
    return installed


def marker(tag: str) -> Callable[[Any], Any]:
    """A mutator that appends ``+tag`` to a String's data (a new message of the type)."""
    suffix = "+" + tag

    def mutate(msg: Any) -> Any:
        return type(msg)(data=msg.data + suffix)
    return mutate


def agent_of(coord: Coordinator, pid: int) -> str:
    for agent in coord.agents():
        if agent.pid == pid:
            return agent.agent_id
    known = [(a.agent_id, a.pid) for a in coord.agents()]
    raise AssertionError(f"no agent with pid {pid}: {known}")


# ---------------------------------------------------------------------- threads


MT_SECONDS = 60.0


class _Churn:
    """Opens and closes random faults on one topic, remembering every handle."""

    def __init__(self, topic: str, rng: random.Random) -> None:
        self.topic, self.rng = topic, rng
        self.open: list[tuple[FaultBlock, FaultHandle, str]] = []
        self.closed: list[tuple[FaultHandle, str]] = []
        self.enter_s: list[float] = []
        self.exit_s: list[float] = []
        self._n = 0

    def open_one(self) -> None:
        self._n += 1
        kind = self.rng.choice(("drop", "delay", "corrupt"))
        tag = f"{kind[0]}{self._n}"
        if kind == "drop":
            block = drop_messages(self.topic, self.rng.uniform(0.05, 0.5),
                                  seed=self.rng.randrange(1 << 32))
        elif kind == "delay":
            ms = self.rng.randint(1, 20)
            block = delay_messages(self.topic, ms, jitter_ms=self.rng.randint(0, min(10, 2 * ms)))
        else:
            block = corrupt_topic(self.topic, marker(tag))
        started = time.monotonic()
        handle = block.__enter__()
        self.enter_s.append(time.monotonic() - started)
        self.open.append((block, handle, tag))

    def close_one(self, index: int | None = None) -> None:
        i = self.rng.randrange(len(self.open)) if index is None else index
        block, handle, tag = self.open.pop(i)
        started = time.monotonic()
        block.__exit__(None, None, None)
        self.exit_s.append(time.monotonic() - started)
        self.closed.append((handle, tag))

    def close_all(self) -> None:
        while self.open:
            self.close_one(len(self.open) - 1)

    def total(self, kind: str, counter: str) -> int:
        return sum(getattr(h.counters, counter) for h, _ in self.closed if h.kind == kind)


@pytest.mark.soak  # 60 s of churn: .ci/run's soak step, keeping the default run within 15 min
def test_multithreaded_publisher_under_churning_faults(
        faultplane: Coordinator, tmp_path: Path, record_property: pytest.RecordProperty) -> None:
    """Plain threads and a MultiThreadedExecutor publish while faults come and go, 60 s."""
    out, go, stop, done = (tmp_path / n for n in ("mt.txt", "mt.go", "mt.stop", "mt.done"))
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--topic", "/mt",
                      "--name", "mt_listener"])
    talker = faultplane.spawn([PYTHON, node_script("mt_talker.py"), "--topic", "/mt",
                               "--threads", "3", "--timers", "2", "--rate", "100",
                               "--start-file", str(go), "--stop-file", str(stop),
                               "--done-file", str(done), "--wait-subscribers", "1"])
    faultplane.wait_for(["/mt_listener", "/mt_talker"], 60)
    wait_until(lambda: faultplane.graph.subscriptions("/mt") and faultplane.graph.publishers(
        "/mt"), 30, "discovery of /mt")
    tail = Tail(out)
    go.touch()
    wait_until(lambda: len(tail.poll()) or tail.lines, 30, "the first multi-threaded messages")
    seed = random.randrange(1 << 32)
    record_property("mt_seed", seed)
    churn = _Churn("/mt", random.Random(seed))
    deadline = time.monotonic() + MT_SECONDS
    while time.monotonic() < deadline:
        if not churn.open or (len(churn.open) < 4 and churn.rng.random() < 0.55):
            churn.open_one()
        else:
            churn.close_one()
        # Hold the current combination until some more messages went through.
        target = len(tail.lines) + churn.rng.randint(5, 40)
        wait_until(lambda target=target: tail.poll() is not None and len(tail.lines) >= target,
                   30, f"progress on /mt (a deadlock?) with {len(churn.open)} fault(s) open")
    churn.close_all()
    stop.touch()
    report = json.loads(wait_until(lambda: done.exists() and done.read_text(), 30,
                                   "the multi-threaded talker's report"))
    assert report["errors"] == [] and report["in_flight"] == 0, report
    published = sum(report["published"].values())
    dropped = churn.total("drop", "dropped")
    expected = published - dropped

    def settled() -> bool:
        tail.poll()
        return len(tail.lines) >= expected
    with contextlib.suppress(pytest.fail.Exception):
        wait_until(settled, 30, "every message that was not dropped")
    records = [line.split(" ")[0] for line in tail.lines]
    figures = {"seconds": MT_SECONDS, "blocks": len(churn.closed), "published": published,
               "received": len(records), "dropped": dropped,
               "max_enter_s": round(max(churn.enter_s), 3),
               "max_exit_s": round(max(churn.exit_s), 3)}
    record_property("mt_figures", json.dumps(figures))
    print("multithread figures:", figures)
    assert len(records) == expected, (
        f"published {published}, dropped by the faults {dropped}, so {expected} expected; "
        f"received {len(records)}")
    ids = [r.split("+")[0] for r in records]
    assert len(set(ids)) == len(ids), "a message arrived twice"
    by_source: dict[str, list[int]] = {}
    for record_id in ids:
        source, n = record_id.split(":")
        by_source.setdefault(source, []).append(int(n))
    for source, seqs in by_source.items():
        assert seqs == sorted(seqs), f"{source}: reordered: {_gaps(seqs)}"
        assert seqs[-1] <= report["published"][source]
    marks = [r.split("+")[1:] for r in records]
    assert all(len(m) == len(set(m)) for m in marks), "a message was corrupted twice by a fault"
    for handle, tag in churn.closed:
        if handle.kind == "corrupt":
            seen = sum(1 for m in marks if tag in m)
            assert seen == handle.counters.mutated, (
                f"{tag}: {handle.counters.mutated} mutated, {seen} received mutated")
        assert handle.counters.errors == 0 and handle.counters.overflowed == 0
    assert max(churn.enter_s) < 5 and max(churn.exit_s) < 5, figures
    assert talker.is_running()


# ---------------------------------------------------------------------- control plane


def _pids(events: list[dict[str, Any]]) -> set[int]:
    return {int(e.get("pid", 0)) for e in events}


def test_agent_sigkilled_mid_block_exit_reports_it_and_restores_the_rest(
        faultplane: Coordinator, tmp_path: Path, record_property: pytest.RecordProperty) -> None:
    main = Stream(faultplane, tmp_path, "ks_main")
    victim = Stream(faultplane, tmp_path, "ks_victim")
    start_streams(faultplane, main, victim)
    victim_pid = victim.talker.pid
    with drop_messages(main.topic, 1.0) as drop, delay_messages(victim.topic, 300) as delay:
        assert drop.placement == delay.placement == "publisher"
        os.kill(victim_pid, signal.SIGKILL)
        killed = time.monotonic()
        # Exit at once: the coordinator may not have noticed the death yet.
    exit_s = time.monotonic() - killed
    exited_ns = time.time_ns()
    record_property("agent_sigkill_exit_s", round(exit_s, 3))
    print(f"block exit {exit_s * 1000:.0f} ms after the SIGKILL of an agent")
    assert exit_s < 5.0, f"the block's exit took {exit_s:.1f} s after an agent's SIGKILL"
    assert victim_pid in _pids(drop.lost_agents), drop.lost_agents
    assert victim_pid in _pids(delay.lost_agents), delay.lost_agents
    assert victim.talker.wait(10) == -signal.SIGKILL
    installed = assert_nothing_installed(faultplane)
    assert all(a.pid != victim_pid for a in faultplane.agents()), installed
    main.assert_intact_after(exited_ns)
    assert all(c.is_running() for c in [main.talker, *main.listeners, *victim.listeners])


def test_agent_sigstopped_mid_block_is_lost_after_the_lease_and_cleans_up_on_resume(
        faultplane: Coordinator, tmp_path: Path, record_property: pytest.RecordProperty) -> None:
    hung = Stream(faultplane, tmp_path, "hs_hung")
    start_streams(faultplane, hung)
    pid = hung.talker.pid
    hung_agent = agent_of(faultplane, pid)
    block = delay_messages(hung.topic, 400)
    handle = block.__enter__()
    os.kill(pid, signal.SIGSTOP)
    try:
        stopped = time.monotonic()
        block.__exit__(None, None, None)
        exit_s = time.monotonic() - stopped
    finally:
        os.kill(pid, signal.SIGCONT)
    resumed_ns = time.time_ns()
    assert pid in _pids(handle.lost_agents), handle.lost_agents
    # The lease (1 s) bounds how long the exit waits for a hung agent.
    assert 0.5 < exit_s < 5.0, f"exit took {exit_s:.2f} s with a hung agent"
    # Resumed, the agent finds its link gone: fail-safe clear, reconnect, re-sync (empty).
    faultplane.control.wait(lambda: hung_agent in {a.agent_id for a in faultplane.agents()},
                            20)
    rejoined_ms = (time.time_ns() - resumed_ns) / 1e6
    assert hung_agent in {a.agent_id for a in faultplane.agents()}, "the agent did not rejoin"
    after = hung.wait_after(resumed_ns, 20, "messages after the resume")[0]
    slowest = max(m.latency_ms for m in after)
    figures = {"exit_s": round(exit_s, 3), "rejoined_after_resume_ms": round(rejoined_ms, 1),
               "max_latency_after_resume_ms": round(slowest, 1)}
    record_property("agent_sigstop", json.dumps(figures))
    print("hung agent:", figures)
    # One published in the moment between the SIGCONT and the agent's fail-safe clear
    # may still get the delay it had at the stop (docs/kill_node.md, "Faults across a
    # pause"); none is held longer (a drain paced over the stop's gap held one ~1 s).
    assert slowest < 400 + 100, f"a message published after the resume was held {slowest:.0f} ms"
    assert_nothing_installed(faultplane)
    hung.assert_intact_after(time.time_ns(), max_latency_ms=200)


# A coordinator in its own process, SIGKILLed by the test while three blocks are open.
COORDINATOR_PROCESS = textwrap.dedent("""
    import json, pathlib, sys, threading, time
    from faultplane import Coordinator, corrupt_topic, delay_messages, drop_messages
    run = pathlib.Path(sys.argv[1])
    coord = Coordinator(run_dir=run, in_process_agent=False).start()
    (run / "ready").write_text("1")
    coord.wait_for(json.loads(sys.argv[2]), timeout=60)

    def mark(msg):
        return type(msg)(data=msg.data + "+K")

    for block in (drop_messages("/cs_drop", 1.0), delay_messages("/cs_delay", 3000),
                  corrupt_topic("/cs_corrupt", mark)):
        block.__enter__()
    # Written whole, then renamed: the test reads it as soon as it exists.
    (run / "installed.part").write_text(str(time.time_ns()))
    (run / "installed.part").replace(run / "installed")
    threading.Event().wait()
""")


def session_env(run_dir: Path) -> dict[str, str]:
    """The environment that gives a process an agent of the run in ``run_dir``."""
    session = json.loads((run_dir / "session.json").read_text())
    env = dict(os.environ)
    env.update({protocol.ENV_ENDPOINT: session["endpoint"],
                protocol.ENV_SESSION: session["session"],
                protocol.ENV_SECRET_FILE: session["secret_file"],
                "ROS_DOMAIN_ID": str(session["domain_id"]),
                "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
                "PYTHONPATH": faultplane_agent.bootstrap_dir()})
    return env


def test_coordinator_sigkilled_mid_block_every_agent_restores_its_topics(
        tmp_path: Path, record_property: pytest.RecordProperty) -> None:
    """Extends test_topic_faults' fail-safe test: three kinds, six agents, measured."""
    run_dir = tmp_path / "run"
    script = tmp_path / "coordinator_process.py"
    script.write_text(COORDINATOR_PROCESS)
    names = ("cs_drop", "cs_delay", "cs_corrupt")
    nodes = [f"/{n}_{role}" for n in names for role in ("talker", "listener")]
    logs = tmp_path / "logs"
    logs.mkdir()

    tails = {n: StampedTail(tmp_path / f"{n}.txt") for n in names}
    with detached_processes(logs) as detached:
        popen = detached.popen
        coordinator = popen([PYTHON, str(script), str(run_dir), json.dumps(nodes)],
                            "coordinator")
        procs: list[subprocess.Popen[bytes]] = []
        wait_until((run_dir / "ready").exists, 60, "the coordinator process to start")
        env = session_env(run_dir)
        for n in names:
            procs.append(popen([PYTHON, node_script("listener.py"), "--out", str(tails[n].path),
                                "--topic", f"/{n}", "--name", f"{n}_listener"],
                               f"{n}_listener", env))
            procs.append(popen([PYTHON, node_script("talker.py"), "--stamp", "--prefix", n,
                                "--rate", "200", "--topic", f"/{n}", "--name", f"{n}_talker",
                                "--wait-subscribers", "1"], f"{n}_talker", env))
        installed_file = run_dir / "installed"
        wait_until(installed_file.exists, 90,
                   "the coordinator process to open its three blocks")
        installed_ns = int(installed_file.read_text())
        wait_until(lambda: any("K" in m.marks for m in tails["cs_corrupt"].after(installed_ns)),
                   30, "corrupted messages (the blocks are open)")
        killed_ns = time.time_ns()
        coordinator.send_signal(signal.SIGKILL)
        coordinator.wait(10)
        checks: dict[str, Callable[[Msg], bool]] = {
            "cs_drop": lambda m: True,
            "cs_delay": lambda m: m.latency_ms < 1000,
            "cs_corrupt": lambda m: not m.marks,
        }
        restored_ms = {}
        for n, clean in checks.items():
            def first_clean(n: str = n, clean: Callable[[Msg], bool] = clean) -> list[Msg]:
                return [m for m in tails[n].after(killed_ns) if clean(m)]
            got = wait_until(first_clean, 10, f"/{n} restored after the coordinator's SIGKILL")
            restored_ms[n] = round((min(m.pub_ns for m in got) - killed_ns) / 1e6, 1)
        record_property("coordinator_sigkill_restored_ms", json.dumps(restored_ms))
        print("restored after the coordinator's SIGKILL (ms):", restored_ms)
        assert max(restored_ms.values()) < 2000, restored_ms
        # While the blocks were open the faults held; the held messages were not lost.
        dropped_window = [m for m in tails["cs_drop"].msgs if installed_ns < m.pub_ns < killed_ns]
        assert not dropped_window, f"drop 1.0 let messages through: {dropped_window[:3]}"
        wait_until(lambda: len(tails["cs_delay"].after(killed_ns)) >= 50, 20,
                   "the delay topic to run on after the SIGKILL")
        seqs = [m.seq for m in tails["cs_delay"].msgs]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), (
            f"held messages lost or reordered by the fail-safe: {_gaps(seqs)}")
        assert all(p.poll() is None for p in procs), "a node died"


# ---------------------------------------------------------------------- link drop


class LinkProxy:
    """A TCP forwarder on loopback whose connections the test can cut and restore.

    ``cut("close")`` closes every forwarded connection and refuses new ones (the peers
    see the link go at once); ``cut("freeze")`` stops forwarding without closing (only
    the Zenoh lease notices); ``cut("half")`` closes the coordinator's side only (it
    notices at once, the agent only after its lease). ``restore()`` forwards new
    connections again.
    """

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.1)
        self.port = int(self._server.getsockname()[1])
        self._lock = threading.Lock()
        self._pairs: list[tuple[socket.socket, socket.socket]] = []
        self._flowing = threading.Event()
        self._flowing.set()
        self._refuse = False
        self._keep: set[socket.socket] = set()  # client sockets a half cut leaves open
        self._closed = threading.Event()
        self.accepted = 0
        self._threads = [threading.Thread(target=self._accept, name="proxy-accept",
                                          daemon=True)]
        self._threads[0].start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                refuse = self._refuse
            if refuse:
                client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), 2)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._pairs.append((client, upstream))
                self.accepted += 1
            for src, dst in ((client, upstream), (upstream, client)):
                thread = threading.Thread(target=self._pump, args=(src, dst), daemon=True,
                                          name="proxy-pump")
                thread.start()
                self._threads.append(thread)

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                self._flowing.wait()
                data = src.recv(65536)
                if not data:
                    break
                self._flowing.wait()  # frozen meanwhile: this chunk is never delivered
                if self._closed.is_set():
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for sock in (src, dst):
                if sock not in self._keep:
                    with contextlib.suppress(OSError):
                        sock.shutdown(socket.SHUT_RDWR)

    def _close_pairs(self) -> None:
        with self._lock:
            pairs, self._pairs = self._pairs, []
        for pair in pairs:
            for sock in pair:
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
                sock.close()

    def cut(self, mode: str = "close") -> None:
        with self._lock:
            self._refuse = True
        if mode == "close":
            self._close_pairs()
        elif mode == "freeze":
            self._flowing.clear()
        else:
            with self._lock:
                pairs = list(self._pairs)
                self._keep.update(client for client, _ in pairs)
            for _, upstream in pairs:
                with contextlib.suppress(OSError):
                    upstream.shutdown(socket.SHUT_RDWR)
                upstream.close()

    def restore(self) -> None:
        self._close_pairs()  # frozen connections are dead for Zenoh: start afresh
        with self._lock:
            self._refuse = False
            self._keep.clear()
        self._flowing.set()

    def close(self) -> None:
        self._closed.set()
        self._flowing.set()
        self._server.close()
        self._close_pairs()
        for thread in self._threads:
            thread.join(2)


def _port(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


def test_link_drop_resyncs_the_active_fault_set_on_reconnect(
        faultplane: Coordinator, tmp_path: Path, record_property: pytest.RecordProperty) -> None:
    proxy = LinkProxy(_port(faultplane.endpoint))
    try:
        _link_drop(faultplane, tmp_path, proxy, record_property)
    finally:
        proxy.close()


def _late_joiner_behind_a_cut_link(coord: Coordinator, proxy: LinkProxy, argv: list[str],
                                   name: str) -> Any:
    """``argv`` started with an agent that dials ``proxy`` (cut: it cannot sync yet) and
    a startup gate long enough for the test to watch it before the link comes back."""
    env = coord.env(dict(os.environ, **DIAGNOSTIC_ENV))
    env[protocol.ENV_ENDPOINT] = proxy.endpoint
    env[protocol.ENV_STARTUP_GATE] = "30"
    return coord.launcher.spawn(argv, env, name=name)


def _synced(coord: Coordinator, pid: int, fault_id: str) -> bool:
    return any(a.pid == pid and fault_id in [f["fault_id"] for f in a.faults]
               for a in coord.agents())


def test_a_late_subscriber_takes_nothing_before_its_agent_has_the_fault_set(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """Subscriber placement (the talker has no agent): a listener that starts during a
    drop 1.0 block, whose agent cannot reach the coordinator yet, is subscribed and
    matched but takes no message until its agent synced (fixed: every message before
    the sync reached its callback unfaulted)."""
    out = tmp_path / "late_sub.txt"
    faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "200", "--topic",
                      "/gate_chatter", "--name", "gate_talker"], agent=False)
    faultplane.wait_for_graph(["/gate_talker"], 60)
    proxy = LinkProxy(_port(faultplane.endpoint))
    try:
        proxy.cut("close")
        with drop_messages("/gate_chatter", 1.0, coordinator=faultplane) as fault:
            assert fault.placement == "subscriber"
            listener = _late_joiner_behind_a_cut_link(
                faultplane, proxy, [PYTHON, node_script("listener.py"), "--out", str(out),
                                    "--topic", "/gate_chatter", "--name", "gate_lis"],
                "gate_lis")
            wait_until(lambda: any(s["node"] == "/gate_lis" for s in
                                   faultplane.graph.subscriptions("/gate_chatter")),
                       60, "the late listener's subscription on the graph")
            # 200 Hz and matched: ungated, the callback gets messages within milliseconds.
            before_sync = poll_graph(lambda: received(out), bool, time.monotonic() + 1.5)
            proxy.restore()
            wait_until(lambda: _synced(faultplane, listener.pid, fault.fault_id), 30,
                       "the late listener's agent to sync the drop")
            assert before_sync == [], f"{len(before_sync)} messages taken before the sync"
            wait_until(lambda: fault.read_counters().per_process.get(listener.pid, {}).get(
                "dropped", 0) >= 20, 30, "20 drops at the late listener")
            assert received(out) == [], "messages reached the callback during drop 1.0"
        wait_until(lambda: received(out), 30, "messages after the block")
    finally:
        proxy.close()


def test_a_late_client_sends_nothing_before_its_agent_has_the_fault_set(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """Client placement (the server has no agent): a client that starts during a
    drop_requests 1.0 block, its agent unable to reach the coordinator yet, gets no
    answer until its agent synced (fixed: calls before the sync were answered)."""
    out = tmp_path / "late_client.txt"

    def calls() -> list[str]:  # "<time ns> <n> ok <ms> <field>" or "<time ns> <n> lost"
        return out.read_text().splitlines() if out.exists() else []
    faultplane.spawn([PYTHON, node_script("service_server.py"), "--service", "/gate_svc",
                      "--type", "setbool", "--name", "gate_server"], agent=False)
    faultplane.wait_for_graph(["/gate_server"], 60)
    wait_until(lambda: faultplane.graph.service_servers("/gate_svc"), 30,
               "the server on the graph")
    proxy = LinkProxy(_port(faultplane.endpoint))
    try:
        proxy.cut("close")
        with drop_requests("/gate_svc", 1.0, coordinator=faultplane) as fault:
            assert fault.placement == "client"
            client = _late_joiner_behind_a_cut_link(
                faultplane, proxy, [PYTHON, node_script("service_client.py"), "--service",
                                    "/gate_svc", "--type", "setbool", "--name", "gate_client",
                                    "--continuous", "--timeout-s", "0.2", "--out", str(out)],
                "gate_client")
            wait_until(lambda: Path(f"{out}.ready").exists(), 60,
                       "the late client to find its server")
            before_sync = poll_graph(calls, bool, time.monotonic() + 1.5)
            proxy.restore()
            wait_until(lambda: _synced(faultplane, client.pid, fault.fault_id), 30,
                       "the late client's agent to sync the drop")
            assert before_sync == [], f"calls before the sync: {before_sync[:3]}"
            wait_until(lambda: len(calls()) >= 3, 10, "three (lost) calls after the sync")
            assert not [line for line in calls() if " ok " in line], (
                f"calls answered during drop_requests 1.0: {calls()[:3]}")
        wait_until(lambda: any(" ok " in line for line in calls()), 30,
                   "answers after the block")
    finally:
        proxy.close()


def _link_drop(coord: Coordinator, tmp_path: Path, proxy: LinkProxy,
               record_property: pytest.RecordProperty) -> None:
    far = Stream(coord, tmp_path, "ld_far", endpoint=proxy.endpoint)
    start_streams(coord, far)

    def state() -> str:
        msgs = far.tails[0].msgs
        return (f"proxy: accepted {proxy.accepted}, open pairs {len(proxy._pairs)}, "
                f"refusing {proxy._refuse}; agents: "
                f"{[(a.agent_id, a.pid) for a in coord.agents()]}; coordinator at "
                f"{coord.endpoint}; {len(msgs)} messages, last: {msgs[-3:]}")
    with diagnosed(far.talker, *far.listeners, state=state):
        _link_drop_phases(coord, far, proxy, record_property)


def _link_drop_phases(coord: Coordinator, far: Stream, proxy: LinkProxy,
                      record_property: pytest.RecordProperty) -> None:
    far_agent = agent_of(coord, far.talker.pid)
    assert proxy.accepted >= 1, "the far talker's agent does not go through the proxy"
    figures: dict[str, float] = {}

    def agent_present() -> bool:
        return far_agent in {a.agent_id for a in coord.agents()}

    def has(*tags: str) -> Callable[[Msg], bool]:
        return lambda m: m.marks == tags

    # Phase 1, a clean cut: A stays open across it, B ends while the agent is away.
    a = corrupt_topic(far.topic, marker("A"))
    b = corrupt_topic(far.topic, marker("B"))
    a_handle, b_handle = a.__enter__(), b.__enter__()
    far.wait_after(time.time_ns(), 5, "messages corrupted by A then B", accept=has("A", "B"))
    cut_ns = time.time_ns()
    proxy.cut("close")
    (plain,) = far.wait_after(cut_ns, 1, "unfaulted messages (fail-safe) after the cut",
                              accept=has())
    figures["failsafe_after_cut_ms"] = (plain[0].pub_ns - cut_ns) / 1e6
    coord.control.wait(lambda: not agent_present(), 10)
    assert not agent_present(), "the coordinator did not notice the cut"
    b.__exit__(None, None, None)
    assert far.talker.pid in _pids(b_handle.lost_agents), b_handle.lost_agents
    restored_ns = time.time_ns()
    proxy.restore()
    (resynced,) = far.wait_after(restored_ns, 5, "messages corrupted by A alone after the "
                                 "reconnect", accept=has("A"))
    figures["resync_after_restore_ms"] = (resynced[0].pub_ns - restored_ns) / 1e6
    coord.control.wait(agent_present, 10)
    installed = coord.installed_faults()
    assert installed[far_agent] == [a_handle.fault_id], (
        f"after the reconnect the agent has {installed[far_agent]}, expected A only")
    after = far.tails[0].after(resynced[0].pub_ns)
    assert not [m for m in after if "B" in m.marks], "B, ended while away, came back"
    a.__exit__(None, None, None)
    ended_ns = time.time_ns()
    assert far.talker.pid in _pids(a_handle.lost_agents)
    assert_nothing_installed(coord)
    far.assert_intact_after(ended_ns)

    # Phase 2, a silent partition (nothing closes; only the 1 s lease notices).
    c = corrupt_topic(far.topic, marker("C"))
    c_handle = c.__enter__()
    far.wait_after(time.time_ns(), 5, "messages corrupted by C", accept=has("C"))
    frozen_ns = time.time_ns()
    proxy.cut("freeze")
    (plain,) = far.wait_after(frozen_ns, 1, "unfaulted messages (fail-safe) after the "
                              "partition", accept=has(), timeout=20)
    figures["failsafe_after_partition_ms"] = (plain[0].pub_ns - frozen_ns) / 1e6
    coord.control.wait(lambda: not agent_present(), 10)
    c.__exit__(None, None, None)  # ends while the agent is away
    assert far.talker.pid in _pids(c_handle.lost_agents)
    thawed_ns = time.time_ns()
    proxy.restore()
    coord.control.wait(agent_present, 20)
    assert agent_present(), "the agent did not come back after the partition"
    figures["rejoin_after_partition_ms"] = (time.time_ns() - thawed_ns) / 1e6
    assert_nothing_installed(coord)
    far.assert_intact_after(thawed_ns)
    figures = {k: round(v, 1) for k, v in figures.items()}
    record_property("link_drop", json.dumps(figures))
    print("link drop:", figures)
    assert figures["failsafe_after_cut_ms"] < 1000, figures
    assert figures["failsafe_after_partition_ms"] < 3000, figures


def test_an_agent_cut_off_on_one_side_is_never_faulted_twice(
        faultplane: Coordinator, tmp_path: Path, record_property: pytest.RecordProperty) -> None:
    """The coordinator notices the loss at once, the agent only after its lease: meanwhile
    the agent still applies its fault, so the fault must not also move to the listener."""
    from faultplane.faults.placement import LOST_AGENT_GRACE_S

    proxy = LinkProxy(_port(faultplane.endpoint))
    try:
        far = Stream(faultplane, tmp_path, "half", endpoint=proxy.endpoint)
        start_streams(faultplane, far)
        far_agent = agent_of(faultplane, far.talker.pid)

        def has(*tags: str) -> Callable[[Msg], bool]:
            return lambda m: m.marks == tags

        with corrupt_topic(far.topic, marker("H")) as handle:
            far.wait_after(time.time_ns(), 5, "messages corrupted by H", accept=has("H"))
            cut_ns = time.time_ns()
            proxy.cut("half")
            faultplane.control.wait(lambda: far_agent not in faultplane.control.agent_ids(), 10)
            assert far_agent not in faultplane.control.agent_ids()
            # Past the agent's lease (1 s) it has noticed and cleared its fault.
            far.wait_after(cut_ns + 1_500_000_000, 1, "messages from after the agent's lease")
            twice = [m for m in far.tails[0].msgs if len(m.marks) > 1]
            assert not twice, f"faulted twice: {len(twice)} messages, first {twice[:2]}"
            plain = [m for m in far.tails[0].after(cut_ns) if not m.marks]
            assert plain, "the agent did not clear its fault (fail-safe)"
            # Once the grace is over the fault moves to the listener's subscription.
            (moved,) = far.wait_after(plain[0].pub_ns, 5, "messages corrupted at the listener",
                                      accept=has("H"), timeout=LOST_AGENT_GRACE_S + 20)
            assert handle.placement == "subscriber"
            figures = {"failsafe_after_half_cut_ms": round((plain[0].pub_ns - cut_ns) / 1e6),
                       "moved_after_half_cut_ms": round((moved[0].pub_ns - cut_ns) / 1e6)}
            restored_ns = time.time_ns()
            proxy.restore()
            faultplane.control.wait(lambda: far_agent in {a.agent_id for a in faultplane.agents()},
                                    20)
            far.wait_after(restored_ns, 20, "messages after the agent came back")
        ended_ns = time.time_ns()
        record_property("half_cut", json.dumps(figures))
        print("half cut:", figures)
        twice = [m for m in far.tails[0].msgs if len(m.marks) > 1]
        assert not twice, f"faulted twice: {len(twice)} messages, first {twice[:2]}"
        assert_nothing_installed(faultplane)
        far.assert_intact_after(ended_ns)
    finally:
        proxy.close()


# ---------------------------------------------------------------------- commands


class Stranger:
    """A Zenoh session of the test's own on a coordinator's endpoint, in client mode.

    A client is what can reach the agents through the coordinator's peer (a second peer
    connected to it does not get its queries routed to the agents). The transport admits
    only holders of the run's secret: ``secret`` is the one its credentials derive from
    (a party with transport access, e.g. one that stole them; see test_security.py).
    """

    def __init__(self, endpoint: str, secret: bytes) -> None:
        import zenoh

        from faultplane_agent.zenoh_link import connect_auth

        conf = {"mode": "client", "connect": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}},
                "transport": {"auth": {"usrpwd": connect_auth(secret)}}}
        self._zenoh = zenoh
        self.session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))

    def get(self, key: str, payload: bytes, timeout: float = 3.0) -> list[tuple[bool, bytes]]:
        """Every reply to one query: (ok, payload)."""
        z = self._zenoh
        replies = self.session.get(key, z.handlers.FifoChannel(256), payload=payload,
                                   target=z.QueryTarget.ALL,
                                   consolidation=z.ConsolidationMode.NONE, timeout=timeout)
        out = []
        for reply in replies:
            sample = reply.ok if reply.ok is not None else reply.err
            if sample is not None:
                out.append((reply.ok is not None, sample.payload.to_bytes()))
        return out

    def command(self, session_id: str, payload: bytes, agent: str = "*") -> list[dict[str, Any]]:
        """Send one command payload; the (unverified) ack bodies, with ``reply_ok``."""
        bodies = []
        for ok, raw in self.get(protocol.agent_command_key(session_id, agent), payload):
            body = dict(json.loads(raw)["env"]["body"])
            body["reply_ok"] = ok
            bodies.append(body)
        return bodies

    def wait_for_agents(self, session_id: str, count: int, timeout: float = 20.0) -> None:
        """Until ``count`` agents answer a state query (the client's routes are up)."""
        key = protocol.agent_state_key(session_id, "*")
        wait_until(lambda: len(self.get(key, b"", timeout=1.0)) >= count, timeout,
                   f"{count} agents reachable from the stranger's session")

    def close(self) -> None:
        self.session.close()


@contextlib.contextmanager
def stranger(endpoint: str, secret: bytes) -> Iterator[Stranger]:
    client = Stranger(endpoint, secret)
    try:
        yield client
    finally:
        client.close()


def test_duplicated_reordered_and_late_commands_are_idempotent(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """The coordinator's own (signed) commands, duplicated, reordered, late."""
    s = Stream(faultplane, tmp_path, "dup")
    start_streams(faultplane, s)
    sid, secret = faultplane.session_id, faultplane._secret
    agents = faultplane.control.agent_ids()

    def spec(fault_id: str, rate: float = 1.0, generation: int = 0) -> dict[str, Any]:
        return protocol.FaultSpec(fault_id=fault_id, kind="drop", topic=s.topic,
                                  params={"rate": rate, "seed": 1, "salt": 0},
                                  generation=generation).to_wire()

    def install(fault: dict[str, Any]) -> bytes:
        return protocol.sign(secret, sid, protocol.CMD_INSTALL, {"fault": fault}, to=agents)

    def remove(fault_id: str, generation: int = 0) -> bytes:
        return protocol.sign(secret, sid, protocol.CMD_REMOVE,
                             {"fault_id": fault_id, "generation": generation}, to=agents)

    with stranger(faultplane.endpoint, secret) as client:
        client.wait_for_agents(sid, len(agents))

        def statuses(payload: bytes) -> set[str]:
            acks = client.command(sid, payload)
            assert {a["agent"] for a in acks} == agents, acks
            return {a.get("status") or a.get("error", "?").split(" message")[0] for a in acks}

        first = install(spec("F"))
        assert statuses(first) == {"installed"}
        assert statuses(first) == {"rejected: replayed"}          # the same bytes again
        assert statuses(install(spec("F"))) == {"already_installed"}  # a retried command
        assert statuses(install(spec("F", rate=0.0))) == {"already_installed"}
        assert statuses(install(spec("F", generation=1))) == {"installed"}  # e.g. a move
        assert statuses(install(spec("F", rate=0.0))) == {"already_installed"}  # older gen
        assert all(ids == ["F"] for ids in faultplane.installed_faults().values())
        blocked_ns = time.time_ns()
        assert statuses(remove("F", 1)) == {"removed"}
        assert statuses(remove("F", 1)) == {"absent"}
        assert statuses(install(spec("F", generation=1))) == {"already_removed"}  # late
        assert statuses(install(spec("F"))) == {"already_removed"}
        # Reordered: a removal that overtakes its install.
        assert statuses(remove("G")) == {"absent"}
        assert statuses(install(spec("G"))) == {"already_removed"}
        # A real block's install, replayed (freshly signed) after the block ended.
        with drop_messages(s.topic, 1.0) as handle:
            ended = handle._block.spec.to_wire()
        assert statuses(install(ended)) == {"already_removed"}
        # Agents have no command that installs a whole fault set (a reconnecting agent
        # asks the coordinator for it): such a command installs nothing.
        sync = protocol.sign(secret, sid, "sync", {"faults": [ended]}, to=agents)
        assert all(not a.get("ok") and "unknown command kind" in a.get("error", "")
                   for a in client.command(sid, sync))
    assert_nothing_installed(faultplane)
    got = s.tails[0].after(blocked_ns)
    assert got, "no message got through after the duplicate drops were removed"
    s.assert_intact_after(time.time_ns())


def test_placement_move_racing_a_block_exit_leaves_nothing_behind(
        faultplane: Coordinator, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The placement watch decides to move a fault just as its block exits."""
    from faultplane import fault_set

    s = Stream(faultplane, tmp_path, "race")
    start_streams(faultplane, s)
    block = drop_messages(s.topic, 0.0)
    block.__enter__()
    assert faultplane.fault_set.watching
    decided, go = threading.Event(), threading.Event()
    real = fault_set.placement_for

    def slow_decision(topic: str, publishers: Any, agents: Any) -> str:
        if threading.current_thread().name != "racing-watch":
            return real(topic, publishers, agents)
        decided.set()  # the watch has read the active faults, and decided to move them
        go.wait(10)
        return "subscriber"

    monkeypatch.setattr(fault_set, "placement_for", slow_decision)
    # The decision reads the graph's publishers (and calls placement_for) only when the
    # counts disagree (covered_by_count): make them disagree for the racing watch.
    monkeypatch.setattr(fault_set, "covered_by_count", lambda *args: False)
    racer = threading.Thread(target=faultplane.fault_set.check_placement, name="racing-watch")
    racer.start()
    try:
        assert decided.wait(10), "the watch did not run"
        block.__exit__(None, None, None)
    finally:
        go.set()
        racer.join(30)
    assert not faultplane.active_faults(), "the ended fault is registered again"
    assert_nothing_installed(faultplane)
    s.assert_intact_after(time.time_ns())


def test_a_stale_fault_set_does_not_remove_a_fault_installed_meanwhile(
        faultplane: Coordinator, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An agent (re)connecting fetches the fault set while a block opens: it keeps it."""
    s = Stream(faultplane, tmp_path, "stale")
    start_streams(faultplane, s)
    agent = faultplane_agent.current()
    assert agent is not None
    real_fetch = agent.session.fetch_fault_set
    block = drop_messages(s.topic, 1.0)
    opened: list[FaultHandle] = []

    def fetch_then_open(timeout: float = 2.0) -> Any:
        stale = real_fetch(timeout)  # computed before the block registers its fault
        opened.append(block.__enter__())
        return stale

    monkeypatch.setattr(agent.session, "fetch_fault_set", fetch_then_open)
    agent.coordinator_changed(True)
    try:
        installed = faultplane.installed_faults()
        assert installed[agent.agent_id] == [opened[0].fault_id], (
            "the stale fault set removed a fault installed while it was fetched")
    finally:
        block.__exit__(None, None, None)
    assert_nothing_installed(faultplane)


def test_an_agent_lost_at_exit_is_reported_even_if_its_event_comes_late(
        faultplane: Coordinator, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The barrier sees the agent gone before its agent_lost event reaches the block."""
    s = Stream(faultplane, tmp_path, "late_loss")
    start_streams(faultplane, s)
    victim = s.talker.pid
    control = faultplane.control
    real_emit = faultplane.events.emit  # the run's bus: the control plane emits on it
    release = threading.Event()

    def late_emit(event: Event) -> None:
        if isinstance(event, AgentLost):
            release.wait(10)
        real_emit(event)

    monkeypatch.setattr(faultplane.events, "emit", late_emit)
    try:
        with drop_messages(s.topic, 0.0) as handle:
            os.kill(victim, signal.SIGKILL)
            victim_agent = agent_of(faultplane, victim)
            control.wait(lambda: victim_agent not in control.agent_ids(), 10)
    finally:
        release.set()
    assert victim in _pids(handle.lost_agents), handle.lost_agents
    assert_nothing_installed(faultplane)


# ---------------------------------------------------------------------- interrupts


def slow_loading_mutator(seconds: float, except_pid: int) -> Callable[[Any], Any]:
    """A mutator that takes ``seconds`` to load in every process but ``except_pid``.

    An agent loads a mutator when it installs the fault, before its ack: the install
    barrier waits that long for every agent but the test process's own.
    """
    class SlowToLoad:
        def __init__(self) -> None:
            self.seconds, self.except_pid = seconds, except_pid

        def __setstate__(self, state: dict[str, Any]) -> None:
            import os
            import time

            if os.getpid() != state["except_pid"]:
                time.sleep(state["seconds"])
            self.__dict__.update(state)

        def __call__(self, msg: Any) -> Any:
            return msg

    return SlowToLoad()


class _TestTimeout(Exception):
    """What a test timeout raises in the test's thread (as pytest-timeout's signal method)."""


def _raise_test_timeout(signum: int, frame: object) -> None:
    raise _TestTimeout("the test timed out")


@contextlib.contextmanager
def interrupt_when(condition: Callable[[], bool], sig: int, what: str) -> Iterator[None]:
    """Deliver ``sig`` to the main thread as soon as ``condition()`` holds (within 30 s)."""
    main = threading.main_thread().ident
    assert main is not None
    gave_up, fired = threading.Event(), threading.Event()

    def watch() -> None:
        deadline = time.monotonic() + 30
        while not gave_up.is_set() and time.monotonic() < deadline:
            if condition():
                fired.set()
                signal.pthread_kill(main, sig)
                return
            time.sleep(0.005)

    watcher = threading.Thread(target=watch, name="interrupter")
    watcher.start()
    try:
        yield
    finally:
        gave_up.set()
        watcher.join(40)
    assert fired.is_set(), f"never interrupted: {what} did not happen"


@pytest.mark.parametrize("sig, raised", [
    (signal.SIGINT, KeyboardInterrupt), (signal.SIGALRM, _TestTimeout)],
    ids=["ctrl-c", "test-timeout"])
def test_an_entry_interrupted_at_the_barrier_leaves_nothing_installed(
        faultplane: Coordinator, tmp_path: Path, sig: int, raised: type[BaseException]
        ) -> None:
    s = Stream(faultplane, tmp_path, f"intr_{raised.__name__.lower()}")
    start_streams(faultplane, s)
    agent = faultplane_agent.current()
    assert agent is not None
    block = corrupt_topic(s.topic, slow_loading_mutator(3.0, os.getpid()))
    fault_id = block.spec.fault_id
    previous = signal.signal(sig, signal.default_int_handler if sig == signal.SIGINT
                             else _raise_test_timeout)
    try:
        # The test process's agent has the fault: the barrier waits for the others.
        with interrupt_when(lambda: fault_id in agent.faults.active_ids(), sig,
                            "the install in the test process"), pytest.raises(raised):
            with block:
                pytest.fail("the block body must not run")
    finally:
        signal.signal(sig, previous)
    assert not faultplane.active_faults(), "the interrupted fault is still registered"
    assert not block.handle.active
    assert_nothing_installed(faultplane)
    s.assert_intact_after(time.time_ns())


def test_blocks_whose_coordinator_stopped_inside_them_exit_without_masking_the_body(
        tmp_path: Path) -> None:
    with Coordinator() as coord:
        s = Stream(coord, tmp_path, "stopped_inside")
        start_streams(coord, s)
        with drop_messages(s.topic, 0.5) as quiet:  # its body raises nothing
            with pytest.raises(ValueError, match="the body's own error"):
                with delay_messages(s.topic, 10) as failing:
                    coord.stop()  # ends the children, removes every fault
                    raise ValueError("the body's own error")
        assert not quiet.active and not failing.active
        assert failing.counters.total == dict.fromkeys(failing.counters.total, 0)
    assert not s.talker.is_running()


# ---------------------------------------------------------------------- bad input


def _nested(*blocks: FaultBlock) -> contextlib.ExitStack:
    stack = contextlib.ExitStack()
    for block in blocks:
        stack.enter_context(block)
    return stack


class _OneTooMany:
    """Opens ``allowed`` blocks made by ``make``, then one more (closing them all after)."""

    def __init__(self, make: Callable[[], FaultBlock], allowed: int) -> None:
        self._make, self._allowed = make, allowed

    def __enter__(self) -> FaultHandle:
        with _nested(*[self._make() for _ in range(self._allowed)]):
            with self._make() as handle:
                return handle

    def __exit__(self, *exc: object) -> None:
        pass


def _reentered() -> FaultBlock:
    block = drop_messages("/bad", 0.0)
    with block:
        pass
    return block


def _mutator_not_shippable() -> Any:
    import socket as socket_module

    sock = socket_module.socket()
    sock.close()
    return lambda m: (sock, m)[1]


T = "/bad"  # the topic of the bad-input graph
# (id, what opens the block, the exception, what its message says). Cases already in
# test_topic_faults.py::test_bad_input_raises_and_installs_nothing are not repeated.
BAD_INPUT: list[tuple[str, Callable[[], Any], type[BaseException], str]] = [
    ("topic-int", lambda: drop_messages(42, 0.5), TypeError, "must be a str"),
    ("topic-none", lambda: drop_messages(None, 0.5), TypeError, "must be a str"),
    ("topic-empty", lambda: drop_messages("", 0.5), ValueError, "empty"),
    ("topic-root", lambda: drop_messages("/", 0.5), ValueError, "no name after"),
    ("topic-trailing-slash", lambda: drop_messages("/bad/", 0.5), ValueError, "ends with"),
    ("topic-digit-first", lambda: drop_messages("/1bad", 0.5), ValueError, "invalid part"),
    ("topic-space", lambda: drop_messages("/b ad", 0.5), ValueError, "invalid part"),
    ("topic-wildcard", lambda: drop_messages("/bad*", 0.5), ValueError, "invalid part"),
    ("topic-tilde", lambda: drop_messages("~/bad", 0.5), ValueError, "relative"),
    ("topic-unknown-drop", lambda: drop_messages("/bda", 0.5), ValueError, "is unknown"),
    ("topic-unknown-delay", lambda: delay_messages("/bda", 10), ValueError, "is unknown"),
    ("topic-unknown-corrupt", lambda: corrupt_topic("/bda", marker("x")), ValueError,
     "is unknown"),
    ("delay-topic-relative", lambda: delay_messages("bad", 10), ValueError, "relative"),
    ("corrupt-topic-relative", lambda: corrupt_topic("bad", marker("x")), ValueError,
     "relative"),
    ("rate-minus-inf", lambda: drop_messages(T, float("-inf")), ValueError, "finite"),
    ("rate-none", lambda: drop_messages(T, None), TypeError, "must be a number"),
    ("rate-complex", lambda: drop_messages(T, 0.5j), TypeError, "must be a number"),
    ("rate-str-nan", lambda: drop_messages(T, "nan"), TypeError, "must be a number"),
    ("seed-bool", lambda: drop_messages(T, 0.5, seed=True), TypeError, "seed"),
    ("seed-str", lambda: drop_messages(T, 0.5, seed="7"), TypeError, "seed"),
    ("nodes-empty", lambda: drop_messages(T, 0.5, nodes=[]), ValueError, "nodes is empty"),
    ("nodes-int", lambda: drop_messages(T, 0.5, nodes=5), TypeError, "nodes must be a list"),
    ("nodes-item-int", lambda: drop_messages(T, 0.5, nodes=[42]), TypeError, "must be a str"),
    ("nodes-double-slash", lambda: drop_messages(T, 0.5, nodes=["/a//b"]), ValueError, "//"),
    ("nodes-one-relative", lambda: drop_messages(T, 0.5, nodes=["/ok", "rel"]), ValueError,
     "relative"),
    ("pids-empty", lambda: drop_messages(T, 0.5, pids=[]), ValueError, "pids is empty"),
    ("pids-int", lambda: drop_messages(T, 0.5, pids=5), TypeError, "pids must be a list"),
    ("pids-zero", lambda: drop_messages(T, 0.5, pids=[0]), ValueError, "positive ints"),
    ("pids-negative", lambda: drop_messages(T, 0.5, pids=[-3]), ValueError, "positive ints"),
    ("pids-str", lambda: drop_messages(T, 0.5, pids=["12"]), ValueError, "positive ints"),
    ("pids-bool", lambda: drop_messages(T, 0.5, pids=[True]), ValueError, "positive ints"),
    ("coordinator-wrong-type", lambda: drop_messages(T, 0.5, coordinator=42), TypeError,
     "must be a Coordinator"),
    ("coordinator-not-started", lambda: drop_messages(T, 0.5, coordinator=Coordinator()),
     RuntimeError, "not started"),
    ("block-entered-twice", _reentered, RuntimeError, "entered only once"),
    ("delay-inf", lambda: delay_messages(T, float("inf")), ValueError, "finite"),
    ("delay-minus-inf", lambda: delay_messages(T, float("-inf")), ValueError, "finite"),
    ("delay-str", lambda: delay_messages(T, "10"), TypeError, "must be a number"),
    ("delay-none", lambda: delay_messages(T, None), TypeError, "must be a number"),
    ("delay-bool", lambda: delay_messages(T, True), TypeError, "must be a number"),
    ("jitter-nan", lambda: delay_messages(T, 10, float("nan")), ValueError, "finite"),
    ("jitter-inf", lambda: delay_messages(T, 10, float("inf")), ValueError, "finite"),
    ("jitter-str", lambda: delay_messages(T, 10, "5"), TypeError, "must be a number"),
    ("delay-plus-jitter-over-max", lambda: delay_messages(T, 59_000, 4_000), ValueError,
     "exceeds the maximum"),
    ("delay-limit-9th-block", lambda: _OneTooMany(lambda: delay_messages(T, 1), 8),
     FaultLimitError, "at most 8"),
    ("corrupt-limit-5th-block", lambda: _OneTooMany(lambda: corrupt_topic(T, marker("x")), 4),
     FaultLimitError, "at most 4"),
    ("mutator-none", lambda: corrupt_topic(T, None), TypeError, "callable"),
    ("mutator-str", lambda: corrupt_topic(T, "data.upper"), TypeError, "callable"),
    ("mutator-holds-a-socket", lambda: corrupt_topic(T, _mutator_not_shippable()), TypeError,
     "picklable"),
    ("burst-nan", lambda: drop_messages(T, 0.5, burst=float("nan")), ValueError,
     "burst must be finite"),
    ("burst-inf", lambda: drop_messages(T, 0.5, burst=float("inf")), ValueError,
     "burst must be finite"),
    ("burst-negative", lambda: drop_messages(T, 0.5, burst=-4.0), ValueError,
     "burst must be within"),
    ("burst-zero", lambda: drop_messages(T, 0.5, burst=0), ValueError, "burst must be within"),
    ("burst-below-one", lambda: drop_messages(T, 0.5, burst=0.5), ValueError,
     "burst must be within"),
    ("burst-over-max", lambda: drop_messages(T, 0.5, burst=1001), ValueError,
     "burst must be within"),
    ("burst-str", lambda: drop_messages(T, 0.5, burst="4"), TypeError, "burst must be a number"),
    ("burst-bool", lambda: drop_messages(T, 0.5, burst=True), TypeError,
     "burst must be a number"),
    ("burst-none", lambda: drop_messages(T, 0.5, burst=None), TypeError,
     "burst must be a number"),
    ("topic-unknown-duplicate", lambda: duplicate_messages("/bda", 0.1), ValueError,
     "is unknown"),
    ("duplicate-topic-relative", lambda: duplicate_messages("bad", 0.1), ValueError, "relative"),
    ("duplicate-rate-nan", lambda: duplicate_messages(T, float("nan")), ValueError, "finite"),
    ("duplicate-rate-negative", lambda: duplicate_messages(T, -0.1), ValueError, "within"),
    ("duplicate-rate-over-one", lambda: duplicate_messages(T, 1.5), ValueError, "within"),
    ("duplicate-rate-str", lambda: duplicate_messages(T, "0.1"), TypeError, "must be a number"),
    ("duplicate-seed-str", lambda: duplicate_messages(T, 0.1, seed="1"), TypeError, "seed"),
    ("duplicate-limit-5th-block", lambda: _OneTooMany(lambda: duplicate_messages(T, 0.0), 4),
     FaultLimitError, "at most 4"),
    ("topic-unknown-reorder", lambda: reorder_messages("/bda", 0.1), ValueError, "is unknown"),
    ("reorder-rate-nan", lambda: reorder_messages(T, float("nan")), ValueError, "finite"),
    ("reorder-rate-negative", lambda: reorder_messages(T, -0.5), ValueError, "within"),
    ("reorder-rate-over-one", lambda: reorder_messages(T, 2), ValueError, "within"),
    ("reorder-rate-bool", lambda: reorder_messages(T, True), TypeError, "must be a number"),
    ("reorder-seed-float", lambda: reorder_messages(T, 0.1, seed=1.5), TypeError, "seed"),
    ("reorder-hold-zero", lambda: reorder_messages(T, 0.1, hold=0), ValueError,
     "hold must be within"),
    ("reorder-hold-negative", lambda: reorder_messages(T, 0.1, hold=-1), ValueError,
     "hold must be within"),
    ("reorder-hold-over-max", lambda: reorder_messages(T, 0.1, hold=1001), ValueError,
     "hold must be within"),
    ("reorder-hold-float", lambda: reorder_messages(T, 0.1, hold=1.5), TypeError,
     "hold must be an int"),
    ("reorder-hold-nan", lambda: reorder_messages(T, 0.1, hold=float("nan")), TypeError,
     "hold must be an int"),
    ("reorder-hold-str", lambda: reorder_messages(T, 0.1, hold="2"), TypeError,
     "hold must be an int"),
    ("reorder-hold-bool", lambda: reorder_messages(T, 0.1, hold=True), TypeError,
     "hold must be an int"),
    ("reorder-limit-5th-block", lambda: _OneTooMany(lambda: reorder_messages(T, 0.0), 4),
     FaultLimitError, "at most 4"),
    ("burst-with-a-schedule", lambda: drop_messages(T, ramp(0.0, 0.5, 2), burst=4.0),
     ValueError, "burst needs a constant rate"),
    # limit_rate / limit_bandwidth and the schedules (ramp, steps) any rate, ms, hz or
    # bytes_per_s takes: each value a schedule takes is checked like a plain one.
    ("hz-nan", lambda: limit_rate(T, float("nan")), ValueError, "finite"),
    ("hz-zero", lambda: limit_rate(T, 0), ValueError, r"within \(0, 100000\]"),
    ("hz-negative", lambda: limit_rate(T, -5), ValueError, r"within \(0, 100000\]"),
    ("hz-over-max", lambda: limit_rate(T, 1e6), ValueError, r"within \(0, 100000\]"),
    ("hz-str", lambda: limit_rate(T, "10"), TypeError, "must be a number or a"),
    ("hz-bool", lambda: limit_rate(T, True), TypeError, "must be a number or a"),
    ("hz-unknown-topic", lambda: limit_rate("/bda", 10), ValueError, "is unknown"),
    ("hz-limit-5th-block", lambda: _OneTooMany(lambda: limit_rate(T, 1000), 4),
     FaultLimitError, "at most 4"),
    ("bandwidth-nan", lambda: limit_bandwidth(T, float("nan")), ValueError, "finite"),
    ("bandwidth-zero", lambda: limit_bandwidth(T, 0), ValueError, "within"),
    ("bandwidth-negative", lambda: limit_bandwidth(T, -1), ValueError, "within"),
    ("bandwidth-over-max", lambda: limit_bandwidth(T, 1e11), ValueError, "within"),
    ("bandwidth-str", lambda: limit_bandwidth(T, "1k"), TypeError, "must be a number or a"),
    ("queue-negative", lambda: limit_bandwidth(T, 1000, queue=-1), ValueError,
     r"queue must be within \[0, 1024\]"),
    ("queue-over-max", lambda: limit_bandwidth(T, 1000, queue=5000), ValueError,
     r"queue must be within \[0, 1024\]"),
    ("queue-float", lambda: limit_bandwidth(T, 1000, queue=1.5), TypeError, "queue must be"),
    ("bandwidth-limit-2nd-block", lambda: _OneTooMany(lambda: limit_bandwidth(T, 1e6), 1),
     FaultLimitError, "at most 1"),
    ("ramp-nan", lambda: limit_rate(T, ramp(1, float("nan"), 2)), ValueError, "finite"),
    ("ramp-over-zero-s", lambda: limit_rate(T, ramp(1, 10, 0)), ValueError, "over_s must be"),
    ("ramp-str", lambda: limit_rate(T, ramp("1", 10, 2)), TypeError, "ramp start"),
    ("ramp-out-of-range", lambda: drop_messages(T, ramp(0.0, 1.5, 2)), ValueError,
     r"rate must be within \[0.0, 1.0\]"),
    ("ramp-negative-ms", lambda: delay_messages(T, ramp(10, -1, 2)), ValueError, "ms must be"),
    ("ramp-jitter-over-smallest-ms", lambda: delay_messages(T, ramp(100, 10, 2), 50),
     ValueError, "jitter_ms must be at most"),
    ("steps-non-increasing", lambda: limit_rate(T, steps([(0, 10), (2, 20), (2, 30)])),
     ValueError, "step times must increase"),
    ("steps-decreasing", lambda: limit_bandwidth(T, steps([(1, 10), (0.5, 20)])),
     ValueError, "step times must increase"),
    ("steps-nan-time", lambda: limit_rate(T, steps([(0, 10), (float("nan"), 20)])),
     ValueError, "finite"),
    ("steps-negative-time", lambda: limit_rate(T, steps([(-1, 10)])), ValueError, ">= 0"),
    ("steps-empty", lambda: limit_rate(T, steps([])), ValueError, "steps is empty"),
    ("steps-not-pairs", lambda: limit_rate(T, steps([(0, 1, 2)])), TypeError, "pair"),
    ("steps-zero-hz", lambda: limit_rate(T, steps([(0, 10), (1, 0)])), ValueError,
     r"within \(0, 100000\]"),
    ("steps-over-one-rate", lambda: drop_messages(T, steps([(0, 0.5), (1, 2)])), ValueError,
     "rate must be within"),
    ("schedule-as-dict", lambda: limit_rate(T, {"schedule": "ramp"}), TypeError,
     "must be a number or a"),
]


@pytest.fixture(scope="class")
def bad_graph(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Coordinator, Stream]]:
    """One run and one stream for all of TestBadInput (torn down after the class)."""
    tmp = tmp_path_factory.mktemp("bad_input")
    with Coordinator(run_dir=tmp / "faultplane") as coord:
        stream = Stream(coord, tmp, "bad")
        start_streams(coord, stream)
        yield coord, stream


class TestBadInput:
    """Every case: a specific exception, nothing installed anywhere, the stream intact."""

    @pytest.mark.parametrize("make, error, message",
                             [pytest.param(*case[1:], id=case[0]) for case in BAD_INPUT])
    def test_bad_argument_is_refused(self, bad_graph: tuple[Coordinator, Stream],
                                     make: Callable[[], Any], error: type[BaseException],
                                     message: str) -> None:
        coord, stream = bad_graph
        with pytest.raises(error, match=message):
            with make():
                pytest.fail("the block body must not run")
        assert_nothing_installed(coord)
        stream.assert_intact_after(time.time_ns(), count=10)


# Mutators that fail at run time. The error surfaces in the publishing call (the node
# sees it from publish(), as documented for corrupt_topic) and, with the remote
# traceback, in the test at the block's exit.
def _returns_none(msg: Any) -> Any:
    return None


def _returns_str(msg: Any) -> Any:
    return msg.data


def _returns_other_message(msg: Any) -> Any:
    from std_msgs.msg import Int32

    return Int32(data=len(msg.data))


def _raises(msg: Any) -> Any:
    raise ValueError(f"mutator refused {msg.data}")


def test_a_failing_mutator_is_reported_and_leaves_nothing_behind(
        faultplane: Coordinator, tmp_path: Path) -> None:
    out, stop, done = (tmp_path / n for n in ("mut.txt", "mut.stop", "mut.done"))
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--topic",
                      "/mut", "--name", "mut_listener"])
    # mt_talker.py records what publish() raises and goes on, as a careful node does.
    talker = faultplane.spawn([PYTHON, node_script("mt_talker.py"), "--topic", "/mut",
                               "--name", "mut_talker", "--threads", "1", "--timers", "1",
                               "--rate", "100", "--stop-file", str(stop), "--done-file",
                               str(done), "--wait-subscribers", "1"])
    faultplane.wait_for(["/mut_listener", "/mut_talker"], 60)
    tail = Tail(out)
    wait_until(lambda: tail.poll() or tail.lines, 30, "messages on /mut")
    cases = [(_returns_none, "returned NoneType, expected String"),
             (_returns_str, "returned str, expected String"),
             (_returns_other_message, "returned Int32, expected String"),
             (_raises, "ValueError: mutator refused")]
    for mutator, text in cases:
        with pytest.raises(RemoteMutatorError, match=text) as info:
            # raise_in_node: the error reaches publish(), which this node handles.
            with corrupt_topic("/mut", mutator, on_error="raise_in_node") as handle:
                # (handle.counters would raise at the first error: count the events.)
                wait_until(lambda handle=handle: len([
                    e for e in handle.events if e.get("event") == "mutator_error"]) >= 3, 20,
                    f"{mutator.__name__} to fail in the node")
        assert info.value.pid == talker.pid
        assert mutator.__name__ in info.value.remote_traceback
        assert_nothing_installed(faultplane)
        before = len(tail.lines)
        wait_until(lambda before=before: tail.poll() is not None and len(tail.lines) > before + 5,
                   20, f"messages after the {mutator.__name__} block")
    stop.touch()
    report = json.loads(wait_until(lambda: done.exists() and done.read_text(), 30,
                                   "the talker's report"))
    assert talker.is_running(), "the node died of its mutator's error"
    errors = "\n".join(report["errors"])
    assert errors.count("MutatorError") >= 9 and "ValueError: mutator refused" in errors
    published = sum(report["published"].values())
    wait_until(lambda: tail.poll() is not None and len(tail.lines) >= published, 30,
               f"all {published} published messages")
    assert len(tail.lines) == published, "a message was lost (or sent twice)"
    assert not [line for line in tail.lines if "+" in line.split(" ")[0]]


# ---------------------------------------------------------------------- CLI


def _cli(argv: list[str], monkeypatch: pytest.MonkeyPatch,
         capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from faultplane import cli

    for key in list(os.environ):
        if key.startswith("FAULTPLANE"):
            monkeypatch.delenv(key)
    code = cli.main(argv)
    return code, capsys.readouterr().err


@pytest.fixture
def cli_files(tmp_path: Path) -> dict[str, str]:
    files = {"secret": "ab" * 32, "bad_secret": "not hex", "list_session": "[]",
             "bad_json": "{", "string_session": '"x"'}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    return {name: str(tmp_path / name) for name in files}


C = ["--connect", "tcp/127.0.0.1:9", "--session", "s"]
# (id, argv with {file} placeholders, exit status, what the one line says). Cases already
# in test_foundation.py::test_cli_mistakes_are_one_line_errors are not repeated.
CLI_MISTAKES: list[tuple[str, list[str], int, str]] = [
    ("no-endpoint", ["status"], 2, "no coordinator endpoint"),
    ("no-session", ["status", "--connect", "tcp/127.0.0.1:9"], 2, "no session id"),
    ("no-secret", ["status", *C], 2, "no secret"),
    ("malformed-endpoint", ["status", "--connect", "garbage", "--session", "s",
                            "--secret-file", "{secret}"], 2, "invalid coordinator endpoint"),
    ("secret-not-hex", ["status", *C, "--secret-file", "{bad_secret}"], 2,
     "cannot read the secret"),
    ("secret-file-is-a-directory", ["status", *C, "--secret-file", "/"], 2, "does not exist"),
    ("session-file-bad-json", ["status", "--session-file", "{bad_json}"], 2,
     "cannot read session file"),
    ("session-file-a-list", ["status", "--session-file", "{list_session}"], 2,
     "not a JSON object"),
    ("session-file-a-string", ["status", "--session-file", "{string_session}"], 2,
     "not a JSON object"),
    ("timeout-zero", ["status", *C, "--secret-file", "{secret}", "--timeout", "0"], 2,
     "--timeout must be > 0"),
    ("timeout-negative", ["status", *C, "--secret-file", "{secret}", "--timeout", "-1"], 2,
     "--timeout must be > 0"),
    ("timeout-nan", ["status", *C, "--secret-file", "{secret}", "--timeout", "nan"], 2,
     "--timeout must be > 0"),
    ("timeout-inf", ["status", *C, "--secret-file", "{secret}", "--timeout", "inf"], 2,
     "--timeout must be > 0"),
    ("timeout-not-a-number", ["status", *C, "--secret-file", "{secret}", "--timeout", "x"], 2,
     "invalid float value"),
    ("unknown-option", ["status", "--bogus"], 2, "unrecognized arguments"),
    ("nobody-listening", ["status", *C, "--secret-file", "{secret}", "--timeout", "0.5"], 1,
     "no coordinator answered"),
]


@pytest.mark.parametrize("argv, status, message",
                         [pytest.param(*case[1:], id=case[0]) for case in CLI_MISTAKES])
def test_cli_mistake_is_one_line(argv: list[str], status: int, message: str,
                                 cli_files: dict[str, str], monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli([a.format(**cli_files) for a in argv], monkeypatch, capsys)
    assert code == status, err
    assert message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def test_cli_with_the_wrong_secret_gets_no_answer_and_changes_nothing(
        faultplane: Coordinator, tmp_path: Path, cli_files: dict[str, str],
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    s = Stream(faultplane, tmp_path, "cli")
    start_streams(faultplane, s)
    code, err = _cli(["status", "--connect", faultplane.endpoint, "--session",
                      faultplane.session_id, "--secret-file", cli_files["secret"],
                      "--timeout", "1"], monkeypatch, capsys)
    assert code == 1 and "no coordinator answered" in err, err
    assert len(err.strip().splitlines()) == 1
    assert_nothing_installed(faultplane)
    s.assert_intact_after(time.time_ns())


@pytest.mark.parametrize("argv, message", [
    pytest.param(["run", *C, "--secret-file", "{secret}", "--", "no_such_command_xyz"],
                 "command not found", id="run-unknown-command"),
    pytest.param(["run", *C, "--secret-file", "{secret}", "--"], "run needs a command",
                 id="run-nothing-after-dashes"),
    pytest.param(["run", "--connect", "garbage", "--session", "s", "--secret-file",
                  "{secret}", "--", "true"], "invalid coordinator endpoint",
                 id="run-malformed-endpoint"),
])
def test_cli_run_mistake_is_one_line(argv: list[str], message: str,
                                     cli_files: dict[str, str]) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FAULTPLANE")}
    result = subprocess.run([PYTHON, "-m", "faultplane.cli", *[a.format(**cli_files)
                                                              for a in argv]],
                            capture_output=True, text=True, env=env, timeout=60)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


FORKING_LISTENER = """
import json, os, sys, time
import rclpy
from std_msgs.msg import String

out, ready, fork_now = sys.argv[1:4]
rclpy.init()
node = rclpy.create_node("fork_listener")
got = []


def on_message(msg):  # one argument: rclpy must call it with the message only
    got.append(msg.data)


node.create_subscription(String, "/fork_chatter", on_message, 100)
while not os.path.exists(fork_now):
    rclpy.spin_once(node, timeout_sec=0.05)
    if got and not os.path.exists(ready):
        open(ready, "w").close()  # the fault's wrapped callback has delivered
# Not spinning now: what arrives meanwhile waits in the reader's history, for the child.
time.sleep(0.5)
pid = os.fork()
if pid == 0:
    # The forked child drops its inherited faults, and takes the messages waiting.
    before, error = len(got), None
    deadline = time.monotonic() + 10
    try:
        while len(got) == before and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
    except Exception as exc:
        error = f"{type(exc).__name__}: {exc}"
    with open(out, "w") as f:
        json.dump({"received": len(got) - before, "error": error}, f)
    os._exit(0)
os.waitpid(pid, 0)
"""


def test_forked_child_calls_a_one_argument_callback_with_the_message_only(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """A forked child restores the callbacks its faults wrapped, as rclpy would set them.

    The subscriber placement (the publisher has no agent) wraps the listener's one-argument
    callback in a two-argument one; the child must call the original with one argument.
    """
    script = tmp_path / "forking_listener.py"
    script.write_text(FORKING_LISTENER)
    out, ready, fork_now = tmp_path / "child.json", tmp_path / "ready", tmp_path / "fork"
    faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "/fork_chatter",
                      "--rate", "50", "--name", "bare_fork_talker"], agent=False)
    listener = faultplane.spawn([PYTHON, str(script), str(out), str(ready), str(fork_now)])
    faultplane.wait_for(["/fork_listener"], timeout=30)
    wait_until(lambda: faultplane.graph.publishers("/fork_chatter"), 30,
               "the agent-less talker on the graph")
    with drop_messages("/fork_chatter", 0.0) as handle:
        assert handle.placement == "subscriber"
        wait_until(ready.exists, 30, "the listener to receive through the wrapped callback")
        fork_now.touch()
        assert listener.wait(60) == 0, listener.log_tail()
    child = json.loads(out.read_text())
    assert child["error"] is None, f"the forked child's callback failed: {child['error']}"
    assert child["received"] > 0, "the forked child received nothing"
