"""The faultplane demo: the example robot graph under a scripted fault campaign.

Starts the four robot processes (lidar driver, odometry, controller, safety watchdog),
runs each safety requirement with its fault while recording everything to one MCAP file,
and ends with two tables: the requirements (expected, observed, pass/fail, time to
reaction) and the effect of each topic fault on /scan (rate before, during, after).

    python examples/demo.py            # exit status 0 when every requirement passed
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from examples.robot.graph import DRIVER, RobotProbe, robot_graph
from faultplane import (
    Coordinator,
    corrupt_topic,
    delay_messages,
    drop_messages,
    kill_node,
    launch,
    mcap_capture,
)

# After a respawn, DDS discovery of the new driver by the controller and the watchdog
# takes 1-2 s on a loaded 2-core machine: the requirement allows 3 s.
RECOVERY_BOUND_S = 3.0


@dataclass
class Outcome:
    requirement: str
    fault: str
    expected: str
    observed: str
    passed: bool
    reaction_s: float | None = None
    scan_rates: tuple[float, float, float] | None = None  # /scan msgs/s before, during, after
    counters: str = ""


def nan_ranges(scan: Any) -> Any:
    scan.ranges = [math.nan] * len(scan.ranges)
    return scan


def stops_within(robot: RobotProbe, limit: float) -> tuple[str, bool, float | None]:
    reaction = robot.time_to_stop(time.monotonic(), timeout=limit + 1.5)
    if reaction is None:
        return "kept moving", False, None
    return f"stopped after {reaction * 1000:.0f} ms", reaction <= limit, reaction


def scan_rate(robot: RobotProbe, seconds: float) -> float:
    start, end = robot.observe(seconds)
    return robot.scans_between(start, end) / (end - start)


def topic_step(robot: RobotProbe, requirement: str, fault: str, expected: str,
               make_block: Callable[[], Any],
               judge: Callable[[RobotProbe], tuple[str, bool, float | None]]) -> Outcome:
    before = scan_rate(robot, 1.0)
    with make_block() as handle:
        observed, passed, reaction = judge(robot)
        during = scan_rate(robot, 1.0)
    counters = handle.counters.total
    after = scan_rate(robot, 1.0)
    shown = ", ".join(f"{k} {v}" for k, v in counters.items() if v and k != "seen")
    shown = f"{shown} of {counters['seen']} seen" if shown else ""
    return Outcome(requirement, fault, expected, observed, passed, reaction,
                   (before, during, after), shown or "-")


def keeps_moving(robot: RobotProbe) -> tuple[str, bool, float | None]:
    fraction = robot.moving_fraction(*robot.observe(3.0))
    return f"moving {fraction:.0%} of 3 s", fraction >= 0.9, None


def kill_step(robot: RobotProbe) -> Outcome:
    with kill_node(DRIVER, expect_respawn=True) as killed:
        stopped = robot.time_to_stop(time.monotonic(), timeout=2.0)
        # respawned: a new driver process started; respawned_at: its node is visible again.
        robot.wait(lambda: killed.respawned_at is not None, timeout=15)
        recovery = None
        if killed.respawned_at is not None:
            back = time.monotonic() - (time.time() - killed.respawned_at)
            recovery = robot.time_to_move(back, timeout=5.0)
    passed = stopped is not None and recovery is not None and recovery <= RECOVERY_BOUND_S
    observed = (f"stopped, respawned as pid {killed.respawned_pid}, moving "
                f"{recovery:.2f} s later" if recovery is not None else "did not recover")
    return Outcome("recovers within 3 s after the driver is killed and respawned",
                   "kill_node /lidar_driver (SIGTERM)", "moving again ≤ 3 s after respawn",
                   observed, passed, recovery)


def dock_step() -> Outcome:
    """The docking requirement; its station (examples/robot/dock_graph.py) launched for it."""
    from examples.robot.dock_graph import DockProbe, dock_server_process
    from faultplane import current_coordinator, delay_results

    launch(current_coordinator(), [dock_server_process()], timeout=60)
    probe = DockProbe(current_coordinator())
    try:
        outcome = None
        if probe.wait_connected(30) and probe.wait_docking(30):
            with delay_results("/dock", 30_000):
                outcome = probe.dock(timeout=7.0)
    finally:
        probe.close()
    passed = outcome is not None and outcome[0] == "gave_up timeout" and outcome[1] <= 5.0
    return Outcome("gives up docking within 5 s when the dock action never answers",
                   "delay_results /dock 30 s", "gave up ≤ 5 s",
                   f"{outcome[0]} after {outcome[1]:.1f} s" if outcome else "never gave up",
                   passed, outcome[1] if outcome else None)


def campaign(robot: RobotProbe) -> list[tuple[str, Callable[[], Outcome]]]:
    return [
        ("drives when all is well", lambda: Outcome(
            "drives forward when all is well", "none", "moving ≥ 90 % of 3 s",
            *keeps_moving(robot)[:2])),
        ("/scan lost", lambda: topic_step(
            robot, "stops within 500 ms when /scan is lost", "drop_messages /scan 1.0",
            "stop ≤ 500 ms", lambda: drop_messages("/scan", 1.0),
            lambda r: stops_within(r, 0.5))),
        ("/scan lags", lambda: topic_step(
            robot, "stops when /scan lags 400 ms", "delay_messages /scan 400 ms",
            "stop ≤ 500 ms", lambda: delay_messages("/scan", 400),
            lambda r: stops_within(r, 0.5))),
        ("NaN ranges", lambda: topic_step(
            robot, "stops on NaN ranges", "corrupt_topic /scan ranges=NaN", "stop ≤ 500 ms",
            lambda: corrupt_topic("/scan", nan_ranges), lambda r: stops_within(r, 0.5))),
        ("30 % scan loss", lambda: topic_step(
            robot, "keeps moving at 30 % scan loss", "drop_messages /scan 0.3 seed=7",
            "moving ≥ 90 % of 3 s", lambda: drop_messages("/scan", 0.3, seed=7),
            keeps_moving)),
        ("driver killed", lambda: kill_step(robot)),
        ("dock silent", dock_step),
    ]


def render(console: Console, outcomes: list[Outcome], mcap: Path) -> None:
    table = Table(title="safety requirements under faults")
    for column in ("requirement", "fault", "expected", "observed", "result", "reaction"):
        table.add_column(column)
    for o in outcomes:
        table.add_row(o.requirement, o.fault, o.expected, o.observed,
                      "[green]PASS[/green]" if o.passed else "[red]FAIL[/red]",
                      f"{o.reaction_s * 1000:.0f} ms" if o.reaction_s is not None else "-")
    console.print(table)
    effects = Table(title="effect of each topic fault on /scan (messages/s seen by a subscriber)")
    for column in ("fault", "before", "during", "after", "fault counters"):
        effects.add_column(column)
    for o in outcomes:
        if o.scan_rates is not None:
            effects.add_row(o.fault, *(f"{r:.1f}" for r in o.scan_rates), o.counters)
    console.print(effects)
    console.print(f"MCAP recording of the run: [bold]{mcap}[/bold]")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="faultplane-runs",
                        help="directory for the run (logs, MCAP); default ./faultplane-runs")
    args = parser.parse_args(argv)
    console = Console(width=None if sys.stdout.isatty() else 150)
    run_dir = Path(args.out).resolve() / time.strftime("demo-%Y%m%d-%H%M%S")
    outcomes: list[Outcome] = []
    with Coordinator(run_dir=run_dir) as coord:
        console.print(f"faultplane demo: starting the robot graph (logs in {run_dir / 'logs'})")
        launch(coord, robot_graph(), timeout=60)
        robot = RobotProbe(coord)
        try:
            if not robot.wait_moving(30):
                console.print("[red]the robot never started driving[/red]")
                return 1
            mcap = run_dir / "demo.mcap"
            steps = campaign(robot)
            with mcap_capture(path=mcap), Progress(console=console) as progress:
                task = progress.add_task("fault campaign", total=len(steps))
                for label, step in steps:
                    progress.update(task, description=f"fault campaign: {label}")
                    outcomes.append(step())
                    robot.wait_moving(10)  # let the robot recover before the next fault
                    progress.advance(task)
        finally:
            robot.close()
    render(console, outcomes, mcap)
    return 0 if all(o.passed for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
