"""The coordinator's own rclpy node, for ROS graph queries only.

It lives in a private rclpy ``Context`` on the run's domain, so it never touches the
test's default context, installs no signal handlers, and needs no spinning (the graph
cache is filled by the middleware's discovery threads). Its name starts with
``_faultplane`` so the in-process agent does not count it as a user node.

The graph is slow to forget: a SIGKILLed node stays listed for about 20 s (the DDS
participant lease). Use it for visibility, and agent tokens or psutil for life and death.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from typing import Any, TypeVar

log = logging.getLogger("faultplane.graph")

T = TypeVar("T")

# The graph cache has no change notification: a wait on it polls this often.
GRAPH_POLL_S = 0.05


def poll_graph(read: Callable[[], T], done: Callable[[T], bool], deadline: float) -> T:
    """``read()`` again every ``GRAPH_POLL_S`` until ``done(value)`` or the deadline.

    ``deadline`` is a ``time.monotonic()``; the last value read is returned either way.
    """
    while True:
        value = read()
        if done(value) or time.monotonic() >= deadline:
            return value
        time.sleep(GRAPH_POLL_S)


def import_rclpy() -> Any:
    """``rclpy``, or an ImportError that says how to get it.

    faultplane does not pull rclpy in by itself: it comes from a sourced ROS 2 Jazzy
    install or from the PyPI wheels of the ``wheels`` extra.
    """
    try:
        import rclpy
    except ImportError as exc:
        version = f"{sys.version_info[0]}.{sys.version_info[1]}"
        raise ImportError(
            f"faultplane needs rclpy (ROS 2 Jazzy), and this Python ({sys.executable}, "
            f"{version}) cannot import it ({exc}). Either source a ROS 2 Jazzy install "
            f"first (`source /opt/ros/jazzy/setup.bash`; Ubuntu 24.04's packages are for its "
            f"Python 3.12) or install the PyPI wheels with faultplane: "
            f"pip install 'faultplane[wheels]'") from None
    return rclpy


def fully_qualified(name: str, namespace: str) -> str:
    namespace = namespace.rstrip("/")
    return f"{namespace}/{name}" if namespace else f"/{name}"


class GraphView:
    """Read-only view of the ROS graph of one domain."""

    def __init__(self, domain_id: int, name_suffix: str) -> None:
        rclpy = import_rclpy()
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        self._context = Context()
        rclpy.init(context=self._context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self._node = rclpy.create_node(f"_faultplane_graph_{name_suffix}",
                                       context=self._context, enable_rosout=False,
                                       start_parameter_services=False)

    @property
    def node(self) -> Any:
        return self._node

    def node_names(self) -> set[str]:
        """Fully-qualified names of the nodes visible now (ours excluded)."""
        names = set()
        for name, namespace in self._node.get_node_names_and_namespaces():
            if not name.startswith("_faultplane"):
                names.add(fully_qualified(name, namespace))
        return names

    def publishers(self, topic: str) -> list[dict[str, Any]]:
        """Publishers of ``topic``: node (fully qualified), type and GID."""
        infos = self._node.get_publishers_info_by_topic(topic)
        return [{"node": fully_qualified(i.node_name, i.node_namespace),
                 "type": i.topic_type, "gid": bytes(i.endpoint_gid).hex()}
                for i in infos if not i.node_name.startswith("_faultplane")]

    def publisher_count(self, topic: str) -> int:
        """How many publishers of ``topic`` the graph lists, faultplane's own included
        (no endpoint objects built: a fraction of :meth:`publishers`' cost)."""
        return int(self._node.count_publishers(topic))

    def subscriptions(self, topic: str) -> list[dict[str, Any]]:
        infos = self._node.get_subscriptions_info_by_topic(topic)
        return [{"node": fully_qualified(i.node_name, i.node_namespace),
                 "type": i.topic_type, "gid": bytes(i.endpoint_gid).hex()}
                for i in infos if not i.node_name.startswith("_faultplane")]

    def services(self) -> dict[str, list[str]]:
        """Every service name on the graph (servers' and clients'), with its types."""
        return {name: list(types) for name, types in self._node.get_service_names_and_types()}

    def service_servers(self, service: str) -> list[dict[str, Any]]:
        """The nodes serving ``service`` (``node`` each; one entry per node).

        Jazzy's graph API has no servers-by-service query: each visible node is asked for
        the services it serves (a graph cache read per node, no network round trip).
        """
        servers = []
        for name, namespace in self._node.get_node_names_and_namespaces():
            if name.startswith("_faultplane"):
                continue
            try:
                served = self._node.get_service_names_and_types_by_node(name, namespace)
            except Exception:  # the node left between the two reads
                continue
            if any(s == service for s, _ in served):
                servers.append({"node": fully_qualified(name, namespace)})
        return servers

    def actions(self) -> dict[str, list[str]]:
        """Every action name on the graph (servers' and clients'), with its types."""
        from rclpy.action.graph import get_action_names_and_types

        return {name: list(types) for name, types in get_action_names_and_types(self._node)}

    def action_servers(self, action: str) -> list[dict[str, Any]]:
        """The nodes serving ``action`` (``node`` each), asked node by node as
        :meth:`service_servers` does."""
        from rclpy.action.graph import get_action_server_names_and_types_by_node

        servers = []
        for name, namespace in self._node.get_node_names_and_namespaces():
            if name.startswith("_faultplane"):
                continue
            try:
                served = get_action_server_names_and_types_by_node(self._node, name, namespace)
            except Exception:  # the node left between the two reads
                continue
            if any(a == action for a, _ in served):
                servers.append({"node": fully_qualified(name, namespace)})
        return servers

    def topics(self) -> dict[str, list[str]]:
        return {name: list(types) for name, types in self._node.get_topic_names_and_types()}

    def close(self) -> None:
        try:
            self._node.destroy_node()  # type: ignore[no-untyped-call]
        finally:
            self._context.try_shutdown()
