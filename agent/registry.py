"""This process's ROS nodes and endpoints (publishers, subscriptions, service servers and
clients, action servers and clients), as the rclpy patches see them.

The registry holds weak references only: it never keeps a destroyed node alive. Every
change calls the listeners (the agent uses one to republish its state), outside the lock.
"""

from __future__ import annotations

import itertools
import logging
import threading
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("faultplane.agent.registry")

# Nodes the coordinator creates for its own graph queries are not user nodes.
INTERNAL_NODE_PREFIX = "_faultplane"


def type_name(msg_type: Any) -> str:
    """``std_msgs/msg/String`` for the class ``std_msgs.msg.String``."""
    module = getattr(msg_type, "__module__", "") or ""
    package = module.split(".")[0] if module else "?"
    return f"{package}/msg/{getattr(msg_type, '__name__', repr(msg_type))}"


@dataclass(eq=False)
class PublisherEntry:
    """One publisher, with its stable identity (node name + index on the topic).

    ``next_seq()`` numbers every publish since creation, from 1, as DDS numbers the
    writer's samples; ``interceptor`` is the topic's fault chain while one is active.
    """

    node: str
    topic: str
    type: str
    index: int
    ref: weakref.ReferenceType[Any]
    next_seq: Callable[[], int] = field(default_factory=lambda: itertools.count(1).__next__)
    interceptor: Any = None
    identity: str = ""  # "<node>#<index>": stable across runs (a GID is not)

    def __post_init__(self) -> None:
        self.identity = f"{self.node}#{self.index}"

    def describe(self) -> dict[str, Any]:
        return {"node": self.node, "topic": self.topic, "type": self.type, "index": self.index}


@dataclass(eq=False)
class SubscriptionEntry:
    node: str
    topic: str
    type: str
    index: int
    ref: weakref.ReferenceType[Any]
    raw: bool = False

    def describe(self) -> dict[str, Any]:
        return {"node": self.node, "topic": self.topic, "type": self.type, "index": self.index,
                "raw": self.raw}


@dataclass(eq=False)
class ServiceEntry:
    """One service server or client (``role``), with its stable identity ``node#index``.

    ``interceptor`` is the service's fault chain while one is active here; a client's
    ``next_seq()`` numbers its calls from 1 (the key of its drop decisions).
    """

    node: str
    service: str
    type: str
    index: int
    role: str  # "server" or "client"
    ref: weakref.ReferenceType[Any]
    next_seq: Callable[[], int] = field(default_factory=lambda: itertools.count(1).__next__)
    interceptor: Any = None
    identity: str = ""

    def __post_init__(self) -> None:
        self.identity = f"{self.node}#{self.index}"

    def describe(self) -> dict[str, Any]:
        return {"node": self.node, "service": self.service, "type": self.type,
                "index": self.index, "role": self.role}


@dataclass(eq=False)
class ActionEntry(ServiceEntry):
    """One action server or client (``role``): ``service`` holds the action's name.

    A client's ``next_seq()`` numbers the goals it sends, from 1 (the key of its goal
    decisions, as the server's goal request numbers are).
    """

    @property
    def action(self) -> str:
        return self.service

    def describe(self) -> dict[str, Any]:
        return {"node": self.node, "action": self.service, "type": self.type,
                "index": self.index, "role": self.role}


def service_type_name(srv_type: Any) -> str:
    """``std_srvs/srv/Trigger`` for the class ``std_srvs.srv.Trigger``."""
    return type_name(srv_type).replace("/msg/", "/srv/", 1)


