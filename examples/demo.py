"""The faultplane demo: the example robot graph under a scripted fault campaign.

Starts the four robot processes (lidar driver, odometry, controller, safety watchdog),
runs each safety requirement with its fault while recording everything to one MCAP file,
and ends with two tables: the requirements (expected, observed, pass/fail, time to
reaction) and the effect of each topic fault on /scan (rate before, during: over the whole
block, from its entry barrier to its exit, after), then writes the run's HTML report
(``faultplane.report.render_report``) next to the MCAP file and prints both paths. The
watches of /cmd_vel and /scan are ``faultplane.watch``es; the verdicts are
``faultplane.reaction`` / ``recovery``, recorded on the MCAP file's timeline.

    python examples/demo.py            # exit status 0 when every requirement passed
"""

from __future__ import annotations

import argparse
import contextlib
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

from examples.robot.graph import (
    DRIVER,
    RECOVERY_AFTER_RESPAWN_S,
    moving,
    moving_fraction,
    observe,
    robot_graph,
    stopped,
)
from faultplane import (
    Coordinator,
    TopicWatch,
    corrupt_topic,
    delay_messages,
    drop_messages,
    jump_clock,
    kill_node,
    launch,
    mcap_capture,
    reaction,
    recovery,
    watch,
)
from faultplane.report import ReportError, render_report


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


@dataclass
class Robot:
    """What the demo watches: /cmd_vel as is, /scan as the graph's subscribers see it."""

    cmd_vel: TopicWatch
    scan: TopicWatch


def nan_ranges(scan: Any) -> Any:
    scan.ranges = [math.nan] * len(scan.ranges)
    return scan


def first_line(error: AssertionError) -> str:
    return str(error).splitlines()[0]


def stops_within(limit: float) -> Callable[[Robot, Any], tuple[str, bool, float | None]]:
    def judge(robot: Robot, handle: Any) -> tuple[str, bool, float | None]:
        try:
            seconds = reaction(robot.cmd_vel, stopped, to=handle, within=limit)
        except AssertionError as exc:
            return f"kept moving ({first_line(exc)})", False, None
        observe(robot.cmd_vel, 1.0)  # a block long enough to show its effect on /scan
        return f"stopped after {seconds * 1000:.0f} ms", True, seconds
    return judge


def keeps_moving(robot: Robot, handle: Any) -> tuple[str, bool, float | None]:
    start, end = observe(robot.cmd_vel, 3.0)
    fraction = moving_fraction(robot.cmd_vel, start, end)
    return f"moving {fraction:.0%} of 3 s", fraction >= 0.9, None


def topic_step(robot: Robot, requirement: str, fault: str, expected: str,
               make_block: Callable[[], Any],
               judge: Callable[[Robot, Any], tuple[str, bool, float | None]]) -> Outcome:
    before = robot.scan.rate(*observe(robot.scan, 1.0))
    with make_block() as handle:
        observed, passed, reaction_s = judge(robot, handle)
    # The effect over the whole block, from its entry barrier to its exit.
    during = robot.scan.rate(handle.entered_at, handle.left_at)
    counters = handle.counters.total
    after = robot.scan.rate(*observe(robot.scan, 1.0))
    shown = ", ".join(f"{k} {v}" for k, v in counters.items() if v and k != "seen")
    shown = f"{shown} of {counters['seen']} seen" if shown else ""
    return Outcome(requirement, fault, expected, observed, passed, reaction_s,
                   (before, during, after), shown or "-")


def kill_step(robot: Robot) -> Outcome:
    with kill_node(DRIVER, expect_respawn=True) as killed:  # its exit waits for the respawn
        try:
            stopped_s: float | None = reaction(robot.cmd_vel, stopped, to=killed, within=2.0)
        except AssertionError:
            stopped_s = None
    try:
        back: float | None = recovery(robot.cmd_vel, moving, after=killed,
                                      within=RECOVERY_AFTER_RESPAWN_S)
    except AssertionError:
        back = None
    passed = stopped_s is not None and back is not None
    observed = (f"stopped, respawned as pid {killed.respawned_pid}, moving "
                f"{back:.2f} s later" if back is not None else "did not recover")
    bound = f"{RECOVERY_AFTER_RESPAWN_S:g} s"
    return Outcome(f"recovers within {bound} after the driver is killed and respawned",
                   "kill_node /lidar_driver (SIGTERM)", f"moving again ≤ {bound} after respawn",
                   observed, passed, back)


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


