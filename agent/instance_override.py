"""An instance attribute standing in for a method of one rclpy object, and its undo.

A node fault changes one object only (this node's ``set_parameters``, this clock's
``now``): an instance attribute shadows the class's method for that object, at no cost
to any other. The override is marked, so undoing it never removes someone else's.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from typing import Any

_MARK = "__faultplane_override__"
# Every override in place: (id of the object, attribute) -> the object. A forked child
# drops them all at once (restore_all_in_forked_child).
_active: dict[tuple[int, str], weakref.ref[Any]] = {}


def original(obj: Any, name: str) -> Callable[..., Any]:
    """The class's ``name`` bound to ``obj`` (what an override calls through to)."""
    return getattr(type(obj), name).__get__(obj)  # type: ignore[no-any-return]


def override(obj: Any, name: str, replacement: Callable[..., Any]) -> None:
    """Make ``obj.name`` be ``replacement`` (replacing an override of ours)."""
    setattr(replacement, _MARK, True)
    setattr(obj, name, replacement)
    _active[(id(obj), name)] = weakref.ref(obj)


def overridden(obj: Any, name: str) -> bool:
    return getattr(vars(obj).get(name), _MARK, False) is True


def restore(obj: Any, name: str) -> None:
    """The class's method again on ``obj``, if the override there is ours."""
    _active.pop((id(obj), name), None)
    if overridden(obj, name):
        delattr(obj, name)


def restore_all_in_forked_child() -> None:
    """Every override undone, quietly (a forked child drops the faults it inherited)."""
    for (_, name), ref in list(_active.items()):
        obj = ref()
        if obj is not None and overridden(obj, name):
            delattr(obj, name)
    _active.clear()
