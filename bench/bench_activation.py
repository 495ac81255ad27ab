"""4. Fault activation latency: entering and leaving ``with drop_messages(...)``.

Entry is timed from the call of ``__enter__`` to its return (every agent acknowledged the
install), exit from the call of ``__exit__`` to its return (every agent acknowledged the
removal), with 1, 4, 16 and 32 agent processes (idle nodes, one publisher each on the
faulted topic). The baseline, interleaved with the samples: one Zenoh query round trip on
loopback to a peer in another process that answers at once (``nodes/zenoh_echo.py``).
CPU is accounted too (every agent process over the whole run of pairs, and this
coordinator process over the blocks themselves, each minus its idle CPU; the
coordinator's over the whole run, with the round trips, is shown beside it), since on 2
cores the barrier is bounded by the CPU it takes. Each step begins
with ``--warmup`` pairs that are neither timed nor counted: a new agent's first commands
import and build what the later ones reuse, and they are a run's, not each command's
(their entries are kept as ``warmup_entry_ms``).

Targets: median ≤ 5 ms and p99 ≤ 20 ms at 16 agents; cost growing at most linearly with
the number of agents (doubling the agents from the second-largest to the largest step
at most doubles the median).
"""

from __future__ import annotations

import argparse
import math
import socket
import subprocess
import time
from dataclasses import dataclass, field
from typing import Any

from graphs import (
    PYTHON,
    bench_node,
    cpu_seconds,
    spawn_idle_nodes,
    wait_for_agents,
    wait_until,
)
from report import Report, summarize

from faultplane import Coordinator, drop_messages

TOPIC = "/bench"


@dataclass
class Step:
    agents: int
    entry_ms: list[float] = field(default_factory=list)
    exit_ms: list[float] = field(default_factory=list)
    rtt_ms: list[float] = field(default_factory=list)
    agent_cpu_ms: float = math.nan  # per command (install or removal), per agent
    coord_cpu_ms: float = math.nan  # per command, in this process, over the blocks
    # ... and over the whole run of pairs (the round trips and the gaps too).
    coord_window_cpu_ms: float = math.nan
    span_cpu_s: float = 0.0  # this process's CPU within the blocks, and their time
    span_s: float = 0.0
    idle_cpu_pct: float = math.nan  # the whole idle graph, % of one core
    warmup_entry_ms: list[float] = field(default_factory=list)  # not in the figures above


class EchoPeer:
    """A Zenoh peer in another process, and a session of ours to time queries to it."""

    def __init__(self) -> None:
        import zenoh

        from faultplane_agent.zenoh_link import peer_config

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        endpoint = f"tcp/127.0.0.1:{port}"
        self._proc = subprocess.Popen([PYTHON, bench_node("zenoh_echo.py"), "--listen",
                                       endpoint])
        self._zenoh = zenoh
        self._session = zenoh.open(peer_config(connect=[endpoint]))
        wait_until(lambda: self.round_trip_ms() is not None, 30, "the Zenoh echo peer")

    def round_trip_ms(self) -> float | None:
        t0 = time.perf_counter()
        replies = list(self._session.get("bench/echo", self._zenoh.handlers.FifoChannel(4),
                                         timeout=1.0))
        dt = (time.perf_counter() - t0) * 1000
        return dt if any(r.ok is not None for r in replies) else None

    def close(self) -> None:
        self._session.close()
        self._proc.kill()
        self._proc.wait(10)


def measure(coord: Coordinator, echo: EchoPeer, step: Step, reps: int,
            gap_s: float = 0.03) -> None:
    """``reps`` entry/exit pairs, each preceded by one Zenoh round trip."""
    for _ in range(reps):
        rtt = echo.round_trip_ms()
        if rtt is not None:
            step.rtt_ms.append(rtt)
        # The coordinator's CPU is counted over the block (its making, entry and exit):
        # the round trip above is the probe's, not the command's.
        span_cpu, span_t0 = time.process_time(), time.perf_counter()
        block = drop_messages(TOPIC, 0.5, seed=7, coordinator=coord)
        t0 = time.perf_counter()
        handle = block.__enter__()
        t1 = time.perf_counter()
        block.__exit__(None, None, None)
        t2 = time.perf_counter()
        step.span_cpu_s += time.process_time() - span_cpu
        step.span_s += t2 - span_t0
        if len(handle.agents) != step.agents:
            raise RuntimeError(f"{len(handle.agents)} agents acknowledged, expected "
                               f"{step.agents}")
        step.entry_ms.append((t1 - t0) * 1000)
        step.exit_ms.append((t2 - t1) * 1000)
        # Idle between pairs, as between a test's blocks. On this VM the idle itself
        # makes the next command dearer (--gap-ms: the split, in docs/performance.md).
        time.sleep(gap_s)