class Registry:
    """Thread-safe record of the process's nodes and their endpoints."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._nodes: dict[int, tuple[str, weakref.ReferenceType[Any]]] = {}
        self._publishers: dict[int, PublisherEntry] = {}
        self._subscriptions: dict[int, SubscriptionEntry] = {}
        self._services: dict[int, ServiceEntry] = {}  # servers and clients
        self._actions: dict[int, ActionEntry] = {}  # action servers and clients
        self._listeners: list[Callable[[], None]] = []

    # -- listeners
    def add_listener(self, fn: Callable[[], None]) -> None:
        with self._lock:
            self._listeners.append(fn)

    def _changed(self) -> None:
        for fn in list(self._listeners):
            try:
                fn()
            except Exception:  # a listener must never break the host's rclpy call
                log.exception("registry listener failed")

    # -- nodes
    def add_node(self, node: Any) -> None:
        name = str(node.get_fully_qualified_name())
        if name.rsplit("/", 1)[-1].startswith(INTERNAL_NODE_PREFIX):
            return
        with self._lock:
            self._nodes[id(node)] = (name, weakref.ref(node))
        self._changed()

    def remove_node(self, node: Any) -> list[PublisherEntry]:
        """Forget ``node`` and its endpoints (and dead ones); its publisher entries."""
        with self._lock:
            found = self._nodes.pop(id(node), None)
            name = found[0] if found is not None else None
            removed: list[PublisherEntry] = []
            tables: tuple[dict[int, Any], ...] = (self._publishers, self._subscriptions,
                                                  self._services, self._actions)
            for table in tables:
                for key, entry in list(table.items()):
                    if entry.ref() is None or entry.node == name:
                        del table[key]
                        if isinstance(entry, PublisherEntry):
                            removed.append(entry)
        if found is not None:
            self._changed()
        return removed

    def node_name(self, node: Any) -> str | None:
        with self._lock:
            entry = self._nodes.get(id(node))
            return entry[0] if entry else None

    def node_object(self, name: str) -> Any:
        """The live node object called ``name`` in this process, or None."""
        with self._lock:
            for node_name, ref in self._nodes.values():
                if node_name == name:
                    return ref()
        return None

    def node_objects(self) -> list[tuple[str, Any]]:
        """Every live node of this process: (fully-qualified name, node object)."""
        with self._lock:
            found = [(name, ref()) for name, ref in self._nodes.values()]
        return [(name, node) for name, node in found if node is not None]

    def nodes(self) -> list[str]:
        with self._lock:
            return sorted(name for name, ref in self._nodes.values() if ref() is not None)

    # -- publishers
    def add_publisher(self, node: Any, publisher: Any) -> PublisherEntry | None:
        node_name = self.node_name(node)
        if node_name is None:
            return None
        topic = str(publisher.topic_name)
        with self._lock:
            index = sum(1 for e in self._publishers.values()
                        if e.node == node_name and e.topic == topic)
            entry = PublisherEntry(node=node_name, topic=topic, type=type_name(publisher.msg_type),
                                   index=index, ref=weakref.ref(publisher))
            self._publishers[id(publisher)] = entry
        self._changed()
        return entry

    def remove_publisher(self, publisher: Any) -> PublisherEntry | None:
        with self._lock:
            entry = self._publishers.pop(id(publisher), None)
        if entry is not None:
            self._changed()
        return entry

    def publisher_entry(self, publisher: Any) -> PublisherEntry | None:
        with self._lock:
            return self._publishers.get(id(publisher))

    def publishers_in_forked_child(self) -> list[PublisherEntry]:
        """Every publisher entry, read without the lock: only for a forked child.

        In a forked child the lock may be held forever (by a thread that did not survive
        the fork); its one thread reads the table as it was at the fork.
        """
        return list(self._publishers.values())

    def publishers(self, topic: str | None = None) -> list[PublisherEntry]:
        with self._lock:
            return [e for e in self._publishers.values()
                    if e.ref() is not None and (topic is None or e.topic == topic)]

    # -- subscriptions
    def add_subscription(self, node: Any, subscription: Any, raw: bool = False) -> None:
        node_name = self.node_name(node)
        if node_name is None:
            return
        topic = str(subscription.topic_name)
        with self._lock:
            index = sum(1 for e in self._subscriptions.values()
                        if e.node == node_name and e.topic == topic)
            self._subscriptions[id(subscription)] = SubscriptionEntry(
                node=node_name, topic=topic, type=type_name(subscription.msg_type), index=index,
                ref=weakref.ref(subscription), raw=raw)
        self._changed()

    def remove_subscription(self, subscription: Any) -> None:
        with self._lock:
            found = self._subscriptions.pop(id(subscription), None) is not None
        if found:
            self._changed()

    def subscriptions(self, topic: str | None = None) -> list[SubscriptionEntry]:
        with self._lock:
            return [e for e in self._subscriptions.values()
                    if e.ref() is not None and (topic is None or e.topic == topic)]

    # -- service servers and clients
    def add_service(self, node: Any, endpoint: Any, role: str) -> ServiceEntry | None:
        """Record a server (``role="server"``) or client of ``node``; its entry."""
        node_name = self.node_name(node)
        if node_name is None:
            return None
        service = str(endpoint.service_name)  # expanded and remapped, as the graph lists it
        with self._lock:
            index = sum(1 for e in self._services.values()
                        if e.node == node_name and e.service == service and e.role == role)
            entry = ServiceEntry(node=node_name, service=service,
                                 type=service_type_name(endpoint.srv_type), index=index,
                                 role=role, ref=weakref.ref(endpoint))
            self._services[id(endpoint)] = entry
        self._changed()
        return entry

    def remove_service(self, endpoint: Any) -> None:
        with self._lock:
            found = self._services.pop(id(endpoint), None) is not None
        if found:
            self._changed()

    def service_entry(self, endpoint: Any) -> ServiceEntry | None:
        """The entry of a live server or client object (None if not registered)."""
        with self._lock:
            return self._services.get(id(endpoint))

    def services(self, service: str | None = None, role: str | None = None) -> list[ServiceEntry]:
        with self._lock:
            return [e for e in self._services.values()
                    if e.ref() is not None and (service is None or e.service == service)
                    and (role is None or e.role == role)]

    def services_in_forked_child(self) -> list[ServiceEntry]:
        """Every server and client entry, without the lock (see publishers_in_forked_child)."""
        return list(self._services.values())

    # -- action servers and clients
    def add_action(self, node: Any, endpoint: Any, name: str, action_type: Any,
                   role: str) -> ActionEntry | None:
        """Record an action server (``role="server"``) or client of ``node`` named ``name``
        (fully qualified, as the graph lists it); its entry."""
        node_name = self.node_name(node)
        if node_name is None:
            return None
        with self._lock:
            index = sum(1 for e in self._actions.values()
                        if e.node == node_name and e.service == name and e.role == role)
            entry = ActionEntry(node=node_name, service=name,
                                type=type_name(action_type).replace("/msg/", "/action/", 1),
                                index=index, role=role, ref=weakref.ref(endpoint))
            self._actions[id(endpoint)] = entry
        self._changed()
        return entry

    def remove_action(self, endpoint: Any) -> None:
        with self._lock:
            found = self._actions.pop(id(endpoint), None) is not None
        if found:
            self._changed()

    def action_entry(self, endpoint: Any) -> ActionEntry | None:
        """The entry of a live action server or client (None if not registered)."""
        with self._lock:
            return self._actions.get(id(endpoint))

    def actions(self, action: str | None = None, role: str | None = None) -> list[ActionEntry]:
        with self._lock:
            return [e for e in self._actions.values()
                    if e.ref() is not None and (action is None or e.service == action)
                    and (role is None or e.role == role)]

    def actions_in_forked_child(self) -> list[ActionEntry]:
        """Every action entry, without the lock (see publishers_in_forked_child)."""
        return list(self._actions.values())

    def topics(self) -> Iterator[str]:
        seen = {e.topic for e in self.publishers()} | {e.topic for e in self.subscriptions()}
        return iter(sorted(seen))

    def snapshot(self) -> dict[str, Any]:
        return {
            "nodes": self.nodes(),
            "publishers": [e.describe() for e in self.publishers()],
            "subscriptions": [e.describe() for e in self.subscriptions()],
            "services": [e.describe() for e in self.services()],
            "actions": [e.describe() for e in self.actions()],
        }
