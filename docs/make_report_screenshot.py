"""Make docs/report_screenshot.png, the README's picture of a report, from a real run.

Launches the example robot (examples/robot), records a capture around four faults
(a total /scan drop, a seeded 30 % drop, a 400 ms delay, a kill of the lidar driver
with its respawn), writes its report as the pytest plugin would for a passing test
marked with two requirements, renders the page in headless Chromium and keeps the top
of it. Needs the `report` extra and Chromium (tools/bootstrap.sh installs both).

    .venv/bin/python docs/make_report_screenshot.py [--keep DIR]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # examples.robot, tests.browser

from examples.robot.graph import DRIVER, robot_graph  # noqa: E402
from faultplane import (  # noqa: E402
    Coordinator,
    delay_messages,
    drop_messages,
    kill_node,
    launch,
    mcap_capture,
)
from faultplane.report import TestOutcome, render_report  # noqa: E402
from tests.browser import Browser, find_chromium  # noqa: E402

OUT = ROOT / "docs" / "report_screenshot.png"


def wait_for(capture: object, topic: str, more: int) -> None:
    have = capture.count(topic)  # type: ignore[attr-defined]
    if not capture.wait_for(topic, have + more, 30):  # type: ignore[attr-defined]
        raise SystemExit(f"no {more} more messages on {topic} within 30 s")


def record(directory: Path) -> Path:
    with Coordinator(run_dir=directory / "run") as coord:
        launch(coord, robot_graph(), timeout=60)
        with mcap_capture(directory / "robot.mcap",
                          topics=["/scan", "/cmd_vel", "/safety/state"]) as cap:
            wait_for(cap, "/scan", 40)
            with drop_messages("/scan", 1.0, seed=1):
                time.sleep(1.5)  # the watchdog stops the robot; nothing to wait for
            wait_for(cap, "/scan", 40)
            with drop_messages("/scan", 0.3, seed=7):
                wait_for(cap, "/scan", 40)
            wait_for(cap, "/scan", 20)
            with delay_messages("/scan", 400):
                wait_for(cap, "/scan", 30)
            wait_for(cap, "/scan", 20)
            with kill_node(DRIVER, expect_respawn=True) as killed:
                deadline = time.monotonic() + 20
                while killed.respawned_at is None and time.monotonic() < deadline:
                    time.sleep(0.05)
            wait_for(cap, "/scan", 40)
        return cap.path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, help="also keep the capture and report here")
    args = parser.parse_args()
    chromium = find_chromium()
    if chromium is None:
        raise SystemExit("no Chromium: install Debian's chromium package")
    with tempfile.TemporaryDirectory() as tmp:
        capture = record(Path(tmp))
        test = TestOutcome("examples/tests/test_robot_safety.py::test_stops_when_scan_fails",
                           "passed", ["SAF-12", "SAF-14"])
        page = render_report(capture, Path(tmp) / "report.html", test=test)
        with Browser(chromium, width=1100, height=1400) as browser:
            browser.open(page)
            browser.screenshot(OUT, full_page=False)
        if args.keep:
            args.keep.mkdir(parents=True, exist_ok=True)
            shutil.copy(capture, args.keep)
            shutil.copy(page, args.keep)
    print(OUT)


if __name__ == "__main__":
    main()
