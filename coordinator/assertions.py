"""The assertions users of roboticks' SDK know, across processes, without a test node.

``assert_topic_published``, ``assert_service_response``, ``assert_action_result`` and
``assert_param_equals`` take the SDK's parameters (``roboticks.assertions``: the topic
or service or action name, its type, ``within`` seconds, ``predicate``, ``feedback_cb``),
but need no rclpy node of the test's own: each works in the coordinator's private rclpy
context (a node named ``_faultplane_...``, which the in-process agent does not fault
unless ``faulted=True`` is asked for), on the run's domain, against any process of the
graph. Types are looked up on the ROS graph when not given.

A failure is an :class:`AssertionTimeout` (an AssertionError and a TimeoutError, as the
SDK raises either) saying what was seen instead. ``assert_tf_transform`` is not here:
tf2 (``tf2_ros``) is not published on PyPI for Jazzy, the wheels faultplane installs;
see docs/reference.md.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

from .coordinator import Coordinator, resolve_coordinator
from .faults.node_block import check_coordinator
from .graph import poll_graph
from .msgdefs import interface_class
from .names import validate_node_name, validate_service_name
from .topic_watch import Predicate, describe_predicate, private_node, watch

DEFAULT_WITHIN_S = 5.0


class AssertionTimeout(AssertionError, TimeoutError):
    """What an ``assert_*`` helper raises when its ``within`` ran out."""


def _check_within(within: object) -> float:
    if isinstance(within, bool) or not isinstance(within, int | float) or \
            not math.isfinite(within) or within < 0:
        raise ValueError(f"within must be a finite number of seconds >= 0, got {within!r}")
    return float(within)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 300 else text[:297] + "..."


@contextlib.contextmanager
def _spun_node(coord: Coordinator, purpose: str, faulted: bool) -> Iterator[tuple[Any, Any]]:
    """A private node and an executor of its own (spun by the caller), destroyed after."""
    from rclpy.executors import SingleThreadedExecutor

    node = private_node(coord, purpose, faulted=faulted)
    executor = SingleThreadedExecutor(context=coord.graph.node.context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        with contextlib.suppress(Exception):
            executor.shutdown(timeout_sec=1.0)
        node.destroy_node()  # type: ignore[no-untyped-call]


def _spin_until(executor: Any, future: Any, deadline: float) -> bool:
    executor.spin_until_future_complete(future, timeout_sec=max(0.0, deadline - time.monotonic()))
    return bool(future.done())


def _interface_type(coord: Coordinator, name: str, kind: str, deadline: float,
                    listing: Callable[[], dict[str, list[str]]]) -> str:
    """The graph's type of service/action ``name``, waiting until ``deadline``."""
    types = poll_graph(lambda: listing().get(name, []), bool, deadline)
    if not types:
        known = sorted(listing())
        raise AssertionTimeout(f"{kind} {name!r} is not on the ROS graph (known: "
                               f"{', '.join(known[:20]) or 'none'})")
    return str(types[0])


def assert_topic_published(topic: str, msg_type: Any = None, within: float = DEFAULT_WITHIN_S,
                           predicate: Predicate | None = None, *,
                           coordinator: Coordinator | None = None,
                           faulted: bool = False) -> Any:
    """The first message published on ``topic`` from now on that satisfies ``predicate``
    (any message when None), waiting up to ``within`` seconds; the topic may appear on the
    graph meanwhile. ``msg_type``: the expected message class (checked against the
    graph's type; default: the graph's). A :func:`faultplane.watch` underneath
    (``faulted``: see there)."""
    bound = _check_within(within)
    if msg_type is not None and not hasattr(msg_type, "_TYPE_SUPPORT"):
        raise TypeError(f"msg_type must be a ROS 2 message class, got {msg_type!r}")
    deadline = time.monotonic() + bound
    while True:
        try:
            watched = watch(topic, coordinator=coordinator, faulted=faulted)
            break
        except LookupError as exc:  # UnknownTopicError: not on the graph (yet)
            if time.monotonic() >= deadline:
                raise AssertionTimeout(f"nothing published on {topic} within {bound:g} s: "
                                       f"{exc}") from None
    with watched:
        if msg_type is not None:
            expected = f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"
            if watched.type != expected:
                raise TypeError(f"{topic} carries {watched.type}, not {expected}")
        try:
            return watched.first(predicate, after=watched.started_at,
                                 timeout=max(0.0, deadline - time.monotonic())).message
        except TimeoutError:
            raise AssertionTimeout(watched.describe_miss(predicate, watched.started_at,
                                                         bound)) from None


