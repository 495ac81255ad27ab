"""Times ``publish`` of a std_msgs/String (no subscriber) under whatever fault is active.

Usage: fault_probe.py --out F --stop-file S [--topic /cost] [--block 256]
Runs until S exists. Each round times a sub-block of publishes through the class's
``publish`` (bare) and one through the agent's hook (ABBA order), wall and process CPU,
then sleeps 5 ms (so messages held by a delay fault are released between rounds, and
their release's CPU is counted in the round). A round is labelled with the fault set
its agent had before and after it; rounds that straddle a change are discarded.
Writes JSON: {"rounds": [{"label": ..., "bare_us": .., "hooked_us": .., "bare_cpu_us": ..,
"hooked_cpu_us": ..}, ...]}.
"""

import argparse
import json
import os
import sys
import time

import rclpy
from rclpy.node import Node
from std_msgs.msg import String

import faultplane_agent

PAUSE_S = 0.005


def label(agent: object) -> str:
    faults = agent.faults.describe()["faults"]  # type: ignore[attr-defined]
    if not faults:
        return "none"
    parts = []
    for f in sorted(faults, key=lambda f: f["kind"]):
        p = f["params"]
        if f["kind"] == "drop":
            burst = f" burst {float(p['burst']):g}" if "burst" in p else ""
            parts.append(f"drop {float(p['rate']):.1f}{burst}")
        elif f["kind"] in ("duplicate", "reorder"):
            parts.append(f"{f['kind']} {float(p['rate']):.1f}")
        elif f["kind"] == "delay":
            parts.append(f"delay {float(p['ms']):g}")
        else:
            parts.append(f["kind"])
    return "+".join(parts)


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", required=True)
    parser.add_argument("--stop-file", required=True)
    parser.add_argument("--topic", default="/cost")
    parser.add_argument("--block", type=int, default=256)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node("fault_probe")
    pub = node.create_publisher(String, args.topic, 10)
    agent = faultplane_agent.current()
    if agent is None or "publish" not in vars(pub):
        raise SystemExit("fault_probe needs an agent")
    agent.synced.wait(10)
    msg = String(data="faultplane benchmark message")
    variants = (("bare", type(pub).publish.__get__(pub)), ("hooked", pub.publish))
    rounds = []
    n = args.block
    i = 0
    while not os.path.exists(args.stop_file):
        before = label(agent)
        row: dict = {"label": before}
        order = variants if i % 2 == 0 else variants[::-1]
        i += 1
        for name, fn in order:
            c0, t0 = time.process_time_ns(), time.perf_counter_ns()
            for _ in range(n):
                fn(msg)
            t1 = time.perf_counter_ns()
            time.sleep(PAUSE_S)
            c1 = time.process_time_ns()
            row[f"{name}_us"] = (t1 - t0) / n / 1000.0
            row[f"{name}_cpu_us"] = (c1 - c0) / n / 1000.0
        if label(agent) == before:
            rounds.append(row)
    with open(args.out, "w") as fh:
        json.dump({"rounds": rounds, "block": n}, fh)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