def measure_with_cpu(coord: Coordinator, echo: EchoPeer, step: Step, reps: int,
                     idle_s: float, gap_s: float = 0.03, warmup: int = 0) -> None:
    """:func:`measure`, plus the CPU the commands cost the agents and this process;
    after ``warmup`` pairs that are neither timed nor counted."""
    if warmup:  # a new agent's first commands import and build what the later ones reuse
        first = Step(step.agents)
        measure(coord, echo, first, warmup, gap_s)
        step.warmup_entry_ms = first.entry_ms
    pids = [c.pid for c in coord.children() if c.is_running()]
    a0, c0 = cpu_seconds(pids), time.process_time()
    time.sleep(idle_s)
    idle_agents, idle_coord = (cpu_seconds(pids) - a0) / idle_s, (
        time.process_time() - c0) / idle_s
    a0, c0, w0 = cpu_seconds(pids), time.process_time(), time.monotonic()
    measure(coord, echo, step, reps, gap_s)
    wall = time.monotonic() - w0
    commands = 2 * reps
    step.agent_cpu_ms = ((cpu_seconds(pids) - a0 - idle_agents * wall) / commands / step.agents
                         * 1000)
    step.coord_window_cpu_ms = (time.process_time() - c0 - idle_coord * wall) / commands * 1000
    step.coord_cpu_ms = (step.span_cpu_s - idle_coord * step.span_s) / commands * 1000
    step.idle_cpu_pct = idle_agents * 100


def grow(coord: Coordinator, have: int, want: int, timeout: float) -> float:
    """Spawn idle nodes until ``want`` agents are up; the seconds it took."""
    t0 = time.monotonic()
    spawn_idle_nodes(coord, want - have, topic=TOPIC, start=have)
    wait_for_agents(coord, [f"/idle{i}" for i in range(want)], TOPIC, timeout)
    return time.monotonic() - t0


def exponent(x0: float, y0: float, x1: float, y1: float) -> float:
    """Local growth exponent: y ~ x^k between two points."""
    return math.log(y1 / y0) / math.log(x1 / x0)


def step_rows(steps: list[Step]) -> list[list[Any]]:
    rows = []
    for s in steps:
        en, ex, rtt = summarize(s.entry_ms), summarize(s.exit_ms), summarize(s.rtt_ms)
        rows.append([s.agents, en["n"], en["p50"], en["p99"], en["max"], ex["p50"], ex["p99"],
                     ex["max"], rtt["p50"], rtt["p99"], en["p50"] / rtt["p50"], s.agent_cpu_ms,
                     s.coord_cpu_ms, s.coord_window_cpu_ms, s.idle_cpu_pct])
    return rows


