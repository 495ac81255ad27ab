"""An instance attribute standing in for a method of one rclpy object, and its undo.

A node fault changes one object only (this node's ``set_parameters``, this clock's
``now``): an instance attribute shadows the class's method for that object, at no cost
to any other. The override is marked, so undoing it never removes someone else's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

_MARK = "__faultplane_override__"


def original(obj: Any, name: str) -> Callable[..., Any]:
    """The class's ``name`` bound to ``obj`` (what an override calls through to)."""
    return getattr(type(obj), name).__get__(obj)  # type: ignore[no-any-return]


def override(obj: Any, name: str, replacement: Callable[..., Any]) -> None:
    """Make ``obj.name`` be ``replacement`` (replacing an override of ours)."""
    setattr(replacement, _MARK, True)
    setattr(obj, name, replacement)


def overridden(obj: Any, name: str) -> bool:
    return getattr(vars(obj).get(name), _MARK, False) is True


def restore(obj: Any, name: str) -> None:
    """The class's method again on ``obj``, if the override there is ours."""
    if overridden(obj, name):
        delattr(obj, name)
