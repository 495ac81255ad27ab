"""rclpy patches: tell the agent when nodes and endpoints come and go; route service calls.

Nodes, publishers, subscriptions, service servers and clients are observed from
``Node``'s methods. Service traffic is routed through the observer where rclpy handles
it: ``Executor._take_service`` (a request, before the server's callback, and its
response), ``Executor._take_client`` (a response, before the client's future) and
``Client.call_async`` (a request, before it is sent); the observer returns None for an
endpoint without faults and rclpy's own code runs. Actions likewise, on ``rclpy.action``'s
classes (they sit on rcl's action functions, not on ``Service``/``Client``):
``ActionServer._execute_goal_request`` (a goal, before the goal callback),
``ActionServer._send_result_response`` (a result, before it is sent),
``ServerGoalHandle.publish_feedback``, ``ActionClient.send_goal_async`` (a goal, before
it is sent) and ``ActionClient.execute`` (what the client's waitable took: goal
responses, feedback, status and results, before rclpy hands them on).
``Clock.create_jump_callback`` and ``JumpHandle.unregister`` are recorded in
``clock_jumps`` (a skewed clock fires them). Until the agent has its fault set,
``Executor._take_subscription`` waits behind the startup gate (then that wrapper goes).

Installed from post-import hooks on ``rclpy.node``, ``rclpy.executors``,
``rclpy.clock`` and ``rclpy.action`` (importing the agent never imports rclpy),
idempotently, and undoable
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
    # Whether a new process's takes no longer wait for its fault set (StartupGate).
    def startup_gate_open(self) -> bool: ...
    def before_take(self) -> None: ...
    # None: no fault on this endpoint, rclpy's own method runs.
    def take_request(self, executor: Any, server: Any) -> Any: ...
    def take_response(self, executor: Any, client: Any) -> Any: ...
    def call_async(self, client: Any, request: Any, send: Any) -> Any: ...
    # Actions (rclpy.action): the endpoints, then their traffic (None: rclpy's code runs).
    def action_created(self, node: Any, endpoint: Any, name: str, action_type: Any,
                       role: str) -> None: ...
    def action_destroyed(self, endpoint: Any) -> None: ...
    def action_goal_request(self, server: Any, taken: Any, original: Any) -> Any: ...
    def action_result_response(self, server: Any, header: Any, future: Any,
                               original: Any) -> Any: ...
    def action_feedback(self, goal_handle: Any, feedback: Any) -> Any: ...
    def action_send_goal(self, client: Any, goal: Any, kwargs: dict[str, Any],
                         original: Any) -> Any: ...
    def action_client_execute(self, client: Any, taken: Any, original: Any) -> Any: ...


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


def _action_endpoint_init(role: str) -> Any:
    def wrapper(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
        result = wrapped(*args, **kwargs)
        # ActionServer(node, action_type, action_name, ...), ActionClient the same.
        names = ("node", "action_type", "action_name")
        node, action_type, name = (args[i] if len(args) > i else kwargs[n]
                                   for i, n in enumerate(names))
        _notify("action_created", node, instance, name, action_type, role)
        return result
    return wrapper


def _action_destroy(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    _notify("action_destroyed", instance)
    return wrapped(*args, **kwargs)


def _execute_goal_request(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    routed = _routed("action_goal_request", instance, args[0], wrapped)
    return wrapped(*args, **kwargs) if routed is None else routed


def _send_result_response(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    routed = _routed("action_result_response", instance, args[0], args[1], wrapped)
    return wrapped(*args, **kwargs) if routed is None else None


def _publish_feedback(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    feedback = args[0] if args else kwargs["feedback"]
    routed = _routed("action_feedback", instance, feedback)
    return wrapped(*args, **kwargs) if routed is None else None


def _send_goal_async(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    goal = args[0] if args else kwargs["goal"]
    rest = dict(zip(("feedback_callback", "goal_uuid"), args[1:], strict=False), **kwargs)
    rest.pop("goal", None)
    routed = _routed("action_send_goal", instance, goal, rest, wrapped)
    return wrapped(*args, **kwargs) if routed is None else routed


def _action_client_execute(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    routed = _routed("action_client_execute", instance, args[0], wrapped)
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


def _take_subscription(wrapped: Any, instance: Any, args: Any, kwargs: Any) -> Any:
    _notify("before_take")  # until the startup gate opens: then this wrapper goes
    return wrapped(*args, **kwargs)


_EXECUTOR_WRAPPERS = {"_take_service": _take_service, "_take_client": _take_client}
# Only while the agent's startup gate is closed (a subscription's message taken before
# the sync would miss a subscriber-side fault); removed by open_startup_gate, so a
# running process pays nothing per message.
_STARTUP_WRAPPERS = {"_take_subscription": _take_subscription}
_startup_installed: list[tuple[Any, str, Any]] = []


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
# rclpy.action: the goal request (before the goal callback; the goal handle after it),
# the result response, the feedback a goal publishes; at a client the goal's send and
# what its waitable took (goal responses, feedback, status, results).
_ACTION_SERVER_WRAPPERS = {"__init__": _action_endpoint_init("server"),
                           "destroy": _action_destroy,
                           "_execute_goal_request": _execute_goal_request,
                           "_send_result_response": _send_result_response}
_GOAL_HANDLE_WRAPPERS = {"publish_feedback": _publish_feedback}
_ACTION_CLIENT_WRAPPERS = {"__init__": _action_endpoint_init("client"),
                           "destroy": _action_destroy,
                           "send_goal_async": _send_goal_async,
                           "execute": _action_client_execute}


def _patch_class(cls: Any, wrappers: dict[str, Any],
                 installed: list[tuple[Any, str, Any]] | None = None) -> None:
    """Wrap ``cls``'s methods (the caller holds the lock), recorded in ``installed``."""
    import wrapt

    for name, wrapper in wrappers.items():
        original = cls.__dict__[name]
        setattr(cls, name, wrapt.FunctionWrapper(original, wrapper))
        (_installed if installed is None else installed).append((cls, name, original))


def _restore(installed: list[tuple[Any, str, Any]]) -> None:
    while installed:
        owner, name, original = installed.pop()
        setattr(owner, name, original)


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
        observer = _observer
        if observer is not None and not observer.startup_gate_open():
            _patch_class(module.Executor, _STARTUP_WRAPPERS, _startup_installed)
    log.debug("rclpy.executors.Executor patched")


def open_startup_gate() -> None:
    """Subscriptions' takes stop waiting for the fault set, for good (idempotent)."""
    if not _startup_installed:  # the usual case, without the lock
        return
    with _lock:
        _restore(_startup_installed)


def _patch_action_server_module(module: Any) -> None:
    with _lock:
        if _patched(module.ActionServer):
            return
        _patch_class(module.ActionServer, _ACTION_SERVER_WRAPPERS)
        _patch_class(module.ServerGoalHandle, _GOAL_HANDLE_WRAPPERS)
    log.debug("rclpy.action.server patched")


def _patch_action_client_module(module: Any) -> None:
    with _lock:
        if _patched(module.ActionClient):
            return
        _patch_class(module.ActionClient, _ACTION_CLIENT_WRAPPERS)
    log.debug("rclpy.action.client patched")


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
    "rclpy.action.server": _guarded(_patch_action_server_module,
                                    "rclpy.action.server; actions are not faulted"),
    "rclpy.action.client": _guarded(_patch_action_client_module,
                                    "rclpy.action.client; actions are not faulted"),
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
        _restore(_startup_installed)
        _restore(_installed)
