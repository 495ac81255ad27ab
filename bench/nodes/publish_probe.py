"""Times ``publish`` in this process: std_msgs/String and a 100 KiB sensor_msgs/PointCloud2,
each on a topic without subscribers and on one with a subscriber in another process.

Usage: publish_probe.py --out F [--blocks 20] [--scale 1.0] [--seconds 3] [--prefix /probe]
                        [--configs string_alone,...] [--start-file S]
Topics: <prefix>/string_alone, <prefix>/string_sub, <prefix>/cloud_alone, <prefix>/cloud_sub
(the ``_sub`` ones wait for one matched subscription).

- Without subscribers, every block times a run of publishes back to back (the
  configurations interleaved block by block): µs per publish, no timer in the loop.
- With a subscriber, back-to-back publishing measures the subscriber's back pressure more
  than the publish, so the publisher is paced (String at 2 kHz, the cloud at 500 Hz) and
  every call is timed alone; the result is the median per call.

With an agent in this process, both are done through the agent's hook and through the
class's ``publish`` on the same publisher (blocks in ABBA order; paced calls alternate
one by one), so the hook's own cost is measured within one process.
``--configs`` times only those configurations; ``--start-file`` waits for S to exist
before timing (so a fault can be opened on the probe's announced publishers first).
On rmw_faultplane without an agent (``spawn(..., native=True)``) only "bare" is timed:
the class's ``publish``, through the shim.
Writes JSON: {"agent": bool, "results": {config: {"hooked": [us...], "bare": [us...]}}}
(per block for ``_alone``, per call for ``_sub``).
"""

import argparse
import json
import os
import sys
import time

import rclpy
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import String

CLOUD_BYTES = 100 * 1024
# Publishes per timed block, per configuration (about 10-30 ms per block here).
BLOCK = {"string_alone": 5000, "cloud_alone": 1000}
PACED_HZ = {"string_sub": 2000.0, "cloud_sub": 500.0}
CONFIGS = (*BLOCK, *PACED_HZ)


def cloud() -> PointCloud2:
    msg = PointCloud2()
    msg.header.frame_id = "probe"
    msg.height = 1
    msg.point_step = 16
    msg.width = CLOUD_BYTES // msg.point_step
    msg.row_step = msg.point_step * msg.width
    msg.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, n in enumerate("xyz")]
    msg.data = bytes(range(256)) * (CLOUD_BYTES // 256)
    return msg


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", required=True)
    parser.add_argument("--blocks", type=int, default=20)
    parser.add_argument("--scale", type=float, default=1.0, help="block sizes multiplier")
    parser.add_argument("--seconds", type=float, default=3.0, help="per paced configuration")
    parser.add_argument("--prefix", default="/probe")
    parser.add_argument("--configs", default=",".join(CONFIGS))
    parser.add_argument("--start-file")
    args = parser.parse_args(argv[1:])
    configs = [c for c in CONFIGS if c in args.configs.split(",")]
    rclpy.init(args=sys.argv)
    node = Node("publish_probe")
    msgs = {"string": String(data="faultplane benchmark message"), "cloud": cloud()}
    types = {"string": String, "cloud": PointCloud2}
    pubs = {}
    for config in configs:
        kind = config.split("_")[0]
        pubs[config] = node.create_publisher(types[kind], f"{args.prefix}/{config}", 10)

    import faultplane_agent  # present only if the bootstrap started an agent

    agent = faultplane_agent.current()
    if agent is not None:
        agent.synced.wait(10)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not all(
            pubs[c].get_subscription_count() >= 1 for c in PACED_HZ if c in pubs):
        time.sleep(0.05)
    while args.start_file and not os.path.exists(args.start_file):
        time.sleep(0.01)
    variants = {}
    for config, pub in pubs.items():
        bare = type(pub).publish.__get__(pub)
        hooked = pub.publish if "publish" in vars(pub) else None
        if agent is not None and hooked is None:
            raise SystemExit(f"{config}: the agent did not hook publish")
        variants[config] = [("bare", bare)] + ([("hooked", hooked)] if hooked else [])

    results = {c: {name: [] for name, _ in variants[c]} for c in configs}
    sizes = {c: max(50, int(n * args.scale)) for c, n in BLOCK.items()}
    for config in configs:  # warm-up
        msg = msgs[config.split("_")[0]]
        for _, fn in variants[config]:
            for _ in range(sizes.get(config, 100) // 2):
                fn(msg)
    for block in range(args.blocks):
        for config in (c for c in BLOCK if c in pubs):
            msg = msgs[config.split("_")[0]]
            order = variants[config] if block % 2 == 0 else variants[config][::-1]
            n = sizes[config]
            for name, fn in order:
                t0 = time.perf_counter_ns()
                for _ in range(n):
                    fn(msg)
                results[config][name].append((time.perf_counter_ns() - t0) / n / 1000.0)
    for config, hz in PACED_HZ.items():
        if config not in pubs:
            continue
        msg = msgs[config.split("_")[0]]
        fns = variants[config]
        calls = int(hz * args.seconds)
        period = 1.0 / hz
        start = time.perf_counter()
        for i in range(calls):
            name, fn = fns[i % len(fns)]
            pause = start + i * period - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            t0 = time.perf_counter_ns()
            fn(msg)
            results[config][name].append((time.perf_counter_ns() - t0) / 1000.0)
    with open(args.out, "w") as fh:
        json.dump({"agent": agent is not None, "results": results, "sizes": sizes,
                   "paced_hz": PACED_HZ}, fh)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