STEP_COLUMNS = ["agents", "samples", "entry p50", "entry p99", "entry max", "exit p50",
                "exit p99", "exit max", "zenoh RTT p50", "zenoh RTT p99", "entry / RTT",
                "agent CPU ms/cmd", "coord CPU ms/cmd", "coord CPU ms/cmd, probe too",
                "idle graph CPU %"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--sizes", type=int, nargs="+", metavar="N",
                        help="the numbers of agents to measure, in increasing order "
                             "(default 1 4 16 32; quick: 1 4 8)")
    parser.add_argument("--gap-ms", type=float, default=30.0, metavar="MS",
                        help="idle time between entry/exit pairs (default 30)")
    parser.add_argument("--warmup", type=int, default=10, metavar="PAIRS",
                        help="entry/exit pairs run before each step's samples, neither "
                             "timed nor counted in its CPU (default 10; their entries are "
                             "in the results as warmup_entry_ms)")
    args = parser.parse_args()
    if not 0 <= args.gap_ms <= 10_000:
        parser.error("--gap-ms: 0 to 10000")
    if not 0 <= args.warmup <= 1000:
        parser.error("--warmup: 0 to 1000")
    sizes, reps = ([1, 4, 8], 20) if args.quick else ([1, 4, 16, 32], 60)
    if args.sizes:
        if args.sizes != sorted(set(args.sizes)) or args.sizes[0] < 1:
            parser.error("--sizes: distinct positive numbers in increasing order")
        sizes = args.sizes
    report = Report("activation", "4. Fault activation latency", quick=args.quick)
    steps: list[Step] = []
    with Coordinator(in_process_agent=False) as coord:
        # FAULTPLANE_LOCAL_COMMANDS=0: every command over Zenoh (the A/B of the third step).
        report.note("commands: " + ("the local command socket for this host's agents"
                                    if coord.control.local_commands is not None
                                    else "Zenoh only (FAULTPLANE_LOCAL_COMMANDS=0)"))
        echo = EchoPeer()
        try:
            have = 0
            for n in sizes:
                startup = grow(coord, have, n, 60 + 3 * n)
                have = n
                time.sleep(2)  # past the discovery burst of the new processes
                step = Step(n)
                measure_with_cpu(coord, echo, step, reps, idle_s=1.0 if args.quick else 2.0,
                                 gap_s=args.gap_ms / 1000, warmup=args.warmup)
                steps.append(step)
                first = (f", first entry {step.warmup_entry_ms[0]:.1f} ms"
                         if step.warmup_entry_ms else "")
                report.note(f"{n} agents: up in {startup:.1f} s, {args.warmup} warm-up pairs"
                            f"{first}, then {reps} samples, {args.gap_ms:g} ms idle between "
                            f"pairs")
        finally:
            echo.close()

    report.table("ms per barrier (entry: install acknowledged by every agent; exit: removal); "
                 "CPU ms per command: per agent process, and in the coordinator (within the "
                 "blocks; and over the whole run, its round trips too)",
                 STEP_COLUMNS, step_rows(steps))
    medians = [summarize(s.entry_ms)["p50"] for s in steps]
    exit_medians = [summarize(s.exit_ms)["p50"] for s in steps]
    growth = []
    for i in range(1, len(steps)):
        a, b = steps[i - 1], steps[i]
        growth.append([f"{a.agents} -> {b.agents}",
                       (medians[i] - medians[i - 1]) / (b.agents - a.agents),
                       exponent(a.agents, medians[i - 1], b.agents, medians[i]),
                       (exit_medians[i] - exit_medians[i - 1]) / (b.agents - a.agents),
                       exponent(a.agents, exit_medians[i - 1], b.agents, exit_medians[i])])
    report.table("growth: marginal ms per added agent, and the local exponent k "
                 "(median ~ agents^k; k ≤ 1 is at most linear)",
                 ["step", "entry ms/agent", "entry k", "exit ms/agent", "exit k"], growth)
    report.data.update(steps=[{"agents": s.agents, "entry_ms": summarize(s.entry_ms),
                               "exit_ms": summarize(s.exit_ms), "rtt_ms": summarize(s.rtt_ms),
                               "entry_samples": s.entry_ms, "exit_samples": s.exit_ms,
                               "rtt_samples": s.rtt_ms, "agent_cpu_ms_per_command": s.agent_cpu_ms,
                               "coordinator_cpu_ms_per_command": s.coord_cpu_ms,
                               "coordinator_cpu_ms_per_command_with_probe":
                                   s.coord_window_cpu_ms,
                               "idle_cpu_pct": s.idle_cpu_pct,
                               "warmup_entry_ms": s.warmup_entry_ms} for s in steps])
    at16 = next((s for s in steps if s.agents == 16), None)
    if at16 is not None:
        report.target("entry median at 16 agents", summarize(at16.entry_ms)["p50"], 5.0, "ms")
        report.target("entry p99 at 16 agents", summarize(at16.entry_ms)["p99"], 20.0, "ms")
        report.target("exit median at 16 agents", summarize(at16.exit_ms)["p50"], 5.0, "ms")
        report.target("exit p99 at 16 agents", summarize(at16.exit_ms)["p99"], 20.0, "ms")
        report.target("agent CPU per command at 16 agents", at16.agent_cpu_ms, 0.3, "ms")
        report.target("coordinator CPU per command and agent at 16 agents",
                      at16.coord_cpu_ms / 16, 0.1, "ms")
    at32 = next((s for s in steps if s.agents == 32), None)
    if at32 is not None:
        report.target("entry median at 32 agents", summarize(at32.entry_ms)["p50"], 10.0, "ms")
    if growth:
        report.target(f"entry growth exponent, {growth[-1][0]} agents", growth[-1][2], 1.0, "")
        report.target(f"exit growth exponent, {growth[-1][0]} agents", growth[-1][4], 1.0, "")
    report.boxes({f"{s.agents} entry": s.entry_ms for s in steps}
                 | {f"{s.agents} exit": s.exit_ms for s in steps}
                 | {"zenoh RTT": [x for s in steps for x in s.rtt_ms]},
                 ylabel="ms", log_y=True, title="Barrier latency against the number of agents")
    report.save()


if __name__ == "__main__":
    main()
