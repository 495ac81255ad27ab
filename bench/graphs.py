"""The process graphs the benchmarks build, and the bounded waits that synchronise them.

Node scripts live in ``bench/nodes/`` (benchmark-only nodes) and ``examples/nodes/``
(the talker and listener the system tests use too).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import psutil

if TYPE_CHECKING:
    from faultplane import ChildProcess, Coordinator

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
PYTHON = sys.executable

T = TypeVar("T")


def bench_node(name: str) -> str:
    return str(BENCH / "nodes" / name)


def example_node(name: str) -> str:
    return str(ROOT / "examples" / "nodes" / name)


def wait_until(condition: Callable[[], T], timeout: float, what: str,
               interval: float = 0.02) -> T:
    """Poll ``condition`` until it returns something truthy; TimeoutError naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise TimeoutError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)


def spawn_idle_nodes(coord: Coordinator, count: int, *, topic: str = "/bench", start: int = 0,
                     agent: bool = True) -> list[ChildProcess]:
    """``count`` processes, each one node with one publisher on ``topic``, spinning idle."""
    return [coord.spawn([PYTHON, bench_node("idle_node.py"), "--name", f"idle{i}",
                         "--topic", topic], name=f"idle{i}", agent=agent)
            for i in range(start, start + count)]


def wait_for_agents(coord: Coordinator, names: list[str], topic: str, timeout: float) -> None:
    """Wait until every node is up (agent and graph) and its publisher is announced.

    The placement of a fault is decided from the agents' announced publishers and the
    graph: a block entered before both agree would sit at the subscribers and then move.
    """
    coord.wait_for(names, timeout)

    def announced() -> bool:
        pubs = {p["node"] for a in coord.agents() for p in a.publishers if p["topic"] == topic}
        return all(n in pubs for n in names)

    wait_until(announced, timeout, f"{len(names)} agents to announce their publishers")
    wait_until(lambda: len({p["node"] for p in coord.graph.publishers(topic)}) >= len(names),
               timeout, f"{len(names)} publishers of {topic} on the graph")


def tree_memory(pids: list[int]) -> dict[str, float]:
    """Summed RSS and USS (MiB) of ``pids`` (processes that are gone count 0)."""
    rss = uss = 0.0
    for pid in pids:
        try:
            info = psutil.Process(pid).memory_full_info()
        except psutil.Error:
            continue
        rss += info.rss
        uss += info.uss
    return {"rss_mib": rss / 2**20, "uss_mib": uss / 2**20}


def cpu_seconds(pids: list[int]) -> float:
    """Summed CPU seconds of ``pids`` so far: each thread's run time in nanoseconds
    (``/proc/<pid>/task/*/schedstat``), where readable. ``/proc/<pid>/stat``'s user and
    system times (psutil's) come in 10 ms ticks, which at 0.3 ms a command made a run's
    per-command figure move by ±10 %; a thread that ends between two readings takes its
    time with it (the agents' threads live as long as their process)."""
    total = 0.0
    for pid in pids:
        try:
            tasks = os.listdir(f"/proc/{pid}/task")
            total += sum(_thread_run_ns(pid, task) for task in tasks) / 1e9
            continue
        except OSError:
            pass
        try:
            times = psutil.Process(pid).cpu_times()
        except psutil.Error:
            continue
        total += times.user + times.system
    return total


