"""A plain rclpy node with parameters, that knows nothing of faultplane.

Usage: param_node.py [--name param_node] [--out FILE] [--ros-args ...]

Declares ``max_speed`` (0.5) and ``mode`` ("auto"). Its own parameter callback
(``add_on_set_parameters_callback``) accepts every set and, with --out, appends
``accepted <name> <value>`` for each parameter it sees. It sets its own parameters on
request: each std_msgs/String ``<name>=<value>`` on ``/<name>/self_set`` makes it call
``self.set_parameters`` and append ``self <name> <successful> <reason>``. Exits on
SIGINT/SIGTERM.
"""

import argparse
import sys

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String


def parse_value(text: str) -> object:
    try:
        return float(text)
    except ValueError:
        return text


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--name", default="param_node")
    parser.add_argument("--out")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    node.declare_parameter("max_speed", 0.5)
    node.declare_parameter("mode", "auto")
    out = open(args.out, "a", buffering=1) if args.out else None  # noqa: SIM115

    def on_set(params):  # type: ignore[no-untyped-def]
        if out is not None:
            for param in params:
                out.write(f"accepted {param.name} {param.value}\n")
        return SetParametersResult(successful=True)

    def self_set(msg: String) -> None:
        name, _, value = msg.data.partition("=")
        result = node.set_parameters([Parameter(name, value=parse_value(value))])[0]
        if out is not None:
            out.write(f"self {name} {result.successful} {result.reason}\n")

    node.add_on_set_parameters_callback(on_set)
    node.create_subscription(String, f"/{args.name}/self_set", self_set, 10)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
