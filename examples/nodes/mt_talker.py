"""A node that publishes on one topic from several threads at once, for tests.

Usage: mt_talker.py --done-file F [--topic /mt] [--name mt_talker] [--threads 3]
                    [--timers 2] [--rate 100] [--start-file F] [--stop-file F]
                    [--wait-subscribers N] [--ros-args ...]

Every source publishes std_msgs/String messages ``<source>:<n>`` (n counting from 1) at
``--rate`` Hz on one shared publisher: ``--threads`` plain threads (``t0``, ``t1``...) and
``--timers`` timers (``e0``, ``e1``...) in a reentrant callback group spun by a
MultiThreadedExecutor. Publishing starts once --start-file exists (and the subscriptions
are matched) and stops once --stop-file exists; then the node writes --done-file, JSON
``{"published": {source: count}, "errors": [...]}`` (``errors``: exceptions raised by
publish), and keeps spinning until SIGINT/SIGTERM.
"""

import argparse
import json
import os
import sys
import threading

import rclpy
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import String


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--topic", default="/mt")
    parser.add_argument("--name", default="mt_talker")
    parser.add_argument("--threads", type=int, default=3)
    parser.add_argument("--timers", type=int, default=2)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--start-file")
    parser.add_argument("--stop-file")
    parser.add_argument("--done-file", required=True)
    parser.add_argument("--wait-subscribers", type=int, default=0)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    pub = node.create_publisher(String, args.topic, 1000)
    cond = threading.Condition()
    counts: dict[str, int] = {}
    errors: list[str] = []
    in_flight = 0
    stopped = False
    go = threading.Event()
    stop = threading.Event()
    sources = [f"t{k}" for k in range(args.threads)] + [f"e{k}" for k in range(args.timers)]
    # One lock per source, held across its publish: a source's messages leave in order
    # even when the executor runs one timer's callbacks concurrently.
    source_locks = {s: threading.Lock() for s in sources}

    def publish(source: str) -> None:
        nonlocal in_flight
        with source_locks[source]:
            with cond:
                if stopped:
                    return
                in_flight += 1
            n = counts.get(source, 0) + 1
            msg = String()
            msg.data = f"{source}:{n}"
            ok = False
            try:
                pub.publish(msg)
                ok = True
            except Exception as exc:  # recorded: the test expects none
                errors.append(f"{source}:{n}: {type(exc).__name__}: {exc}")
            finally:
                with cond:
                    if ok:
                        counts[source] = n
                    in_flight -= 1
                    cond.notify_all()

    def control() -> None:
        nonlocal stopped
        if not go.is_set():
            started = not args.start_file or os.path.exists(args.start_file)
            if started and pub.get_subscription_count() >= args.wait_subscribers:
                go.set()
        if go.is_set() and args.stop_file and os.path.exists(args.stop_file):
            with cond:
                stopped = True
            stop.set()

    def plain_thread(source: str) -> None:
        go.wait()
        period = 1.0 / args.rate
        while not stop.wait(period):
            publish(source)

    group = ReentrantCallbackGroup()

    def make_timer(source: str) -> None:
        def tick() -> None:
            if go.is_set():
                publish(source)
        node.create_timer(1.0 / args.rate, tick, callback_group=group)

    for k in range(args.timers):
        make_timer(f"e{k}")
    node.create_timer(0.05, control, callback_group=group)
    threads = [threading.Thread(target=plain_thread, args=(f"t{k}",), daemon=True)
               for k in range(args.threads)]
    for thread in threads:
        thread.start()

    def report() -> None:
        stop.wait()
        for thread in threads:
            thread.join()
        with cond:  # no publish starts once stopped; wait for those under way
            cond.wait_for(lambda: in_flight == 0, timeout=10.0)
            data = {"published": dict(counts), "errors": list(errors),
                    "in_flight": in_flight}
        tmp = args.done_file + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(data, fh)
        os.replace(tmp, args.done_file)

    threading.Thread(target=report, daemon=True).start()
    executor = MultiThreadedExecutor(num_threads=args.timers + 2)
    executor.add_node(node)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
