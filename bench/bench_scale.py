"""9. Scale: the largest graph of agent processes this machine runs, and what it costs.

Idle node processes with agents (``nodes/idle_node.py``) are added step by step (8, 16,
32, 48, 64, 96, 128). At each step: the time the new processes took to be up (agent
announced, node and publisher on the graph), the activation latency (entry and exit of
``drop_messages``), the idle CPU of the whole graph, its memory (RSS and USS summed
over the node processes) and the machine's available memory.

The growth stops at the first step where the machine struggles, and the report says
which limit it hit: the new processes took longer than ``MAX_STARTUP_S`` to come up, the
idle graph takes more than ``MAX_IDLE_CPU_PCT`` of one core, the entry median exceeds
``MAX_ENTRY_MS``, less than ``MIN_AVAILABLE_GIB`` of memory is left, or a step failed.
This machine is shared: the limits are set to stop well before it becomes unusable.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import psutil
from bench_activation import EchoPeer, Step, grow, measure_with_cpu
from graphs import cpu_seconds, tree_memory
from report import Report, summarize

from faultplane import Coordinator

MAX_STARTUP_S = 120.0
MAX_IDLE_CPU_PCT = 100.0
MAX_ENTRY_MS = 250.0
MIN_AVAILABLE_GIB = 6.0


def why(exc: TimeoutError) -> str:
    """What a ``wait_for`` timeout was missing, in counts (its message lists every name)."""
    parts = []
    for line in str(exc).splitlines():
        line = line.strip()
        for prefix, label in (("nodes no agent reports:", "reported by no agent"),
                              ("nodes not on the ROS graph:", "not on the ROS graph")):
            if line.startswith(prefix):
                parts.append(f"{len(line[len(prefix):].split(','))} nodes {label}")
    if not parts:
        parts.append(str(exc).splitlines()[0] if str(exc) else "timeout")
    return ", ".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    sizes, reps = ([8, 16], 15) if args.quick else ([8, 16, 32, 48, 64, 96, 128], 30)
    report = Report("scale", "9. Scale", quick=args.quick)
    rows: list[dict[str, Any]] = []
    stopped = f"not reached: the last planned step ({sizes[-1]} processes) ran"
    with Coordinator(in_process_agent=False) as coord:
        echo = EchoPeer()
        try:
            have = 0
            for n in sizes:
                try:
                    startup = grow(coord, have, n, MAX_STARTUP_S)
                except TimeoutError as exc:
                    stopped = (f"{n} processes: not up within {MAX_STARTUP_S:g} s ({why(exc)}); "
                               f"agents lost so far: {len(coord.control.lost_agents())}")
                    break
                have = n
                time.sleep(2)  # past the discovery burst of the new processes
                pids = [c.pid for c in coord.children() if c.is_running()]
                c0 = cpu_seconds(pids)
                time.sleep(3)
                idle_pct = (cpu_seconds(pids) - c0) / 3 * 100
                step = Step(n)
                measure_with_cpu(coord, echo, step, reps, idle_s=1.0)
                mem = tree_memory(pids)
                avail = psutil.virtual_memory().available / 2**30
                entry, exit_ = summarize(step.entry_ms), summarize(step.exit_ms)
                row = {"processes": n, "startup_s": startup, "idle_cpu_pct": idle_pct,
                       "entry_ms": entry, "exit_ms": exit_, "rtt_ms": summarize(step.rtt_ms),
                       "agent_cpu_ms_per_command": step.agent_cpu_ms,
                       "coordinator_cpu_ms_per_command": step.coord_cpu_ms,
                       "rss_mib": mem["rss_mib"], "uss_mib": mem["uss_mib"],
                       "coordinator_rss_mib": psutil.Process().memory_info().rss / 2**20,
                       "available_gib": avail, "load_average": list(psutil.getloadavg()),
                       "agents_lost": len(coord.control.lost_agents())}
                rows.append(row)
                report.note(f"{n} processes: up in {startup:.1f} s, idle CPU {idle_pct:.0f} %, "
                            f"entry p50 {entry['p50']:.1f} ms, RSS {mem['rss_mib']:.0f} MiB")
                limits = [(idle_pct > MAX_IDLE_CPU_PCT,
                           f"the idle graph takes {idle_pct:.0f} % of one core "
                           f"(limit {MAX_IDLE_CPU_PCT:g} %)"),
                          (entry["p50"] > MAX_ENTRY_MS,
                           f"entry median {entry['p50']:.0f} ms (limit {MAX_ENTRY_MS:g} ms)"),
                          (avail < MIN_AVAILABLE_GIB,
                           f"{avail:.1f} GiB available (limit {MIN_AVAILABLE_GIB:g} GiB)"),
                          (startup > MAX_STARTUP_S,
                           f"start-up took {startup:.0f} s (limit {MAX_STARTUP_S:g} s)")]
                hit = [why for over, why in limits if over]
                if hit:
                    stopped = f"after {n} processes: " + "; ".join(hit)
                    break
        finally:
            echo.close()
    report.table("per step (ms for barriers; MiB summed over the node processes)",
                 ["processes", "up in s", "idle CPU %", "entry p50", "entry p99", "exit p50",
                  "exit p99", "agent CPU ms/cmd", "coord CPU ms/cmd", "RSS MiB", "USS MiB",
                  "USS MiB/proc", "available GiB", "agents lost"],
                 [[r["processes"], r["startup_s"], r["idle_cpu_pct"], r["entry_ms"]["p50"],
                   r["entry_ms"]["p99"], r["exit_ms"]["p50"], r["exit_ms"]["p99"],
                   r["agent_cpu_ms_per_command"], r["coordinator_cpu_ms_per_command"],
                   r["rss_mib"], r["uss_mib"], r["uss_mib"] / r["processes"],
                   r["available_gib"], r["agents_lost"]] for r in rows])
    report.note(f"growth stopped: {stopped}")
    report.data.update(steps=rows, stopped=stopped, limits={
        "max_startup_s": MAX_STARTUP_S, "max_idle_cpu_pct": MAX_IDLE_CPU_PCT,
        "max_entry_ms": MAX_ENTRY_MS, "min_available_gib": MIN_AVAILABLE_GIB})
    if rows:
        xs = [r["processes"] for r in rows]
        report.lines(xs, {"entry p50 (ms)": [r["entry_ms"]["p50"] for r in rows],
                          "entry p99 (ms)": [r["entry_ms"]["p99"] for r in rows],
                          "exit p50 (ms)": [r["exit_ms"]["p50"] for r in rows],
                          "idle graph CPU (% of a core)": [r["idle_cpu_pct"] for r in rows]},
                     xlabel="agent processes", ylabel="ms / %", log_y=True, suffix="_latency",
                     title="Activation latency and idle CPU against graph size")
        report.lines(xs, {"RSS (GiB)": [r["rss_mib"] / 1024 for r in rows],
                          "USS (GiB)": [r["uss_mib"] / 1024 for r in rows]},
                     xlabel="agent processes", ylabel="GiB", suffix="_memory",
                     title="Memory of the node processes against graph size")
    report.save()


if __name__ == "__main__":
    main()
