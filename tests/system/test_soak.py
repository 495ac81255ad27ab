"""Load: 16 agent processes, topics at 1 kHz, fault blocks opening and closing for 5 min.

Skipped by default; run it on its own (CI does, in a separate step)::

    pytest --run-soak -m soak tests/system/test_soak.py

``FAULTPLANE_SOAK_SECONDS`` (default 300) and ``FAULTPLANE_SOAK_FAST_TOPICS`` (topics at
1 kHz, default 2; every other process runs at 20 Hz) scale it to the machine.
"""

from __future__ import annotations

import json
import os
import random
import sys
import time
from pathlib import Path

import psutil
import pytest

from faultplane import Coordinator, corrupt_topic, delay_messages, drop_messages
from faultplane.faults.block import FaultBlock, FaultHandle
from tests.helpers import wait_until
from tests.system.test_reliability import (
    Stream,
    assert_nothing_installed,
    marker,
    start_streams,
)

pytestmark = [pytest.mark.system, pytest.mark.soak]

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)

SOAK_SECONDS = float(os.environ.get("FAULTPLANE_SOAK_SECONDS", "300"))
FAST_TOPICS = int(os.environ.get("FAULTPLANE_SOAK_FAST_TOPICS", "2"))
AGENT_PROCESSES = 16
# Allowed growth of a process's resident memory between the start and the end.
MAX_RSS_GROWTH_MB = 20.0


def _rss_mb(pid: int) -> float:
    return psutil.Process(pid).memory_info().rss / 2**20


class LineCount:
    """How many lines a growing file has (read incrementally, nothing kept)."""

    def __init__(self, path: Path) -> None:
        self.path, self.lines, self._offset = path, 0, 0

    def poll(self) -> int:
        with open(self.path, "rb") as fh:
            fh.seek(self._offset)
            chunk = fh.read()
        self._offset += len(chunk)
        self.lines += chunk.count(b"\n")
        return self.lines


@pytest.mark.timeout(SOAK_SECONDS + 300)
def test_soak_sixteen_agents_at_one_kilohertz(
        faultplane: Coordinator, tmp_path: Path, record_property: pytest.RecordProperty) -> None:
    fast = [Stream(faultplane, tmp_path, f"soak_f{i}", rate=1000) for i in range(FAST_TOPICS)]
    slow_count = (AGENT_PROCESSES - 2 * FAST_TOPICS + 1) // 2
    slow = [Stream(faultplane, tmp_path, f"soak_s{i}", rate=20) for i in range(slow_count)]
    streams = fast + slow
    start_streams(faultplane, *streams, timeout=120)
    children = faultplane.children()
    assert len(children) >= AGENT_PROCESSES
    agents = faultplane.control.agent_ids()
    assert len(agents) >= AGENT_PROCESSES + 1  # and the test process's own
    seed = random.randrange(1 << 32)
    rng = random.Random(seed)
    record_property("soak_seed", seed)
    progress = LineCount(fast[0].tails[0].path)
    open_blocks: list[tuple[FaultBlock, FaultHandle]] = []
    enter_s: list[float] = []
    exit_s: list[float] = []
    closed = 0
    rss_start: dict[int, float] = {}
    warmup_until = time.monotonic() + min(30.0, SOAK_SECONDS / 10)
    deadline = time.monotonic() + SOAK_SECONDS

    def open_one() -> None:
        stream = rng.choice(streams)
        kind = rng.choice(("drop", "delay", "corrupt"))
        if kind == "drop":
            block = drop_messages(stream.topic, rng.uniform(0.0, 0.5), seed=rng.randrange(99))
        elif kind == "delay":
            # jitter_ms over 2 * ms is refused (a negative hold): keep the draw valid.
            ms = rng.randint(1, 50)
            block = delay_messages(stream.topic, ms, min(rng.randint(0, 20), 2 * ms))
        else:
            block = corrupt_topic(stream.topic, marker(f"s{len(enter_s)}"))
        started = time.monotonic()
        handle = block.__enter__()
        enter_s.append(time.monotonic() - started)
        acked = {a["agent"] for a in handle.agents}
        assert acked >= agents, f"no install ack from {sorted(agents - acked)}"
        open_blocks.append((block, handle))

    def close_one(index: int) -> None:
        nonlocal closed
        block, _ = open_blocks.pop(index)
        started = time.monotonic()
        block.__exit__(None, None, None)
        exit_s.append(time.monotonic() - started)
        closed += 1

    while time.monotonic() < deadline:
        if not open_blocks or (len(open_blocks) < 4 and rng.random() < 0.55):
            open_one()
        else:
            close_one(rng.randrange(len(open_blocks)))
        target = progress.lines + rng.randint(20, 200)
        wait_until(lambda target=target: progress.poll() >= target, 60,
                   f"progress on {fast[0].topic} with {len(open_blocks)} block(s) open")
        if closed and closed % 50 == 0:  # no leak while it runs, either
            expected = sorted(h.fault_id for _, h in open_blocks)
            wrong = {a: ids for a, ids in faultplane.installed_faults().items()
                     if ids != expected}
            assert not wrong, f"open {expected}, agents report {wrong}"
        if not rss_start and time.monotonic() > warmup_until:
            rss_start = {c.pid: _rss_mb(c.pid) for c in children}
            rss_start[os.getpid()] = _rss_mb(os.getpid())
    while open_blocks:
        close_one(len(open_blocks) - 1)
    ended_ns = time.time_ns()
    crashed = [(c.name, c.returncode) for c in children if not c.is_running() or c.restarts]
    assert not crashed, f"nodes crashed: {crashed}"
    rss_end = {pid: _rss_mb(pid) for pid in rss_start}  # before the test parses the logs
    names = {c.pid: c.name for c in children} | {os.getpid(): "test process"}
    growth = {names[pid]: round(rss_end[pid] - rss_start[pid], 1) for pid in rss_start}
    assert_nothing_installed(faultplane)
    for stream in streams:
        stream.assert_intact_after(ended_ns, count=10, timeout=60)
    figures = {
        "seconds": SOAK_SECONDS, "agent_processes": len(children), "fast_topics": FAST_TOPICS,
        "blocks": closed, "max_enter_s": round(max(enter_s), 3),
        "max_exit_s": round(max(exit_s), 3),
        "median_enter_ms": round(sorted(enter_s)[len(enter_s) // 2] * 1000, 1),
        "rss_start_mb": round(sum(rss_start.values()), 1),
        "rss_end_mb": round(sum(rss_end.values()), 1),
        "max_rss_growth_mb": max(growth.values()),
    }
    record_property("soak", json.dumps(figures))
    print("soak:", figures)
    record_property("soak_rss_growth_mb", json.dumps(growth))
    grown = {name: g for name, g in growth.items() if g > MAX_RSS_GROWTH_MB}
    assert not grown, f"resident memory grew by more than {MAX_RSS_GROWTH_MB} MB: {grown}"
