"""8. Agent footprint: start time and imports added to a node process, RSS, idle CPU.

Node processes without and with an agent, side by side:

- imports: ``python -X importtime -c "import rclpy.node"``: cumulative µs of the
  bootstrap's ``sitecustomize`` (which starts the agent: its imports, wrapt, the rclpy
  hook, the Zenoh session thread), of ``site`` (which imports it) and of ``rclpy.node``,
  and the wall time of that whole process (start, import, exit);
- start: an idle node (``nodes/idle_node.py``) started until its publisher exists, then
  exiting: wall time from spawn to ready, CPU seconds at ready, and from ready to the
  process's exit (the agent closes its Zenoh session at exit). Started alternately;
- steady state: idle nodes of each kind kept running side by side for the idle window:
  RSS and USS once the agents are connected, and CPU over the window.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from graphs import PYTHON, bench_node, cpu_seconds, tree_memory
from report import Report, summarize

from faultplane import Coordinator

IMPORT_LINE = re.compile(r"import time:\s+(\d+) \|\s+(\d+) \|(\s*)(\S+)")


def import_times(coord: Coordinator, agent: bool) -> dict[str, float]:
    """Cumulative import µs (sitecustomize, site, rclpy.node) for ``import rclpy.node``."""
    t0 = time.perf_counter()
    proc = subprocess.run([PYTHON, "-X", "importtime", "-c", "import rclpy.node"],
                          env=coord.env(agent=agent), capture_output=True, text=True,
                          timeout=120, check=True)
    wall = time.perf_counter() - t0
    found = {"sitecustomize": 0, "site": 0, "rclpy": 0}
    for line in proc.stderr.splitlines():
        m = IMPORT_LINE.match(line)
        if m and m.group(4) in found:  # the outermost sitecustomize is the first one run
            found[m.group(4)] = max(found[m.group(4)], int(m.group(2)))
    return {"sitecustomize_us": found["sitecustomize"], "site_us": found["site"],
            "rclpy_us": found["rclpy"], "process_wall_s": wall}


def start_once(coord: Coordinator, tmp: Path, agent: bool, i: int) -> dict[str, float]:
    ready = tmp / f"ready-{agent}-{i}.json"
    spawned = time.time()
    child = coord.spawn([PYTHON, bench_node("idle_node.py"), "--name", f"start{i}",
                         "--ready-file", str(ready), "--exit-when-ready"],
                        name=f"start-{agent}-{i}", agent=agent)
    if child.wait(120) != 0:
        raise RuntimeError(f"idle_node failed:\n{child.log_tail(20)}")
    info = json.loads(ready.read_text())
    if info["agent_module_loaded"] != agent:
        raise RuntimeError(f"agent={agent} but agent loaded={info['agent_module_loaded']}")
    ended = child.runs[-1].ended_at or time.time()
    return {"ready_s": info["t_ready"] - spawned, "cpu_at_ready_s": info["cpu_s"],
            "ready_to_exit_s": ended - info["t_ready"],
            "maxrss_at_ready_mib": info["maxrss_kib"] / 1024}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    pairs, idle_s, per_kind = (3, 10.0, 2) if args.quick else (8, 60.0, 3)
    report = Report("footprint", "8. Agent footprint", quick=args.quick)
    imports: dict[bool, list[dict[str, float]]] = {False: [], True: []}
    starts: dict[bool, list[dict[str, float]]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        for i in range(pairs):
            for agent in ((False, True) if i % 2 == 0 else (True, False)):
                imports[agent].append(import_times(coord, agent))
                starts[agent].append(start_once(coord, Path(tmp), agent, i))
        report.note(f"{pairs} start pairs done")
        kinds = {agent: [coord.spawn([PYTHON, bench_node("idle_node.py"), "--name",
                                      f"steady_{'a' if agent else 'n'}{i}"],
                                     name=f"steady-{agent}-{i}", agent=agent)
                         for i in range(per_kind)] for agent in (False, True)}
        coord.wait_for([f"/steady_a{i}" for i in range(per_kind)], 60)
        coord.wait_for_graph([f"/steady_n{i}" for i in range(per_kind)], 60)
        time.sleep(3)  # past the start-up transients (discovery, state publication)
        pids = {agent: [c.pid for c in children] for agent, children in kinds.items()}
        memory = {agent: [tree_memory([pid]) for pid in pids[agent]] for agent in pids}
        cpu0 = {agent: [cpu_seconds([pid]) for pid in pids[agent]] for agent in pids}
        time.sleep(idle_s)
        cpu_pct = {agent: [(cpu_seconds([pid]) - c0) / idle_s * 100
                           for pid, c0 in zip(pids[agent], cpu0[agent], strict=True)]
                   for agent in pids}

    def med(rows: list[dict[str, float]], key: str) -> float:
        return statistics.median(r[key] for r in rows)

    table = []
    summary: dict[str, dict[str, float]] = {}
    for label, key, unit, src in (
            ("import sitecustomize (the bootstrap)", "sitecustomize_us", "µs", imports),
            ("import site (includes it)", "site_us", "µs", imports),
            ("import rclpy", "rclpy_us", "µs", imports),
            ("python -c 'import rclpy.node', wall", "process_wall_s", "s", imports),
            ("spawn -> node ready", "ready_s", "s", starts),
            ("CPU at ready", "cpu_at_ready_s", "s", starts),
            ("ready -> process exit", "ready_to_exit_s", "s", starts),
            ("peak RSS at ready", "maxrss_at_ready_mib", "MiB", starts)):
        without, with_agent = med(src[False], key), med(src[True], key)
        summary[key] = {"without": without, "with": with_agent, "added": with_agent - without}
        small = without < 0.01 * with_agent  # a percentage of almost nothing says nothing
        table.append([f"{label} ({unit})", without, with_agent, with_agent - without,
                      "-" if small else f"{100 * (with_agent - without) / without:+.0f} %"])
    for label, key in (("RSS, idle node (MiB)", "rss_mib"), ("USS, idle node (MiB)", "uss_mib")):
        without = statistics.median(m[key] for m in memory[False])
        with_agent = statistics.median(m[key] for m in memory[True])
        summary[key] = {"without": without, "with": with_agent, "added": with_agent - without}
        table.append([label, without, with_agent, with_agent - without,
                      f"{100 * (with_agent - without) / without:+.0f} %"])
    without, with_agent = statistics.median(cpu_pct[False]), statistics.median(cpu_pct[True])
    summary["idle_cpu_pct"] = {"without": without, "with": with_agent,
                               "added": with_agent - without}
    table.append([f"idle CPU over {idle_s:g} s (% of one core)", without, with_agent,
                  with_agent - without, "-"])
    report.table(f"medians: {pairs} starts and imports of each kind, {per_kind} steady idle "
                 "nodes of each kind", ["figure", "no agent", "agent", "added", "added %"],
                 table)
    report.data.update(summary=summary, imports={str(k): v for k, v in imports.items()},
                       starts={str(k): v for k, v in starts.items()},
                       memory={str(k): v for k, v in memory.items()},
                       idle_cpu_pct={str(k): v for k, v in cpu_pct.items()}, idle_s=idle_s,
                       idle_cpu_spread={str(k): summarize(v) for k, v in cpu_pct.items()})
    report.save()


if __name__ == "__main__":
    main()