def assert_service_response(service: str, srv_type: Any = None, request: Any = None,
                            within: float = DEFAULT_WITHIN_S,
                            predicate: Predicate | None = None, *,
                            coordinator: Coordinator | None = None,
                            faulted: bool = False) -> Any:
    """Call ``service`` with ``request`` (default: an empty request) and return the
    response, waiting up to ``within`` seconds for the server and the response; with
    ``predicate``, the response must satisfy it. ``srv_type``: the service class
    (default: the graph's type). ``faulted=True``: the client is one the in-process
    agent faults (service faults placed at the clients reach it)."""
    validate_service_name(service)
    bound = _check_within(within)
    coord = resolve_coordinator(check_coordinator(coordinator))
    deadline = time.monotonic() + bound
    if srv_type is None:
        srv_type = interface_class(_interface_type(coord, service, "service", deadline,
                                                   coord.graph.services), "srv")
    if request is None:
        request = srv_type.Request()
    with _spun_node(coord, "client", faulted) as (node, executor):
        client = node.create_client(srv_type, service)
        if not client.wait_for_service(timeout_sec=max(0.0, deadline - time.monotonic())):
            raise AssertionTimeout(f"service {service}: no server within {bound:g} s")
        future = client.call_async(request)
        if not _spin_until(executor, future, deadline):
            raise AssertionTimeout(f"service {service}: no response within {bound:g} s "
                                   f"to {_short(request)}")
        response = future.result()
    if predicate is not None and not predicate(response):
        raise AssertionError(f"service {service}: the response does not satisfy "
                             f"{describe_predicate(predicate)}: {_short(response)}")
    return response


def assert_action_result(action: str, action_type: Any = None, goal: Any = None,
                         within: float = DEFAULT_WITHIN_S,
                         feedback_cb: Callable[[Any], None] | None = None, *,
                         coordinator: Coordinator | None = None) -> Any:
    """Send ``goal`` (default: an empty goal) to ``action`` and return its result message,
    waiting up to ``within`` seconds for the server, the acceptance and the terminal
    result; ``feedback_cb`` gets each feedback message. AssertionError if the goal is
    rejected or ends other than succeeded (aborted, canceled: its status is named).
    ``action_type``: the action class (default: the graph's type)."""
    from action_msgs.msg import GoalStatus
    from rclpy.action.client import ActionClient
    from rclpy.action.graph import get_action_names_and_types

    validate_service_name(action)  # action names follow the same rules
    bound = _check_within(within)
    coord = resolve_coordinator(check_coordinator(coordinator))
    deadline = time.monotonic() + bound
    if action_type is None:
        def actions() -> dict[str, list[str]]:
            return {n: list(t) for n, t in get_action_names_and_types(coord.graph.node)}
        action_type = interface_class(_interface_type(coord, action, "action", deadline,
                                                      actions), "action")
    if goal is None:
        goal = action_type.Goal()
    with _spun_node(coord, "action_client", False) as (node, executor):
        client = ActionClient(node, action_type, action)  # type: ignore[no-untyped-call]
        try:
            wait = max(0.0, deadline - time.monotonic())
            if not client.wait_for_server(timeout_sec=wait):  # type: ignore[no-untyped-call]
                raise AssertionTimeout(f"action {action}: no server within {bound:g} s")
            callback = None if feedback_cb is None else (lambda f: feedback_cb(f.feedback))
            sent = client.send_goal_async(  # type: ignore[no-untyped-call]
                goal, feedback_callback=callback)
            if not _spin_until(executor, sent, deadline):
                raise AssertionTimeout(f"action {action}: the goal was neither accepted nor "
                                       f"rejected within {bound:g} s")
            handle = sent.result()
            if not handle.accepted:
                raise AssertionError(f"action {action}: goal rejected: {_short(goal)}")
            done = handle.get_result_async()
            if not _spin_until(executor, done, deadline):
                raise AssertionTimeout(f"action {action}: no result within {bound:g} s")
            outcome = done.result()
        finally:
            client.destroy()  # type: ignore[no-untyped-call]
    names = {v: k for k, v in vars(GoalStatus).items() if k.startswith("STATUS_")}
    if outcome.status != GoalStatus.STATUS_SUCCEEDED:
        raise AssertionError(f"action {action}: the goal ended "
                             f"{names.get(outcome.status, outcome.status)}: "
                             f"{_short(outcome.result)}")
    return outcome.result


def assert_param_equals(node: str, name: str, expected: Any,
                        within: float = DEFAULT_WITHIN_S, *,
                        coordinator: Coordinator | None = None) -> Any:
    """Until the parameter ``name`` of node ``node`` (fully qualified) equals
    ``expected``, read through its ``get_parameters`` service, within ``within`` seconds;
    the value. The AssertionTimeout names the last value read (or that the parameter is
    not set, or the node does not answer)."""
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python

    validate_node_name(node)
    if not isinstance(name, str) or not name:
        raise TypeError(f"name must be a parameter name (a non-empty str), got {name!r}")
    bound = _check_within(within)
    coord = resolve_coordinator(check_coordinator(coordinator))
    deadline = time.monotonic() + bound
    service = f"{node}/get_parameters"
    last = "no answer"
    with _spun_node(coord, "params", False) as (helper, executor):
        client = helper.create_client(GetParameters, service)
        if not client.wait_for_service(timeout_sec=max(0.0, deadline - time.monotonic())):
            raise AssertionTimeout(f"parameter {name} of {node}: {service} not served within "
                                   f"{bound:g} s (is the node up, with parameter services?)")
        while True:
            future = client.call_async(GetParameters.Request(names=[name]))
            if _spin_until(executor, future, deadline):
                values = future.result().values
                if not values or values[0].type == 0:  # PARAMETER_NOT_SET
                    last = "not set"
                else:
                    value = parameter_value_to_python(values[0])
                    if value == expected:
                        return value
                    last = _short(value)
            if time.monotonic() >= deadline:
                raise AssertionTimeout(f"parameter {name} of {node} is {last}, not "
                                       f"{_short(expected)} (waited {bound:g} s)")
            time.sleep(0.05)  # a parameter has no change notification to wait on here
