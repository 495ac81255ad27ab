"""Validation of fully-qualified ROS names (topics and nodes).

faultplane compares names after ROS name resolution: agents report the resolved names
of their endpoints (namespaces and remaps applied), so the user gives the resolved,
fully-qualified name too. A relative or malformed name is a ValueError naming the
problem.
"""

from __future__ import annotations

import re

_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def _validate(kind: str, name: object) -> str:
    if not isinstance(name, str):
        raise TypeError(f"{kind} name must be a str, got {type(name).__name__}")
    if not name:
        raise ValueError(f"{kind} name is empty")
    if not name.startswith("/"):
        raise ValueError(f"{kind} name {name!r} is relative: give the fully-qualified name, "
                         f"e.g. '/{name.lstrip('~/')}'")
    if name == "/":
        raise ValueError(f"{kind} name {name!r} has no name after the namespace")
    if name.endswith("/"):
        raise ValueError(f"{kind} name {name!r} ends with '/'")
    if "//" in name:
        raise ValueError(f"{kind} name {name!r} contains '//'")
    for token in name[1:].split("/"):
        if not _TOKEN.match(token):
            raise ValueError(f"{kind} name {name!r} has an invalid part {token!r}: parts are "
                             "letters, digits and '_', not starting with a digit")
    return name


def validate_topic_name(topic: object) -> str:
    """``topic`` if it is a valid fully-qualified topic name, else ValueError/TypeError."""
    return _validate("topic", topic)


def validate_node_name(node: object) -> str:
    """``node`` if it is a valid fully-qualified node name, else ValueError/TypeError."""
    return _validate("node", node)


def validate_service_name(service: object) -> str:
    """``service`` if it is a valid fully-qualified service name, else ValueError/TypeError."""
    return _validate("service", service)


def validate_action_name(action: object) -> str:
    """``action`` if it is a valid fully-qualified action name, else ValueError/TypeError."""
    return _validate("action", action)
