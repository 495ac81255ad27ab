"""The faults on nodes in one process, through the agent's fault table: rclpy nodes of
this process, no coordinator. reject_parameters on the node's setters, skew_clock on its
clock and its jump callbacks, restored at removal, at the fail-safe and for nodes that
come later."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from faultplane_agent import clock_jumps, patches, rules
from faultplane_agent.fault_table import FaultTable
from faultplane_agent.protocol import FaultSpec
from faultplane_agent.registry import Registry


class _Observer:
    """Nothing observed: the tests register their nodes by hand."""

    def __getattr__(self, name: str) -> Any:
        return lambda *args: None


@pytest.fixture
def context() -> Iterator[Any]:
    import rclpy
    from rclpy.context import Context

    patches.install(_Observer())  # records jump callbacks (as an agent's start does)
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    ctx.try_shutdown()
    patches.uninstall()


def _node(context: Any, name: str) -> Any:
    import rclpy

    node = rclpy.create_node(name, context=context)
    node.declare_parameter("max_speed", 0.5)
    node.declare_parameter("mode", "auto")
    return node


def _reject(fault_id: str, node: str, names: list[str] | None) -> FaultSpec:
    return FaultSpec(fault_id=fault_id, kind="reject_parameters", topic=node,
                     params={"names": names, "reason": "no"}, placement="node",
                     target_nodes=[node])


def _skew(fault_id: str, nodes: list[str], offset_s: float, rate: float = 1.0) -> FaultSpec:
    return FaultSpec(fault_id=fault_id, kind="skew_clock", topic="clock",
                     params={"offset_s": offset_s, "rate": rate}, placement="node",
                     target_nodes=nodes)


def _set(node: Any, **values: Any) -> list[tuple[bool, str]]:
    from rclpy.parameter import Parameter

    results = node.set_parameters([Parameter(k, value=v) for k, v in values.items()])
    return [(r.successful, r.reason) for r in results]


def test_reject_parameters_shadows_the_setters_until_removed(context: Any) -> None:
    from rclpy.parameter import Parameter

    registry = Registry()
    table = FaultTable(registry, events=lambda event: None)
    node, other = _node(context, "target"), _node(context, "bystander")
    registry.add_node(node)
    registry.add_node(other)
    assert table.install(_reject("r1", "/target", ["max_speed"]))["nodes"] == 1
    assert _set(node, max_speed=1.0, mode="manual") == [(False, "no"), (True, "")]
    atomic = node.set_parameters_atomically([Parameter("max_speed", value=1.0),
                                             Parameter("mode", value="x")])
    assert (atomic.successful, atomic.reason) == (False, "no")
    assert node.get_parameter("max_speed").value == 0.5  # nothing changed
    assert node.get_parameter("mode").value == "manual"
    assert _set(other, max_speed=2.0) == [(True, "")]   # another node is not targeted
    counters = table.remove("r1")["counters"]
    assert (counters["rejected"], counters["passed"], counters["seen"]) == (3, 1, 4)
    assert "set_parameters" not in vars(node)           # the class's method again
    assert _set(node, max_speed=1.0) == [(True, "")]


def test_a_node_created_later_is_faulted_and_clear_restores_every_node(context: Any) -> None:
    registry = Registry()
    table = FaultTable(registry, events=lambda event: None)
    table.install(_reject("r1", "/late", None))
    late = _node(context, "late")
    registry.add_node(late)
    table.endpoint_added()  # what the agent's node_created does
    assert _set(late, mode="x") == [(False, "no")]
    # Declarations are no sets: a targeted node still declares (and its overrides apply).
    assert late.declare_parameter("extra", 1.0).value == 1.0
    assert table.clear() == 1  # the fail-safe
    assert _set(late, mode="x") == [(True, "")]


def test_skew_clock_offsets_and_scales_and_steps_between_the_jump_callbacks(
        context: Any) -> None:
    from rclpy.clock import JumpThreshold
    from rclpy.duration import Duration

    registry = Registry()
    table = FaultTable(registry, events=lambda event: None)
    node, other = _node(context, "timed"), _node(context, "untimed")
    registry.add_node(node)
    registry.add_node(other)
    clock = node.get_clock()
    seen: list[Any] = []
    handle = clock.create_jump_callback(
        JumpThreshold(min_forward=Duration(seconds=1), min_backward=Duration(seconds=-1)),
        pre_callback=lambda: seen.append(("pre", clock.now().nanoseconds)),
        post_callback=lambda jump: seen.append(("post", jump.delta.nanoseconds)))
    real = clock.now().nanoseconds
    table.install(_skew("s1", ["/timed"], 100.0, rate=2.0))
    skewed = clock.now().nanoseconds
    assert 100e9 <= skewed - real < 100.5e9
    assert abs(other.get_clock().now().nanoseconds - real) < 0.5e9
    # The pre-callback read the clock before the change, the post one got the step.
    assert [k for k, _ in seen] == ["pre", "post"] and seen[0][1] - real < 0.5e9
    assert seen[1][1] == 100_000_000_000
    counters = table.remove("s1")["counters"]
    assert counters["jumps"] == 2 and counters["skewed"] >= 1
    assert seen[2][0] == "pre" and seen[3][0] == "post"
    assert -100.5e9 < seen[3][1] <= -100e9                  # back: offset plus the drift
    assert "now" not in vars(clock)
    # Under the threshold: no callback; an unregistered handle never fires again.
    table.install(_skew("s2", ["/timed"], 0.5))
    table.remove("s2")
    handle.unregister()
    table.install(_skew("s3", ["/timed"], -5.0))
    table.remove("s3")
    assert len(seen) == 4


def test_the_rulebook_checks_the_node_kinds() -> None:
    with pytest.raises(ValueError, match="names must be None or a non-empty list"):
        rules.check_params("reject_parameters", {"names": [], "reason": "r"})
    with pytest.raises(ValueError, match="reason must be a str"):
        rules.check_params("reject_parameters", {"names": None, "reason": 3})
    with pytest.raises(ValueError, match="rate must be within"):
        rules.check_params("skew_clock", {"offset_s": 0.0, "rate": 0.0})
    with pytest.raises(ValueError, match="offset_s must be finite"):
        rules.check_params("skew_clock", {"offset_s": float("inf"), "rate": 1.0})
    rules.validate(_skew("b", ["/b"], 1.0), [_skew("a", ["/a"], 1.0)])  # apart: fine
    with pytest.raises(rules.FaultLimitError, match="the clock of /a is already skewed"):
        rules.validate(_skew("b", ["/a", "/b"], 1.0), [_skew("a", ["/a"], 1.0)])


def test_clock_jump_thresholds_are_rcls() -> None:
    from rclpy.clock import JumpThreshold
    from rclpy.duration import Duration

    forward = JumpThreshold(min_forward=Duration(seconds=1), min_backward=None)
    assert clock_jumps.passes(forward, 1_000_000_000)
    assert not clock_jumps.passes(forward, 999_999_999)
    assert not clock_jumps.passes(forward, -5_000_000_000)
    back = JumpThreshold(min_forward=None, min_backward=Duration(seconds=-1))
    assert clock_jumps.passes(back, -1_000_000_000) and not clock_jumps.passes(back, 0)


def test_a_forked_child_drops_the_node_faults_it_inherited(context: Any) -> None:
    registry = Registry()
    table = FaultTable(registry, events=lambda event: None)
    node = _node(context, "forked")
    registry.add_node(node)
    table.install(_reject("r1", "/forked", None))
    table.install(_skew("s1", ["/forked"], 50.0))
    clock = node.get_clock()
    assert "now" in vars(clock) and "set_parameters" in vars(node)
    table.forget_in_forked_child()  # what the fork hook runs in the child
    assert "now" not in vars(clock) and "set_parameters" not in vars(node)
    assert _set(node, mode="x") == [(True, "")]