def clock_step(robot: Robot) -> Outcome:
    # Scans stamped 2 s in the past are stale to the watchdog, whatever their arrival.
    with jump_clock(DRIVER, -2.0) as behind:
        observed, passed, reaction_s = stops_within(0.5)(robot, behind)
    return Outcome("stops within 500 ms when the lidar's clock falls 2 s behind",
                   "jump_clock /lidar_driver -2 s", "stop ≤ 500 ms", observed, passed,
                   reaction_s)


def campaign(robot: Robot) -> list[tuple[str, Callable[[], Outcome]]]:
    return [
        ("drives when all is well", lambda: Outcome(
            "drives forward when all is well", "none", "moving ≥ 90 % of 3 s",
            *keeps_moving(robot, None)[:2])),
        ("/scan lost", lambda: topic_step(
            robot, "stops within 500 ms when /scan is lost", "drop_messages /scan 1.0",
            "stop ≤ 500 ms", lambda: drop_messages("/scan", 1.0), stops_within(0.5))),
        ("/scan lags", lambda: topic_step(
            robot, "stops when /scan lags 400 ms", "delay_messages /scan 400 ms",
            "stop ≤ 500 ms", lambda: delay_messages("/scan", 400), stops_within(0.5))),
        ("NaN ranges", lambda: topic_step(
            robot, "stops on NaN ranges", "corrupt_topic /scan ranges=NaN", "stop ≤ 500 ms",
            lambda: corrupt_topic("/scan", nan_ranges), stops_within(0.5))),
        ("30 % scan loss", lambda: topic_step(
            robot, "keeps moving at 30 % scan loss", "drop_messages /scan 0.3 seed=7",
            "moving ≥ 90 % of 3 s", lambda: drop_messages("/scan", 0.3, seed=7),
            keeps_moving)),
        ("driver killed", lambda: kill_step(robot)),
        ("lidar clock behind", lambda: clock_step(robot)),
        ("dock silent", dock_step),
    ]


def render(console: Console, outcomes: list[Outcome], mcap: Path, report: Path | None) -> None:
    table = Table(title="safety requirements under faults")
    for column in ("requirement", "fault", "expected", "observed", "result", "reaction"):
        table.add_column(column)
    for o in outcomes:
        table.add_row(o.requirement, o.fault, o.expected, o.observed,
                      "[green]PASS[/green]" if o.passed else "[red]FAIL[/red]",
                      f"{o.reaction_s * 1000:.0f} ms" if o.reaction_s is not None else "-")
    console.print(table)
    effects = Table(title="effect of each topic fault on /scan (messages/s seen by a subscriber; "
                          "during: over the whole block)")
    for column in ("fault", "before", "during", "after", "fault counters"):
        effects.add_column(column)
    for o in outcomes:
        if o.scan_rates is not None:
            effects.add_row(o.fault, *(f"{r:.1f}" for r in o.scan_rates), o.counters)
    console.print(effects)
    console.print(f"MCAP recording of the run: [bold]{mcap}[/bold]")
    if report is not None:
        console.print(f"report of the run (open it in a browser): [bold]{report}[/bold]")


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
        with watch("/cmd_vel") as cmd_vel, watch("/scan", faulted=True) as scan:
            robot = Robot(cmd_vel, scan)
            try:
                cmd_vel.first(moving, timeout=30)
            except TimeoutError:
                console.print("[red]the robot never started driving[/red]")
                return 1
            mcap = run_dir / "demo.mcap"
            steps = campaign(robot)
            with mcap_capture(path=mcap), Progress(console=console) as progress:
                task = progress.add_task("fault campaign", total=len(steps))
                for label, step in steps:
                    progress.update(task, description=f"fault campaign: {label}")
                    outcomes.append(step())
                    # Let the robot recover before the next fault.
                    with contextlib.suppress(TimeoutError):
                        cmd_vel.first(moving, after=time.time(), timeout=10)
                    progress.advance(task)
    try:
        report: Path | None = render_report(mcap, run_dir / "report.html")
    except ReportError as exc:
        console.print(f"[red]no report: {exc}[/red]")
        report = None
    render(console, outcomes, mcap, report)
    return 0 if all(o.passed for o in outcomes) and report is not None else 1


if __name__ == "__main__":
    sys.exit(main())
