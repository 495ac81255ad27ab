"""rclpy patches: tell the agent when nodes, publishers and subscriptions come and go.

Installed from a post-import hook on ``rclpy.node`` (importing the agent never imports
rclpy), idempotently, and undoable with :func:`uninstall`. The wrappers are
``wrapt.FunctionWrapper`` objects, so ``inspect.signature`` and friends still see the
originals. Pitfalls kept in mind:

- an exception escaping a post-import hook would make the host's ``import rclpy`` fail,
  so the hook and every observer call catch everything;
- the original rclpy call always runs, and its result or exception reaches the caller
  unchanged: the observer is notified only after it succeeded;
- ``rclpy.create_node`` constructs ``Node``, so patching ``Node.__init__`` covers it (and
  every ``Node`` subclass).
"""

from __future__ import annotations

import logging
import sys
import threading
from typing import Any, Protocol

log = logging.getLogger("faultplane.agent.patches")

_lock = threading.Lock()
_installed: list[tuple[Any, str, Any]] = []  # (owner, attribute, original)
_observer: Observer | None = None
_hook_registered = False


class Observer(Protocol):
    def node_created(self, node: Any) -> None: ...
    def node_destroyed(self, node: Any) -> None: ...
    def publisher_created(self, node: Any, publisher: Any) -> None: ...
    def publisher_destroyed(self, node: Any, publisher: Any) -> None: ...
    def subscription_created(self, node: Any, subscription: Any, raw: bool) -> None: ...
    def subscription_destroyed(self, node: Any, subscription: Any) -> None: ...


def _notify(method: str, *args: Any) -> None:
    observer = _observer
    if observer is None:
        return
    try:
        getattr(observer, method)(*args)
    except Exception:  # never let the agent break the host's rclpy call
        log.exception("faultplane observer %s failed", method)


def _node_init(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    result = wrapped(*args, **kwargs)
    _notify("node_created", instance)
    return result


def _create_publisher(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    publisher = wrapped(*args, **kwargs)
    _notify("publisher_created", instance, publisher)
    return publisher


def _create_subscription(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    subscription = wrapped(*args, **kwargs)
    _notify("subscription_created", instance, subscription, bool(kwargs.get("raw", False)))
    return subscription


def _destroy_publisher(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    publisher = args[0] if args else kwargs.get("publisher")
    result = wrapped(*args, **kwargs)
    _notify("publisher_destroyed", instance, publisher)
    return result


def _destroy_subscription(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    subscription = args[0] if args else kwargs.get("subscription")
    result = wrapped(*args, **kwargs)
    _notify("subscription_destroyed", instance, subscription)
    return result


def _destroy_node(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    # Tell the observer first: after destroy_node the node's handle is gone.
    _notify("node_destroyed", instance)
    return wrapped(*args, **kwargs)


_NODE_WRAPPERS = {
    "__init__": _node_init,
    "create_publisher": _create_publisher,
    "create_subscription": _create_subscription,
    "destroy_publisher": _destroy_publisher,
    "destroy_subscription": _destroy_subscription,
    "destroy_node": _destroy_node,
}


def _patch_node_module(module: Any) -> None:
    import wrapt

    with _lock:
        if _installed:
            return
        node_cls = module.Node
        for name, wrapper in _NODE_WRAPPERS.items():
            original = node_cls.__dict__[name]
            setattr(node_cls, name, wrapt.FunctionWrapper(original, wrapper))
            _installed.append((node_cls, name, original))
    log.debug("rclpy.node.Node patched")


def _on_rclpy_node_import(module: Any) -> None:
    try:
        _patch_node_module(module)
    except Exception:  # an exception here would fail the host's `import rclpy`
        log.exception("faultplane could not patch rclpy; the agent stays inert")


def install(observer: Observer) -> None:
    """Route rclpy events to ``observer``; patch rclpy now or as soon as it is imported."""
    global _observer, _hook_registered
    _observer = observer
    import wrapt

    with _lock:
        registered = _hook_registered
        _hook_registered = True
    if registered:
        module = sys.modules.get("rclpy.node")
        if module is not None:  # re-install after uninstall()
            _on_rclpy_node_import(module)
        return
    # Fires at once if rclpy.node is already imported, otherwise on its import.
    wrapt.register_post_import_hook(_on_rclpy_node_import, "rclpy.node")


def forget_observer_in_forked_child() -> None:
    """Stop notifying the observer, without the lock (a forked child's one thread)."""
    global _observer
    _observer = None


def uninstall() -> None:
    """Restore the original rclpy methods and stop notifying the observer."""
    global _observer
    with _lock:
        _observer = None
        while _installed:
            owner, name, original = _installed.pop()
            setattr(owner, name, original)
