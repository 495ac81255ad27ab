"""A plain rclpy service client that knows nothing of faultplane.

Usage: service_client.py --service /svc [--service /other ...] [--type basic|setbool|trigger]
                         [--name client] --out FILE [--count N] [--deadline-s D]
                         [--start-file F] [--continuous --timeout-s T] [--ros-args ...]

Creates one client per ``--service`` and waits for their servers, then writes
``FILE.ready``. Batch mode (default): once --start-file exists, sends requests 1..N to
each service (interleaved, all at once, without waiting), spins until every response
came or --deadline-s passed, and writes one line per request
``<service> <n> ok <latency ms> <response field>`` or ``<service> <n> lost``, then
``FILE.done``, and spins on until ended. Continuous mode: calls the first service in a
loop, one call at a time, each given --timeout-s, appending
``<time ns> <n> ok <latency ms> <field>`` or
``<time ns> <n> lost``.
"""

import argparse
import os
import sys
import time

import rclpy
import rclpy.executors
from rclpy.node import Node
from rclpy.qos import QoSProfile
from service_types import SERVICE_TYPES, make_request  # next to this script


def field(kind: str, response) -> str:  # type: ignore[no-untyped-def]
    if kind == "basic":
        return f"{response.int32_value}|{response.string_value}"
    return f"{response.success}|{response.message}"


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--service", action="append", required=True)
    parser.add_argument("--type", default="basic", choices=sorted(SERVICE_TYPES))
    parser.add_argument("--name", default="client")
    parser.add_argument("--out", required=True)
    parser.add_argument("--count", type=int, default=10)
    parser.add_argument("--deadline-s", type=float, default=5.0)
    parser.add_argument("--start-file")
    parser.add_argument("--continuous", action="store_true")
    parser.add_argument("--timeout-s", type=float, default=0.5)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    srv_type = SERVICE_TYPES[args.type]
    # Deep queues: batch mode sends hundreds of requests at once.
    clients = {s: node.create_client(srv_type, s, qos_profile=QoSProfile(depth=1000))
               for s in args.service}
    for client in clients.values():
        while not client.wait_for_service(timeout_sec=1.0):
            pass
    open(args.out + ".ready", "w").close()
    try:
        if args.continuous:
            run_continuous(node, args, clients[args.service[0]])
        else:
            run_batch(node, args, clients)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        if rclpy.ok():
            rclpy.shutdown()


def run_batch(node, args, clients) -> None:  # type: ignore[no-untyped-def]
    while args.start_file and not os.path.exists(args.start_file):
        rclpy.spin_once(node, timeout_sec=0.02)
    pending = []
    for n in range(1, args.count + 1):
        for service, client in clients.items():
            pending.append((service, n, time.monotonic(),
                            client.call_async(make_request(args.type, n))))
    done_at: dict[int, float] = {}
    deadline = time.monotonic() + args.deadline_s
    while time.monotonic() < deadline and len(done_at) < len(pending):
        rclpy.spin_once(node, timeout_sec=0.01)
        for i, (_, _, _, future) in enumerate(pending):
            if i not in done_at and future.done():
                done_at[i] = time.monotonic()
    with open(args.out, "w") as out:
        for i, (service, n, sent, future) in enumerate(pending):
            if i in done_at:
                latency = (done_at[i] - sent) * 1000
                out.write(f"{service} {n} ok {latency:.1f} {field(args.type, future.result())}\n")
            else:
                out.write(f"{service} {n} lost\n")
    open(args.out + ".done", "w").close()
    rclpy.spin(node)  # until ended: its agent still answers the block's exit


def run_continuous(node, args, client) -> None:  # type: ignore[no-untyped-def]
    n = 0
    executor = rclpy.executors.SingleThreadedExecutor()  # one for every call: cheaper
    executor.add_node(node)
    with open(args.out, "a", buffering=1) as out:
        while rclpy.ok():
            n += 1
            sent = time.monotonic()
            future = client.call_async(make_request(args.type, n))
            executor.spin_until_future_complete(future, timeout_sec=args.timeout_s)
            if future.done():
                latency = (time.monotonic() - sent) * 1000
                out.write(f"{time.time_ns()} {n} ok {latency:.3f} "
                          f"{field(args.type, future.result())}\n")
            else:
                client.remove_pending_request(future)
                out.write(f"{time.time_ns()} {n} lost\n")


if __name__ == "__main__":
    main()
