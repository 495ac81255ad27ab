"""Random nested faults on random topics across processes (hypothesis, stateful).

One graph serves every example: three topics, seven processes, one of the publishers
without an agent (its topic's faults sit at the subscriptions). Each example opens and
closes a random sequence of faults, interrupts entries and exits with a Ctrl-C at a
random moment, and starts new node processes (agents that join, also while a block
opens); after every step the coordinator's active faults are exactly the open blocks and
every agent has exactly those installed, and at the end nothing is installed and every
stream is intact.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, ClassVar

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)

from faultplane import (
    ChildProcess,
    Coordinator,
    FaultLimitError,
    corrupt_topic,
    delay_messages,
    drop_messages,
)
from faultplane.faults.block import FaultBlock, FaultHandle
from tests.helpers import PYTHON, node_script, wait_until
from tests.system.test_reliability import Stream, assert_nothing_installed, marker, start_streams

# Long and randomized: it runs in the soak step (.ci/run), beside the load test.
pytestmark = [pytest.mark.system, pytest.mark.soak]

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)

LIMITS = {"drop": 8, "delay": 8, "corrupt": 4}
TOPICS = ["/fz_a", "/fz_b", "/fz_c"]
JOINS_PER_EXAMPLE = 1


class FuzzGraph:
    def __init__(self, coord: Coordinator, tmp: Path) -> None:
        self.coord = coord
        self.streams = [Stream(coord, tmp, "fz_a"),
                        Stream(coord, tmp, "fz_b", listeners=2),
                        Stream(coord, tmp, "fz_c", talker_agent=False)]
        start_streams(coord, *self.streams)
        self.by_topic = {s.topic: s for s in self.streams}
        self.pids = {s.topic: [c.pid for c in (s.talker, *s.listeners)] for s in self.streams}
        self.opened = 0
        self.interrupted = {"entry": 0, "exit": 0, "entered anyway": 0, "before exit": 0}
        self.joined = 0
        self.tmp = tmp


@pytest.fixture(scope="module")
def fuzz_graph(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FuzzGraph]:
    tmp = tmp_path_factory.mktemp("fuzz")
    with Coordinator(run_dir=tmp / "faultplane") as coord:
        yield FuzzGraph(coord, tmp)


class _Interrupted(Exception):
    """The Ctrl-C a rule sent did not arrive."""


def interrupted(action: Callable[[], None], delay_s: float) -> None:
    """Run ``action`` with a Ctrl-C (SIGINT to the main thread) ``delay_s`` into it.

    Returns once the KeyboardInterrupt arrived, wherever it landed: inside ``action``,
    or after it (then it is waited for here).
    """
    main = threading.main_thread().ident
    assert main is not None
    timer = threading.Timer(delay_s, signal.pthread_kill, (main, signal.SIGINT))
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        try:
            timer.start()
            action()
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                time.sleep(0.01)
            raise _Interrupted(f"no KeyboardInterrupt {delay_s:.3f} s after the start")
        except KeyboardInterrupt:
            pass
    finally:
        timer.cancel()  # when ``action`` failed before the interrupt
        timer.join()
        signal.signal(signal.SIGINT, previous)


class NestedFaults(RuleBasedStateMachine):
    graph: ClassVar[FuzzGraph]

    def __init__(self) -> None:
        super().__init__()
        self.open: list[tuple[FaultBlock, FaultHandle, str, str]] = []
        self.joined: list[ChildProcess] = []

    def _count(self, kind: str, topic: str) -> int:
        return sum(1 for _, _, k, t in self.open if (k, t) == (kind, topic))

    def _block(self, topic: str, kind: str, rate: float, ms: int, jitter: int,
               narrow: str | None, pick: int) -> FaultBlock:
        stream = self.graph.by_topic[topic]
        target: dict[str, Any] = {}
        if narrow == "node":
            nodes = [stream.talker_node, *stream.listener_nodes]
            target["nodes"] = [nodes[pick % len(nodes)]]
        elif narrow == "pid":
            pids = self.graph.pids[topic]
            target["pids"] = [pids[pick % len(pids)]]
        self.graph.opened += 1
        tag = f"z{self.graph.opened}"
        if kind == "drop":
            return drop_messages(topic, rate, seed=pick, **target)
        if kind == "delay":
            # jitter_ms over 2 * ms is refused (a negative hold): keep the draw valid.
            return delay_messages(topic, ms, jitter_ms=min(jitter, 2 * ms), **target)
        return corrupt_topic(topic, marker(tag), **target)

    def _enter(self, block: FaultBlock, kind: str, topic: str) -> None:
        refused = self._count(kind, topic) >= LIMITS[kind]
        try:
            handle = block.__enter__()
        except FaultLimitError:
            assert refused, f"{kind} on {topic} refused below the limit"
            return
        assert not refused, f"{kind} on {topic} accepted beyond the limit"
        if topic == "/fz_c":  # its publisher has no agent
            assert handle.placement == "subscriber", handle
        self.open.append((block, handle, kind, topic))

    @precondition(lambda self: len(self.open) < 7)
    @rule(topic=st.sampled_from(TOPICS),
          kind=st.sampled_from(["drop", "delay", "corrupt"]),
          rate=st.floats(0.0, 1.0), ms=st.integers(0, 30), jitter=st.integers(0, 20),
          narrow=st.sampled_from([None, "node", "pid"]), pick=st.integers(0, 10))
    def open_fault(self, topic: str, kind: str, rate: float, ms: int, jitter: int,
                   narrow: str | None, pick: int) -> None:
        self._enter(self._block(topic, kind, rate, ms, jitter, narrow, pick), kind, topic)

    @precondition(lambda self: self.open)
    @rule(data=st.data())
    def close_fault(self, data: st.DataObject) -> None:
        index = data.draw(st.integers(0, len(self.open) - 1), label="close")
        block, _, _, _ = self.open.pop(index)
        block.__exit__(None, None, None)

    # The interrupt rules check the state the Ctrl-C left, then close what stayed open:
    # where it lands is a matter of timing, and hypothesis needs every rule to leave the
    # same open blocks on a replay.
    @precondition(lambda self: len(self.open) < 7)
    @rule(topic=st.sampled_from(TOPICS), kind=st.sampled_from(["drop", "delay", "corrupt"]),
          pick=st.integers(0, 10), delay_ms=st.integers(0, 60))
    def interrupt_an_entry(self, topic: str, kind: str, pick: int, delay_ms: int) -> None:
        """A Ctrl-C at a random moment of an entry: the block is open, or not at all."""
        block = self._block(topic, kind, 0.5, 5, 0, None, pick)
        before = len(self.open)
        interrupted(lambda: self._enter(block, kind, topic), delay_ms / 1000)
        if len(self.open) == before and block.handle.active:  # returned, not to _enter
            self.open.append((block, block.handle, kind, topic))
        entered = len(self.open) > before
        self.graph.interrupted["entered anyway" if entered else "entry"] += 1
        self.every_agent_has_exactly_what_the_coordinator_has_open()
        if entered:
            self.open.pop()[0].__exit__(None, None, None)

    @precondition(lambda self: self.open)
    @rule(index=st.integers(0, 6), delay_ms=st.integers(0, 40))
    def interrupt_an_exit(self, index: int, delay_ms: int) -> None:
        """A Ctrl-C at a random moment of an exit: the removal completes, or never began."""
        entry = self.open.pop(index % len(self.open))
        interrupted(lambda: entry[0].__exit__(None, None, None), delay_ms / 1000)
        began = not entry[1].active
        self.graph.interrupted["exit" if began else "before exit"] += 1
        if not began:  # still open: the coordinator and the agents must still have it
            self.open.append(entry)
        self.every_agent_has_exactly_what_the_coordinator_has_open()
        if not began:
            self.open.pop()[0].__exit__(None, None, None)

    @precondition(lambda self: len(self.joined) < JOINS_PER_EXAMPLE)
    @rule(topic=st.sampled_from(TOPICS), then_open=st.sampled_from([None, "drop", "delay"]))
    def an_agent_joins(self, topic: str, then_open: str | None) -> None:
        """A new node process; with ``then_open`` a block opens while its agent connects."""
        self.graph.joined += 1
        name = f"fz_join{self.graph.joined}"
        out = self.graph.tmp / f"{name}.txt"
        child = self.graph.coord.spawn([PYTHON, node_script("listener.py"), "--out", str(out),
                                        "--topic", topic, "--name", name])
        self.joined.append(child)
        if then_open is not None and len(self.open) < 7:
            self._enter(self._block(topic, then_open, 0.5, 5, 0, None, 0), then_open, topic)
        self.graph.coord.wait_for([f"/{name}"], timeout=60)
        expected = sorted(h.fault_id for _, h, _, _ in self.open)
        wait_until(lambda: self._installed_by(child.pid) == expected, 20,
                   f"the new agent of {name} to have exactly the open faults {expected}")

    def _installed_by(self, pid: int) -> list[str] | None:
        coord = self.graph.coord
        by_agent = {a.agent_id: a.pid for a in coord.agents()}
        for agent, ids in coord.installed_faults().items():
            if by_agent.get(agent) == pid:
                return ids
        return None

    @invariant()
    def every_agent_has_exactly_what_the_coordinator_has_open(self) -> None:
        expected = sorted(h.fault_id for _, h, _, _ in self.open)
        active = sorted(f.fault_id for f in self.graph.coord.active_faults())
        assert active == expected, f"open blocks {expected}, but the coordinator has {active}"
        installed = self.graph.coord.installed_faults()
        wrong = {agent: ids for agent, ids in installed.items() if ids != active}
        assert not wrong, f"the coordinator has {active}, but agents report {wrong}"

    def teardown(self) -> None:
        while self.open:
            block, _, _, _ = self.open.pop()
            block.__exit__(None, None, None)
        assert_nothing_installed(self.graph.coord)
        for child in self.joined:
            if child.is_running():
                child.process.terminate()
            assert child.wait(20) is not None, f"{child.name} did not exit"
        closed_ns = time.time_ns()
        for stream in self.graph.streams:
            stream.assert_intact_after(closed_ns, count=10)


def test_random_nested_faults_leave_nothing_behind(fuzz_graph: FuzzGraph) -> None:
    NestedFaults.graph = fuzz_graph
    run_state_machine_as_test(NestedFaults, settings=settings(
        max_examples=15, stateful_step_count=12, deadline=None, database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much]))
    print(f"fuzz: {fuzz_graph.opened} fault blocks opened, interrupted: "
          f"{fuzz_graph.interrupted}, {fuzz_graph.joined} agents joined")
