"""Random nested faults on random topics across processes (hypothesis, stateful).

One graph serves every example: three topics, seven processes, one of the publishers
without an agent (its topic's faults sit at the subscriptions). Each example opens and
closes a random sequence of faults; after every step all agents agree on the open
faults, and at the end nothing is installed and every stream is intact.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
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

from faultplane import Coordinator, FaultLimitError, corrupt_topic, delay_messages, drop_messages
from faultplane.faults.block import FaultBlock, FaultHandle
from tests.system.test_reliability import Stream, assert_nothing_installed, marker, start_streams

pytestmark = pytest.mark.system

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)

LIMITS = {"drop": 8, "delay": 8, "corrupt": 4}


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


@pytest.fixture(scope="module")
def fuzz_graph(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FuzzGraph]:
    tmp = tmp_path_factory.mktemp("fuzz")
    with Coordinator(run_dir=tmp / "faultplane") as coord:
        yield FuzzGraph(coord, tmp)


class NestedFaults(RuleBasedStateMachine):
    graph: ClassVar[FuzzGraph]

    def __init__(self) -> None:
        super().__init__()
        self.open: list[tuple[FaultBlock, FaultHandle, str, str]] = []

    def _count(self, kind: str, topic: str) -> int:
        return sum(1 for _, _, k, t in self.open if (k, t) == (kind, topic))

    @precondition(lambda self: len(self.open) < 7)
    @rule(topic=st.sampled_from(["/fz_a", "/fz_b", "/fz_c"]),
          kind=st.sampled_from(["drop", "delay", "corrupt"]),
          rate=st.floats(0.0, 1.0), ms=st.integers(0, 30), jitter=st.integers(0, 20),
          narrow=st.sampled_from([None, "node", "pid"]), pick=st.integers(0, 10))
    def open_fault(self, topic: str, kind: str, rate: float, ms: int, jitter: int,
                   narrow: str | None, pick: int) -> None:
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
            block = drop_messages(topic, rate, seed=pick, **target)
        elif kind == "delay":
            # jitter_ms over 2 * ms is refused (a negative hold): keep the draw valid.
            block = delay_messages(topic, ms, jitter_ms=min(jitter, 2 * ms), **target)
        else:
            block = corrupt_topic(topic, marker(tag), **target)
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

    @precondition(lambda self: self.open)
    @rule(data=st.data())
    def close_fault(self, data: st.DataObject) -> None:
        index = data.draw(st.integers(0, len(self.open) - 1), label="close")
        block, _, _, _ = self.open.pop(index)
        block.__exit__(None, None, None)

    @invariant()
    def every_agent_has_exactly_the_open_faults(self) -> None:
        expected = sorted(h.fault_id for _, h, _, _ in self.open)
        installed = self.graph.coord.installed_faults()
        wrong = {agent: ids for agent, ids in installed.items() if ids != expected}
        assert not wrong, f"open {expected}, but agents report {wrong}"

    def teardown(self) -> None:
        while self.open:
            block, _, _, _ = self.open.pop()
            block.__exit__(None, None, None)
        assert_nothing_installed(self.graph.coord)
        closed_ns = time.time_ns()
        for stream in self.graph.streams:
            stream.assert_intact_after(closed_ns, count=10)


def test_random_nested_faults_leave_nothing_behind(fuzz_graph: FuzzGraph) -> None:
    NestedFaults.graph = fuzz_graph
    run_state_machine_as_test(NestedFaults, settings=settings(
        max_examples=15, stateful_step_count=12, deadline=None, database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much]))
    print(f"fuzz: {fuzz_graph.opened} fault blocks opened")
