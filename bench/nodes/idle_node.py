"""One node with one publisher that spins and publishes nothing (the idle graph member).

Usage: idle_node.py --name N [--topic /bench] [--ready-file F] [--exit-when-ready]
With --ready-file it writes, once its publisher exists, a JSON line: wall time, process
CPU seconds and peak RSS at that point (for the footprint benchmark); with
--exit-when-ready it then exits instead of spinning.
"""

import argparse
import json
import resource
import sys
import time

import rclpy
from rclpy.node import Node
from std_msgs.msg import String


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--name", required=True)
    parser.add_argument("--topic", default="/bench")
    parser.add_argument("--ready-file")
    parser.add_argument("--exit-when-ready", action="store_true")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    node.create_publisher(String, args.topic, 10)
    if args.ready_file:
        usage = resource.getrusage(resource.RUSAGE_SELF)
        with open(args.ready_file, "w") as fh:
            json.dump({"t_ready": time.time(), "cpu_s": usage.ru_utime + usage.ru_stime,
                       "maxrss_kib": usage.ru_maxrss,
                       "agent_module_loaded": "faultplane_agent.runtime" in sys.modules}, fh)
    try:
        if not args.exit_when_ready:
            rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
