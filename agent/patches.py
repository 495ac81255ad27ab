"""rclpy patches: tell the agent when nodes and endpoints come and go; route service calls.

Nodes, publishers, subscriptions, service servers and clients are observed from
``Node``'s methods. Service traffic is routed through the observer where rclpy handles
it: ``Executor._take_service`` (a request, before the server's callback, and its
response), ``Executor._take_client`` (a response, before the client's future) and
``Client.call_async`` (a request, before it is sent); the observer returns None for an
endpoint without faults and rclpy's own code runs. ``Clock.create_jump_callback`` and
``JumpHandle.unregister`` are recorded in ``clock_jumps`` (a skewed clock fires them).

Installed from post-import hooks on ``rclpy.node``, ``rclpy.executors`` and
``rclpy.clock`` (importing the agent never imports rclpy), idempotently, and undoable
with :func:`uninstall`. The wrappers are ``wrapt.FunctionWrapper`` objects, so
``inspect.signature`` and friends still see the originals. Pitfalls kept in mind:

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
from collections.abc import Callable
from typing import Any, Protocol

from . import clock_jumps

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
    def service_created(self, node: Any, endpoint: Any, role: str) -> None: ...
    def service_destroyed(self, node: Any, endpoint: Any) -> None: ...
    # None: no fault on this endpoint, rclpy's own method runs.
    def take_request(self, executor: Any, server: Any) -> Any: ...
    def take_response(self, executor: Any, client: Any) -> Any: ...
    def call_async(self, client: Any, request: Any, send: Any) -> Any: ...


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


def _create_service(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    server = wrapped(*args, **kwargs)
    _notify("service_created", instance, server, "server")
    return server


def _create_client(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    client = wrapped(*args, **kwargs)
    _notify("service_created", instance, client, "client")
    return client


def _destroy_service(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    endpoint = args[0] if args else kwargs.get("service", kwargs.get("client"))
    result = wrapped(*args, **kwargs)
    _notify("service_destroyed", instance, endpoint)
    return result


def _routed(method: str, *args: Any) -> Any:
    """The observer's handling of a service event, or None to let rclpy's code run."""
    observer = _observer
    if observer is None:
        return None
    try:
        return getattr(observer, method)(*args)
    except Exception:  # never let the agent break the host's service traffic
        log.exception("faultplane observer %s failed", method)
        return None


def _take_service(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    routed = _routed("take_request", instance, args[0])
    return wrapped(*args, **kwargs) if routed is None else routed


def _take_client(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    routed = _routed("take_response", instance, args[0])
    return wrapped(*args, **kwargs) if routed is None else routed


def _call_async(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    routed = _routed("call_async", instance, args[0] if args else kwargs["request"],
                     lambda request: wrapped(request))
    return wrapped(*args, **kwargs) if routed is None else routed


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
    "create_service": _create_service,
    "create_client": _create_client,
    "destroy_service": _destroy_service,
    "destroy_client": _destroy_service,
}
_EXECUTOR_WRAPPERS = {"_take_service": _take_service, "_take_client": _take_client}


def _create_jump_callback(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    handle = wrapped(*args, **kwargs)
    try:
        threshold = args[0] if args else kwargs["threshold"]
        clock_jumps.record(instance, threshold, kwargs.get("pre_callback"),
                           kwargs.get("post_callback"), handle)
    except Exception:  # never let the agent break the host's rclpy call
        log.exception("faultplane could not record a clock jump callback")
    return handle


def _unregister_jump_callback(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    result = wrapped(*args, **kwargs)
    clock_jumps.forget(instance)
    return result


_CLOCK_WRAPPERS = {"create_jump_callback": _create_jump_callback}
_JUMP_HANDLE_WRAPPERS = {"unregister": _unregister_jump_callback}
_CLIENT_WRAPPERS = {"call_async": _call_async}


def _patch_class(cls: Any, wrappers: dict[str, Any]) -> None:
    """Wrap ``cls``'s methods (the caller holds the lock)."""
    import wrapt

    for name, wrapper in wrappers.items():
        original = cls.__dict__[name]
        setattr(cls, name, wrapt.FunctionWrapper(original, wrapper))
        _installed.append((cls, name, original))


def _patched(cls: Any) -> bool:
    return any(owner is cls for owner, _, _ in _installed)


def _patch_node_module(module: Any) -> None:
    with _lock:
        if _patched(module.Node):
            return
        _patch_class(module.Node, _NODE_WRAPPERS)
        client_cls = sys.modules["rclpy.client"].Client  # imported by rclpy.node
        _patch_class(client_cls, _CLIENT_WRAPPERS)
    log.debug("rclpy.node.Node and rclpy.client.Client patched")


def _patch_executors_module(module: Any) -> None:
    with _lock:
        if _patched(module.Executor):
            return
        _patch_class(module.Executor, _EXECUTOR_WRAPPERS)
    log.debug("rclpy.executors.Executor patched")


def _patch_clock_module(module: Any) -> None:
    with _lock:
        if _patched(module.Clock):
            return
        _patch_class(module.Clock, _CLOCK_WRAPPERS)
        _patch_class(module.JumpHandle, _JUMP_HANDLE_WRAPPERS)
    log.debug("rclpy.clock.Clock patched")


def _guarded(patch: Callable[[Any], None], failure: str) -> Callable[[Any], None]:
    """The post-import hook running ``patch``: an exception escaping it would fail the
    host's ``import rclpy``, so it is logged (``failure``: what then does not work)."""
    def hook(module: Any) -> None:
        try:
            patch(module)
        except Exception:
            log.exception("faultplane could not patch %s", failure)
    return hook


_HOOKS = {
    "rclpy.node": _guarded(_patch_node_module, "rclpy; the agent stays inert"),
    "rclpy.executors": _guarded(_patch_executors_module,
                                "rclpy's executors; services are not faulted"),
    "rclpy.clock": _guarded(_patch_clock_module, "rclpy's clocks; jump callbacks do not fire"),
}


def install(observer: Observer) -> None:
    """Route rclpy events to ``observer``; patch rclpy now or as soon as it is imported."""
    global _observer, _hook_registered
    _observer = observer
    import wrapt

    with _lock:
        registered = _hook_registered
        _hook_registered = True
    if registered:
        for name, hook in _HOOKS.items():
            module = sys.modules.get(name)
            if module is not None:  # re-install after uninstall()
                hook(module)
        return
    # Each fires at once if its module is already imported, otherwise on its import.
    for name, hook in _HOOKS.items():
        wrapt.register_post_import_hook(hook, name)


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
