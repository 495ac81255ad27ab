"""A parameter client in a process of its own, as ``ros2 param set`` is one.

Usage: param_client.py --node /param_node --set NAME=VALUE [--set ...]
                       [--via set|atomic|client] --out FILE
                       [--continuous --period-s 0.1] [--timeout-s 5] [--ros-args ...]

Sets the parameters of ``--node`` through its services: ``set`` calls
rcl_interfaces/srv/SetParameters (what ``ros2 param set`` sends), ``atomic``
SetParametersAtomically, ``client`` rclpy's ``AsyncParameterClient.set_parameters``.
Appends one JSON line per call to --out: ``{"t": <time ns>, "results":
[{"successful": ..., "reason": ...}, ...]}`` (``"results": null`` when no answer came
within --timeout-s), then exits (with --continuous it calls every --period-s until
killed).
"""

import argparse
import json
import sys
import time

import rclpy
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient


def parse(assignment: str) -> Parameter:
    name, _, text = assignment.partition("=")
    try:
        value: object = float(text)
    except ValueError:
        value = text
    return Parameter(name, value=value)


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--node", required=True)
    parser.add_argument("--set", action="append", required=True)
    parser.add_argument("--via", default="set", choices=["set", "atomic", "client"])
    parser.add_argument("--out", required=True)
    parser.add_argument("--continuous", action="store_true")
    parser.add_argument("--period-s", type=float, default=0.1)
    parser.add_argument("--timeout-s", type=float, default=5.0)
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node("param_client")
    params = [parse(a) for a in args.set]
    if args.via == "client":
        client = AsyncParameterClient(node, args.node)
        ready = client.wait_for_services(timeout_sec=30.0)
    else:
        srv_type = SetParameters if args.via == "set" else SetParametersAtomically
        suffix = "set_parameters" if args.via == "set" else "set_parameters_atomically"
        client = node.create_client(srv_type, f"{args.node}/{suffix}")
        ready = client.wait_for_service(timeout_sec=30.0)
    if not ready:
        sys.exit(f"param_client: {args.node}'s parameter services never appeared")
    with open(args.out, "a", buffering=1) as out:
        while True:
            if args.via == "client":
                future = client.set_parameters(params)
            else:
                request = srv_type.Request()
                request.parameters = [p.to_parameter_msg() for p in params]
                future = client.call_async(request)
            rclpy.spin_until_future_complete(node, future, timeout_sec=args.timeout_s)
            response = future.result() if future.done() else None
            results = None
            if response is not None:
                listed = [response.result] if args.via == "atomic" else response.results
                results = [{"successful": r.successful, "reason": r.reason} for r in listed]
            out.write(json.dumps({"t": time.time_ns(), "results": results}) + "\n")
            if not args.continuous:
                break
            time.sleep(args.period_s)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
