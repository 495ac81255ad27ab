"""6. kill_node: from the kill to the handle reporting the exit, and a respawn to ``respawned``.

A node process with an agent (``nodes/kill_target.py``), spawned with ``respawn=True``
(restarted ``RESPAWN_DELAY_S`` after each exit), logs its own times: when its node is up,
and when it handles SIGTERM, right before ``os._exit``. Each repetition enters
``kill_node(name, SIGTERM, expect_respawn=True)`` and, inside the block, polls the handle
every millisecond until ``respawned`` is True.

- exit: ``__enter__``'s return (the handle reports the exit) minus the process's own
  exit time; also the handle's ``exited_at`` minus it;
- respawn: the moment ``handle.respawned`` was seen True minus the new process's own
  "node up" time; also the handle's ``respawned_at`` (visible again) minus it.

Targets: ≤ 50 ms (exit) and ≤ 200 ms (respawn) p99 beyond the process's own times.
"""

from __future__ import annotations

import argparse
import json
import signal
import tempfile
import time
from pathlib import Path

from graphs import PYTHON, bench_node, wait_until
from report import Report, summarize

from faultplane import Coordinator, kill_node

NAME = "kill_target"
RESPAWN_DELAY_S = 0.3


def events(log: Path) -> list[dict]:
    if not log.exists():
        return []
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    reps = 4 if args.quick else 20
    report = Report("kill", "6. kill_node latency", quick=args.quick)
    samples: dict[str, list[float]] = {k: [] for k in (
        "exit_reported_ms", "exit_at_ms", "respawned_seen_ms", "respawned_at_ms",
        "process_exit_after_signal_ms", "restart_to_up_ms")}
    evidence: list[str] = []
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        log = Path(tmp) / "target.jsonl"
        child = coord.spawn([PYTHON, bench_node("kill_target.py"), "--name", NAME,
                             "--log", str(log)], name=NAME, respawn=True,
                            respawn_delay=RESPAWN_DELAY_S)
        for _ in range(reps):
            coord.wait_for([f"/{NAME}"], 60)
            pid = child.pid
            wait_until(lambda pid=pid: any(e["pid"] == pid and e["event"] == "up"
                                           for e in events(log)), 60, "the target to be up")
            time.sleep(0.3)
            block = kill_node(f"/{NAME}", signal.SIGTERM, expect_respawn=True,
                              coordinator=coord)
            handle = block.__enter__()
            reported = time.time()
            deadline = time.monotonic() + 30
            seen = None
            while time.monotonic() < deadline:
                if handle.respawned:
                    seen = time.time()
                    break
                time.sleep(0.001)
            block.__exit__(None, None, None)
            new_pid = handle.respawned_pid
            # The graph can show the new node before it logged "up" (which follows its
            # publisher's creation): wait for that line.
            wait_until(lambda p=new_pid: any(e["pid"] == p and e["event"] == "up"
                                             for e in events(log)), 30, "the new run's log")
            log_events = events(log)
            own_exit = next(e["t"] for e in log_events if e["pid"] == pid
                            and e["event"] == "exit")
            up = next((e["t"] for e in log_events if e["pid"] == new_pid
                       and e["event"] == "up"), None)
            samples["exit_reported_ms"].append((reported - own_exit) * 1000)
            assert handle.exited_at is not None and handle.started_at is not None
            samples["exit_at_ms"].append((handle.exited_at - own_exit) * 1000)
            samples["process_exit_after_signal_ms"].append((own_exit - handle.started_at) * 1000)
            new_run = next((r for r in child.runs if r.pid == new_pid), None)
            if up is not None and seen is not None:
                samples["respawned_seen_ms"].append((seen - up) * 1000)
                if handle.respawned_at is not None:
                    samples["respawned_at_ms"].append((handle.respawned_at - up) * 1000)
                if new_run is not None:
                    samples["restart_to_up_ms"].append((up - new_run.started_at) * 1000)
            evidence.append(f"{handle.respawn_evidence}/{handle.respawn_visibility}")
        report.note(f"{reps} kills; respawn evidence/visibility: "
                    + ", ".join(f"{e} x{evidence.count(e)}" for e in sorted(set(evidence))))
    labels = {
        "exit_reported_ms": "kill_node entry returned - process's own exit",
        "exit_at_ms": "handle.exited_at - process's own exit",
        "process_exit_after_signal_ms": "(the process's own: exit - signal)",
        "respawned_seen_ms": "handle.respawned seen True - new node up",
        "respawned_at_ms": "handle.respawned_at (visible) - new node up",
        "restart_to_up_ms": "(the process's own: node up - start)",
    }
    report.distribution_table(
        f"ms, {reps} SIGTERM kills with respawn (delay {RESPAWN_DELAY_S:g} s)", labels, samples)
    report.data.update(samples=samples, reps=reps, evidence=evidence)
    report.target("exit reported beyond the process's own exit, p99",
                  summarize(samples["exit_reported_ms"])["p99"], 50.0, "ms")
    report.target("respawned True beyond the new node being up, p99",
                  summarize(samples["respawned_seen_ms"])["p99"], 200.0, "ms")
    report.target("respawned_at (node visible again) beyond the new node being up, p99",
                  summarize(samples["respawned_at_ms"])["p99"], 200.0, "ms")
    report.save()


if __name__ == "__main__":
    main()