def _thread_run_ns(pid: int, task: str) -> int:
    try:
        with open(f"/proc/{pid}/task/{task}/schedstat") as stat:
            return int(stat.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 0  # ended meanwhile


def probe_fault_rounds(phases: Mapping[str, Callable[[], Any] | None], topic: str,
                       cycles: int, phase_s: float
                       ) -> tuple[list[dict[str, Any]], dict[str, dict[str, int]]]:
    """``nodes/fault_probe.py``'s timed rounds while this process cycles ``phases``.

    Each phase's block (None: no fault) is open ``phase_s``, the order reversed every
    other cycle; it must sit at the probe (publisher placement). Returns the rounds and
    each phase's counters summed over its blocks.
    """
    from faultplane import Coordinator

    counters: dict[str, dict[str, int]] = {}
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        out, stop = Path(tmp) / "rounds.json", Path(tmp) / "stop"
        child = coord.spawn([PYTHON, bench_node("fault_probe.py"), "--out", str(out),
                             "--stop-file", str(stop), "--topic", topic], name="fault-probe")
        wait_for_agents(coord, ["/fault_probe"], topic, 60)
        names = list(phases)
        for cycle in range(cycles):
            for phase in names if cycle % 2 == 0 else names[::-1]:
                make = phases[phase]
                if make is None:
                    time.sleep(phase_s)
                    continue
                with make() as handle:
                    if handle.placement != "publisher":
                        raise RuntimeError(f"{phase} sits at the {handle.placement}s")
                    time.sleep(phase_s)
                total = counters.setdefault(phase, {})
                for key, value in handle.counters.total.items():
                    total[key] = total.get(key, 0) + value
        stop.touch()
        if child.wait(60) != 0:
            raise RuntimeError(f"fault_probe failed:\n{child.log_tail(30)}")
        rounds: list[dict[str, Any]] = json.loads(out.read_text())["rounds"]
    return rounds, counters


def publishes_per_message(counters: Mapping[str, int], nominal: float = 1.0) -> float:
    """What a fault published per message it saw, from its counters (``nominal`` when it
    saw none): the bare publishes its stage's cost is measured net of."""
    seen = counters.get("seen", 0)
    if not seen:
        return nominal
    lost = counters.get("dropped", 0) + counters.get("overflowed", 0)
    return (seen - lost + counters.get("duplicated", 0)) / seen


def served_phase_samples(phases: Mapping[str, Callable[[], Any] | None], placement: str,
                         server_pid: int, read: Callable[[int, int], list[float]],
                         cycles: int, phase_s: float
                         ) -> tuple[dict[str, list[float]], dict[str, float]]:
    """A client's samples and the server's CPU seconds per phase, while this process
    cycles ``phases`` (a service's or an action's; None: no fault).

    Each phase's block is open ``phase_s`` after a 0.2 s settling (the call or goal under
    way at entry was not faulted whole), the order reversed every other cycle; it must
    sit at ``placement``. ``read(t0_ns, t1_ns)``: the samples (ms) completed in between.
    """
    samples: dict[str, list[float]] = {phase: [] for phase in phases}
    cpu: dict[str, float] = dict.fromkeys(phases, 0.0)
    names = list(phases)
    for cycle in range(cycles):
        for phase in names if cycle % 2 == 0 else names[::-1]:
            make = phases[phase]
            block = contextlib.nullcontext() if make is None else make()
            with block as handle:
                if handle is not None:
                    if handle.placement != placement:
                        raise RuntimeError(f"{phase} sits at the {handle.placement}s")
                    time.sleep(0.2)
                t0, cpu0 = time.time_ns(), cpu_seconds([server_pid])
                time.sleep(phase_s)
                samples[phase] += read(t0, time.time_ns())
                cpu[phase] += cpu_seconds([server_pid]) - cpu0
    return samples, cpu


def added_over_baseline(samples: dict[str, list[float]], cpu: dict[str, float]
                        ) -> tuple[list[list[Any]], dict[str, dict[str, float]]]:
    """Per phase: its samples' n, p50, p99, the server's CPU µs per sample, and the CPU µs
    and p50 µs added over the ``"none"`` phase; as table rows and as a summary."""
    from report import summarize

    base = summarize(samples["none"])
    base_cpu_us = cpu["none"] / max(len(samples["none"]), 1) * 1e6
    rows, summary = [], {}
    for phase, values in samples.items():
        stats = summarize(values)
        cpu_us = cpu[phase] / max(len(values), 1) * 1e6
        summary[phase] = dict(stats, server_cpu_us=cpu_us, added_cpu_us=cpu_us - base_cpu_us,
                              added_latency_us=(stats["p50"] - base["p50"]) * 1000)
        rows.append([phase, stats["n"], stats["p50"], stats["p99"], cpu_us,
                     cpu_us - base_cpu_us, summary[phase]["added_latency_us"]])
    return rows, summary


def answered_in(path: Path, t0_ns: int, t1_ns: int) -> list[float]:
    """The ms of a continuous example client's answered calls or succeeded goals within
    [t0_ns, t1_ns] (its lines: ``<time ns> <n> ok <ms> ...``)."""
    out = []
    for line in path.read_text().splitlines() if path.exists() else []:
        parts = line.split(" ")
        if len(parts) >= 4 and parts[2] == "ok" and t0_ns <= int(parts[0]) <= t1_ns:
            out.append(float(parts[3]))
    return out


def with_one_fault(chain: Any, kind: str | None, params: dict[str, Any],
                   mutator_blob: str | None = None) -> Any:
    """``chain`` (a service's or an action's, for an in-process benchmark) with one
    fault of ``kind`` installed as an agent would (None: none)."""
    from faultplane_agent import interceptors
    from faultplane_agent.protocol import FaultSpec
    from faultplane_agent.topic_chain import InstalledFault

    if kind is not None:
        spec = FaultSpec("bench", kind, chain.topic, params, placement=chain.placement)
        stage = interceptors.stage_for(kind)
        fault = InstalledFault(spec, state=stage.build(spec, mutator_blob))
        stage.installed(chain, fault)
        chain.faults.append(fault)
        chain.rebuild()
    return chain
