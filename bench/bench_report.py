"""14. faultplane report: the time to write the report of a 10-minute capture of the
example robot.

The capture is synthesized, not recorded live: the capture's own writer
(``CaptureWriter``, via ``tests/synthetic_capture.py``) writes 10 minutes of the robot's
five topics at their rates (/scan 20 Hz, /odom, /cmd_vel, /safety/state 50 Hz,
/cmd_vel_nav 20 Hz; real CDR of their types, ~114k messages), with a fault every 30 s
(in turn a total and a seeded /scan drop, a delay, a corruption, a kill of the driver:
16 bands and 12 markers), so the figure does not wait 10 minutes for the robot. Measured per
repetition, in one process (matplotlib imported by the first):

- reading: ``load_run`` (the summary, every channel's log times, the timeline);
- the whole report: ``render_report`` (reading, five SVG plots, the page, the write).

Target: the report of a 10-minute run within 10 s (a test's teardown with
``--faultplane-report`` should not take longer than the run did to set up).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from report import Report

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.synthetic_capture

from faultplane.report import load_run, render_report
from tests.synthetic_capture import write_robot_capture

DURATION_S = 600.0
TARGET_S = 10.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    reps = 2 if args.quick else 5
    report = Report("report", "14. faultplane report of a 10-minute capture",
                    quick=args.quick)
    samples: dict[str, list[float]] = {"read_s": [], "render_s": []}
    with tempfile.TemporaryDirectory() as tmp:
        capture = Path(tmp) / "robot-10min.mcap"
        started = time.perf_counter()
        written = write_robot_capture(capture, DURATION_S)
        synthesized = time.perf_counter() - started
        page = Path(tmp) / "robot-10min.html"
        for _ in range(reps):
            started = time.perf_counter()
            run = load_run(capture)
            samples["read_s"].append(time.perf_counter() - started)
            started = time.perf_counter()
            render_report(capture, page)
            samples["render_s"].append(time.perf_counter() - started)
        sizes = {"capture_mib": capture.stat().st_size / 2**20,
                 "page_kib": page.stat().st_size / 2**10}
    messages = sum(written.counts.values())
    report.distribution_table(
        f"seconds, {reps} reports of a {DURATION_S / 60:g}-minute capture ({messages} "
        f"messages, {len(run.bands)} fault bands, {len(run.markers)} markers)",
        {"read_s": "reading the capture (load_run)",
         "render_s": "the whole report (render_report: read, plot, write)"}, samples)
    report.table("files", ["what", "size"],
                 [["capture (zstd)", f"{sizes['capture_mib']:.1f} MiB"],
                  ["report page", f"{sizes['page_kib']:.0f} KiB"],
                  ["synthesizing the capture", f"{synthesized:.1f} s"]])
    report.note("the first repetition includes importing matplotlib")
    report.target("report of a 10-minute capture (median)",
                  sorted(samples["render_s"])[len(samples["render_s"]) // 2], TARGET_S, "s")
    report.data.update(samples=samples, reps=reps, messages=messages, sizes=sizes,
                       synthesized_s=synthesized, duration_s=DURATION_S)
    report.save()


if __name__ == "__main__":
    main()
