"""A plain rclpy service server that knows nothing of faultplane.

Usage: service_server.py --service /svc [--service /other ...] [--type basic|setbool|trigger]
                         [--name server] [--out FILE] [--ros-args ...]

Serves each ``--service`` with the type (``basic``: test_msgs/srv/BasicTypes, echoing
the request's ``int32_value`` and setting ``string_value`` to ``<service>:<n>``;
``setbool``: std_srvs/srv/SetBool, ``message`` is the request's data; ``trigger``:
std_srvs/srv/Trigger). With --out, every callback appends ``<service> <n> <time ns>``
(n: the request's int32_value, or 0). Exits on SIGINT/SIGTERM.
"""

import argparse
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from service_types import SERVICE_TYPES, request_number  # next to this script


def main() -> None:
    argv = rclpy.utilities.remove_ros_args(sys.argv)
    parser = argparse.ArgumentParser()
    parser.add_argument("--service", action="append", required=True)
    parser.add_argument("--type", default="basic", choices=sorted(SERVICE_TYPES))
    parser.add_argument("--name", default="server")
    parser.add_argument("--out")
    args = parser.parse_args(argv[1:])
    rclpy.init(args=sys.argv)
    node = Node(args.name)
    srv_type = SERVICE_TYPES[args.type]
    out = open(args.out, "a", buffering=1) if args.out else None  # noqa: SIM115

    def serve(service: str):  # type: ignore[no-untyped-def]
        def callback(request, response):  # type: ignore[no-untyped-def]
            n = request_number(request)
            if out is not None:
                out.write(f"{service} {n} {time.time_ns()}\n")
            if args.type == "basic":
                response.int32_value = request.int32_value
                response.string_value = f"{service}:{n}"
            elif args.type == "setbool":
                response.success = True
                response.message = str(request.data)
            else:
                response.success = True
                response.message = "ok"
            return response
        return callback

    for service in args.service:
        # Deep queues: a test client sends hundreds of requests at once.
        node.create_service(srv_type, service, serve(service), qos_profile=QoSProfile(depth=1000))
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
