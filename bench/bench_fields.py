"""21. corrupt_topic(fields=): the cost of declarative field edits, per message.

- Python agent (in process, no middleware): what the corrupt_fields stage adds to a
  publish of a 720-beam sensor_msgs/LaserScan: the copy of the message
  (``copy_message``) and the edits (``FieldEditor.apply``) for ranges NaN, ranges with
  seeded noise (one gaussian draw per beam), and a string and a number replaced; beside
  it a Python mutator doing the NaN edit by hand, for scale.
- Native process: ``rcl_publish`` of a small std_msgs/String in the C probe
  (``nodes/native_publish_probe.c``) on the shim with ``fields={"data": "edited"}``
  (serialize, deserialize into a fresh message, edit, publish the copy) against the
  shim idle, in processes started alternately.

No targets: the issue sets none; the figures say what an edit costs next to a publish.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import tempfile
import time
from pathlib import Path

from bench_native import figures, probe
from graphs import wait_until
from report import Report

from faultplane import Coordinator, corrupt_topic
from faultplane_agent import native
from faultplane_agent.field_edits import FieldEditor
from faultplane_agent.interceptors.corrupt import copy_message

BENCH = Path(__file__).resolve().parent
BEAMS = 720


def per_call_us(call: object, repeat: int) -> float:
    """The median over 5 runs of ``repeat`` calls, in µs per call."""
    runs = []
    for _ in range(5):
        started = time.perf_counter()
        for _ in range(repeat):
            call()  # type: ignore[operator]
        runs.append((time.perf_counter() - started) / repeat * 1e6)
    return statistics.median(runs)


def python_costs(repeat: int) -> list[list[object]]:
    from sensor_msgs.msg import LaserScan

    scan = LaserScan()
    scan.ranges = [1.0] * BEAMS
    scan.header.frame_id = "laser"
    cases = {
        "ranges NaN": [{"path": "ranges", "op": "nan"}],
        "ranges + noise(sigma=0.5)": [{"path": "ranges", "op": "noise", "sigma": 0.5,
                                       "mean": 0.0}],
        "frame_id and range_max set": [
            {"path": "header.frame_id", "op": "set", "value": "wrong"},
            {"path": "range_max", "op": "set", "value": 7.0}],
    }
    copy_us = per_call_us(lambda: copy_message(scan), repeat)
    rows: list[list[object]] = [["copy_message alone", copy_us]]
    for name, edits in cases.items():
        editor = FieldEditor(edits, 7, "/scan")
        key = editor.published_key("/lidar#0", 1)
        rows.append([f"copy + {name}",
                     per_call_us(lambda e=editor, k=key: e.apply(copy_message(scan), k),
                                 repeat)])

    def by_hand(msg: LaserScan) -> LaserScan:
        msg.ranges = [math.nan] * len(msg.ranges)
        return msg

    rows.append(["copy + a mutator setting ranges NaN",
                 per_call_us(lambda: by_hand(copy_message(scan)), repeat)])
    return rows


def native_costs(coord: Coordinator, tmp: str, pairs: int, blocks: int,
                 size: int) -> dict[str, list[float]]:
    exe = str(native.compile_c_node(BENCH / "nodes" / "native_publish_probe.c",
                                    Path(tmp) / "probe"))
    shim = coord.env(native=True)
    samples: dict[str, list[float]] = {"idle": [], "fields": []}
    for i in range(pairs):
        samples["idle"] += probe([exe, "probe_idle", "/bench_fields_idle", str(blocks),
                                  str(size)], shim)
        start = Path(tmp) / f"start{i}"
        child = coord.spawn([exe, "probe_fields", "/bench_fields", str(blocks), str(size),
                             str(start)], native=True)
        coord.wait_for(["/probe_fields"], 60)
        wait_until(lambda: any(p["topic"] == "/bench_fields" for a in coord.agents()
                               for p in a.publishers), 60, "the probe's publisher")
        with corrupt_topic("/bench_fields", fields={"data": "edited"}):
            start.write_text("1")
            if child.wait(300) != 0:
                raise RuntimeError(f"fields probe failed: {child.log_tail(20)}")
        samples["fields"] += figures(child.log_path.read_text())
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    repeat, pairs, blocks, size = (200, 1, 5, 1000) if args.quick else (2000, 4, 20, 5000)
    report = Report("fields", "21. corrupt_topic(fields=): per-message cost",
                    quick=args.quick)
    rows = python_costs(repeat)
    report.table(f"Python agent: µs per {BEAMS}-beam LaserScan (median of 5 x {repeat})",
                 ["work", "µs/message"], rows)
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        samples = native_costs(coord, tmp, pairs, blocks, size)
    medians = {k: statistics.median(v) for k, v in samples.items()}
    report.table(f"native: ns per rcl_publish of a small String ({pairs * blocks} blocks "
                 f"of {size})", ["configuration", "ns/publish", "added"],
                 [["shim, no fault", medians["idle"], "-"],
                  ['shim, fields={"data": "edited"}', medians["fields"],
                   medians["fields"] - medians["idle"]]])
    report.data.update(python=rows, native_samples=samples, native_medians=medians,
                       load=os.getloadavg())
    report.save()


if __name__ == "__main__":
    main()
