"""Capture: recording a 1 kHz topic and a 10 Hz topic of 100 KiB messages loses nothing.

One publisher process (with an agent, as in a test) publishes, for ``--seconds`` (10),
a small ``std_msgs/String`` at 1 kHz on ``/bench/fast`` and a 100 KiB
``sensor_msgs/PointCloud2`` at 10 Hz on ``/bench/cloud``, paced on absolute times, and
writes how many it published of each (its counters). An ``mcap_capture`` in this process
records both. Scenarios:

- ``plain``: the capture alone;
- ``drop``: a seeded ``drop_messages(0.1)`` on the fast topic inside the capture (the
  recorded count must equal published minus the fault's ``dropped`` counter);
- ``stress`` (only with ``--stress``): the fast topic carries 100 KiB messages too
  (100 MB/s), to see where the recorder's limit is on this machine; no target.

Per run: published and recorded counts, lost messages, CPU seconds of the recording
process, reception latency (log time - publish time) percentiles, file size, the time
the block's exit takes (finishing the file), and the writer queue's largest backlog.
Target: zero messages lost in every run of ``plain`` and ``drop``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import psutil
from graphs import PYTHON, wait_until
from report import Report, summarize

from faultplane import Coordinator, drop_messages, mcap_capture

FAST, CLOUD = "/bench/fast", "/bench/cloud"

PUBLISHER = textwrap.dedent("""
    import json, os, sys, time
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import String
    go, out, seconds, depth, big_fast = (sys.argv[1], sys.argv[2], float(sys.argv[3]),
                                         int(sys.argv[4]), sys.argv[5] == "1")
    rclpy.init()
    node = rclpy.create_node("capture_bench_pub")
    qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
    fast = node.create_publisher(PointCloud2 if big_fast else String, "/bench/fast", qos)
    cloud = node.create_publisher(PointCloud2, "/bench/cloud", qos)
    size = 100 * 1024
    def make_cloud(n):  # incompressible, different every time: the worst case for zstd
        msg = PointCloud2()
        msg.height, msg.width, msg.point_step, msg.row_step = 1, size, 1, size
        msg.header.frame_id = str(n)
        msg.data = os.urandom(size)
        return msg
    while not os.path.exists(go) or fast.get_subscription_count() < 1 \\
            or cloud.get_subscription_count() < 1:
        time.sleep(0.005)
    counts = {"fast": 0, "cloud": 0}
    start = time.monotonic()
    cpu0 = time.process_time()
    total = int(seconds * 1000)
    for i in range(1, total + 1):
        delay = start + i / 1000.0 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        fast.publish(make_cloud(i) if big_fast else String(data=str(i)))
        counts["fast"] += 1
        if i % 100 == 0:
            cloud.publish(make_cloud(i // 100))
            counts["cloud"] += 1
    counts["elapsed_s"] = time.monotonic() - start
    counts["cpu_s"] = time.process_time() - cpu0
    with open(out + ".tmp", "w") as fh:
        json.dump(counts, fh)
    os.replace(out + ".tmp", out)
    while rclpy.ok():  # stay matched until the bench ends us
        time.sleep(0.1)
""")


def sample_backlog(block: Any, stop: threading.Event, out: list[int]) -> None:
    while not stop.wait(0.05):
        with_queue = getattr(block, "_queue", None)
        if with_queue is not None:
            out.append(with_queue.qsize())


def run_once(coord: Coordinator, tmp: Path, scenario: str, seconds: float, depth: int,
             index: int) -> dict[str, Any]:
    script = tmp / "capture_bench_pub.py"
    script.write_text(PUBLISHER)
    go, counts_file = tmp / f"go{index}", tmp / f"counts{index}.json"
    child = coord.spawn([PYTHON, str(script), str(go), str(counts_file), str(seconds),
                         str(depth), "1" if scenario == "stress" else "0"],
                        name=f"capture-bench-pub-{index}")
    coord.wait_for(["/capture_bench_pub"], 60)
    wait_until(lambda: coord.graph.publishers(FAST) and coord.graph.publishers(CLOUD), 30,
               "the bench publishers on the graph")
    me = psutil.Process()
    path = tmp / f"capture-{scenario}-{index}.mcap"
    block = mcap_capture(path, topics=[FAST, CLOUD])
    backlog: list[int] = []
    stop = threading.Event()
    sampler = threading.Thread(target=sample_backlog, args=(block, stop, backlog), daemon=True)
    dropped = 0
    with block as cap:
        sampler.start()
        cpu0 = sum(me.cpu_times()[:2])
        t0 = time.monotonic()
        if scenario == "drop":
            with drop_messages(FAST, 0.1, seed=3) as fault:
                go.touch()
                wait_until(counts_file.exists, seconds * 3 + 30, "the publisher's counters")
            dropped = fault.counters.dropped
        else:
            go.touch()
            wait_until(counts_file.exists, seconds * 3 + 30, "the publisher's counters")
        published = json.loads(counts_file.read_text())
        expected_fast = published["fast"] - dropped
        # Bounded: what has not arrived 10 s after the last publish is lost.
        cap.wait_for(FAST, expected_fast, 10.0)
        cap.wait_for(CLOUD, published["cloud"], 10.0)
        recording_s = time.monotonic() - t0
        cpu = sum(me.cpu_times()[:2]) - cpu0
        exit_started = time.monotonic()
    exit_s = time.monotonic() - exit_started
    stop.set()
    sampler.join()
    child.process.terminate()
    child.wait(10)
    latencies = read_latencies(path)
    size_mib = path.stat().st_size / 2**20
    path.unlink()  # stress runs write ~1 GB each
    recorded = cap.counts
    return {
        "scenario": scenario, "seconds": seconds, "publisher_depth": depth,
        "published_fast": published["fast"], "published_cloud": published["cloud"],
        "dropped_by_fault": dropped,
        "recorded_fast": recorded.get(FAST, 0), "recorded_cloud": recorded.get(CLOUD, 0),
        "lost_fast": expected_fast - recorded.get(FAST, 0),
        "lost_cloud": published["cloud"] - recorded.get(CLOUD, 0),
        "publisher_elapsed_s": published["elapsed_s"], "publisher_cpu_s": published["cpu_s"],
        "recorder_cpu_s": cpu, "recording_s": recording_s,
        "recorder_cpu_pct": 100 * cpu / recording_s,
        "exit_s": exit_s, "file_mib": size_mib,
        "backlog_max": max(backlog, default=0),
        "latency_ms": {topic: summarize(values) for topic, values in latencies.items()},
    }


def read_latencies(path: Path) -> dict[str, list[float]]:
    from mcap.reader import make_reader

    out: dict[str, list[float]] = {FAST: [], CLOUD: []}
    with open(path, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(topics=[FAST, CLOUD]):
            out[channel.topic].append((message.log_time - message.publish_time) / 1e6)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one 3 s run per scenario")
    parser.add_argument("--stress", action="store_true",
                        help="also run the fast topic with 100 KiB messages")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--depth", type=int, default=1000,
                        help="history depth of the publishers (reliable, keep last)")
    args = parser.parse_args()
    runs, seconds = (1, 3.0) if args.quick else (args.runs, args.seconds)
    scenarios = ["plain", "drop"] + (["stress"] if args.stress else [])
    report = Report("capture", "Capture: 1 kHz + 10 Hz x 100 KiB, lossless recording",
                    quick=args.quick)
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp_dir, \
            Coordinator(run_dir=Path(tmp_dir) / "run") as coord:
        tmp = Path(tmp_dir)
        index = 0
        for scenario in scenarios:
            for _ in range(runs):
                index += 1
                result = run_once(coord, tmp, scenario, seconds, args.depth, index)
                results.append(result)
                report.note(f"{scenario} run {index}: lost {result['lost_fast']} fast, "
                            f"{result['lost_cloud']} cloud")
    rows = []
    for r in results:
        lat = r["latency_ms"]
        rows.append([r["scenario"], f"{r['published_fast']}/{r['published_cloud']}",
                     r["dropped_by_fault"], f"{r['recorded_fast']}/{r['recorded_cloud']}",
                     f"{r['lost_fast']}/{r['lost_cloud']}", r["recorder_cpu_pct"],
                     lat[FAST]["p50"], lat[FAST]["p99"], lat[CLOUD]["p50"], lat[CLOUD]["p99"],
                     r["backlog_max"], r["file_mib"], r["exit_s"]])
    report.table(f"{seconds:.0f} s per run; fast = {FAST} 1 kHz, cloud = {CLOUD} 10 Hz "
                 f"100 KiB; publishers reliable, depth {args.depth}",
                 ["scenario", "published fast/cloud", "dropped (fault)",
                  "recorded fast/cloud", "lost fast/cloud", "recorder CPU %",
                  "fast latency p50 ms", "fast p99 ms", "cloud p50 ms", "cloud p99 ms",
                  "max backlog", "file MiB", "exit s"], rows)
    report.data.update(results=results, runs=runs, seconds=seconds, depth=args.depth,
                       nproc=os.cpu_count())
    lossless = [r for r in results if r["scenario"] in ("plain", "drop")]
    report.target("messages lost (plain and drop runs, both topics)",
                  sum(r["lost_fast"] + r["lost_cloud"] for r in lossless), 0, "messages")
    report.save()


if __name__ == "__main__":
    main()
