"""Run every faultplane benchmark, then print the targets of all of them in one table.

Usage: python bench/run_all.py [--quick] [--only publish,delay,...] [--skip scale,...]

Each benchmark runs in its own process (its own Coordinator and rclpy state), in an
order that puts the noise-sensitive micro-benchmarks first and the heaviest (scale)
last. Each writes ``bench/results/<name>.json`` (and plots); this runner adds
``bench/results/summary.json`` and the whole console output in
``bench/results/run_all.log``. A missed target is a result, not a failure: the exit
status is non-zero only if a benchmark crashed or timed out.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from report import RESULTS_DIR, Report, console, fmt, git_state, machine

BENCH = Path(__file__).resolve().parent
# (result name, script); the order they run in.
BENCHMARKS = [
    ("hot_path", "profile_hot_path.py"),
    ("publish", "bench_publish.py"),
    ("fault_cost", "bench_fault_cost.py"),
    ("delay", "bench_delay.py"),
    ("native", "bench_native.py"),
    ("native_services", "bench_native_services.py"),
    ("partition", "bench_partition.py"),
    ("fields", "bench_fields.py"),
    ("services", "bench_services.py"),
    ("actions", "bench_actions.py"),
    ("params_clock", "bench_params_clock.py"),
    ("limits", "bench_limits.py"),
    ("activation", "bench_activation.py"),
    ("time_to_effect", "bench_time_to_effect.py"),
    ("kill", "bench_kill.py"),
    ("pause", "bench_pause.py"),
    ("failsafe", "bench_failsafe.py"),
    ("footprint", "bench_footprint.py"),
    ("capture", "bench_capture.py"),
    ("watch", "bench_watch.py"),
    ("report", "bench_report.py"),
    ("multihost", "bench_multihost.py"),
    ("scale", "bench_scale.py"),
]
TIMEOUT_S = {"quick": 300, "full": 900}
# Benchmarks that start two graphs of 16 processes (native: its activation section).
LONGER_TIMEOUT_S = {"native": {"quick": 600, "full": 1800}}


def run(name: str, script: str, quick: bool, log: object) -> tuple[str, float]:
    """Run one benchmark, echoing and logging its output; its status and duration."""
    argv = [sys.executable, "-u", str(BENCH / script)] + (["--quick"] if quick else [])
    env = dict(os.environ, COLUMNS="150")
    started = time.monotonic()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=BENCH.parent)
    assert proc.stdout is not None
    deadline = started + LONGER_TIMEOUT_S.get(name, TIMEOUT_S)["quick" if quick else "full"]
    status = "ok"
    for line in proc.stdout:
        sys.stdout.write(line)
        log.write(line)  # type: ignore[attr-defined]
        if time.monotonic() > deadline:
            proc.kill()
            status = "timeout"
            break
    code = proc.wait()
    if status == "ok" and code != 0:
        status = f"failed (exit {code})"
    return status, time.monotonic() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs (about 3 minutes)")
    parser.add_argument("--only", default="", help="comma-separated benchmark names")
    parser.add_argument("--skip", default="", help="comma-separated benchmark names")
    args = parser.parse_args()
    only = {n for n in args.only.split(",") if n}
    skip = {n for n in args.skip.split(",") if n}
    unknown = (only | skip) - {n for n, _ in BENCHMARKS}
    if unknown:
        parser.error(f"unknown benchmark(s): {', '.join(sorted(unknown))}")
    chosen = [(n, s) for n, s in BENCHMARKS if (not only or n in only) and n not in skip
              and (BENCH / s).exists()]
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    started = time.time()
    load_start = os.getloadavg()
    statuses: dict[str, dict[str, object]] = {}
    with open(RESULTS_DIR / "run_all.log", "w") as log:
        for name, script in chosen:
            result = RESULTS_DIR / f"{name}.json"
            result.unlink(missing_ok=True)
            status, duration = run(name, script, args.quick, log)
            statuses[name] = {"status": status, "duration_s": round(duration, 1)}

    rows = []
    summary_targets = []
    for name, _ in chosen:
        path = RESULTS_DIR / f"{name}.json"
        doc = json.loads(path.read_text()) if path.exists() else {}
        load = doc.get("load_average_start", [float("nan")])[0]
        targets = doc.get("targets", [])
        if not targets:
            rows.append([name, "(no target)", "-", "-", str(statuses[name]["status"]),
                         fmt(load, 2)])
        for t in targets:
            rows.append([name, t["name"], f"{fmt(t['value'])} {t['unit']}",
                         f"{t['op']} {fmt(t['limit'])} {t['unit']}",
                         "[green]met" if t["met"] else "[red]MISSED", fmt(load, 2)])
            summary_targets.append(dict(t, benchmark=name))
    report = Report("summary", "All benchmarks", quick=args.quick)
    report.table("every target (load: 1-minute load average when the benchmark started)",
                 ["benchmark", "target", "measured", "bound", "result", "load"], rows, left=2)
    report.table("benchmarks", ["benchmark", "status", "seconds"],
                 [[n, str(s["status"]), s["duration_s"]] for n, s in statuses.items()])
    report.data.update(benchmarks=statuses, targets=summary_targets, git=git_state(),
                       total_s=round(time.time() - started, 1),
                       load_average_run_start=list(load_start))
    report.save()
    met = sum(1 for t in summary_targets if t["met"])
    console.print(f"{met} of {len(summary_targets)} targets met; machine: "
                  f"{machine()['nproc']} cores, {machine()['cpu']}; "
                  f"{report.data['total_s']:.0f} s in all")
    if any(s["status"] != "ok" for s in statuses.values()):
        sys.exit(1)


if __name__ == "__main__":
    main()
