"""skew_clock and jump_clock: the ROS clock of some nodes runs offset and scaled.

Both are one kind (``skew_clock``): ``jump_clock(nodes, x)`` is ``skew_clock(nodes,
offset_s=x)``, named for what a test means by it. See docs/parameters_and_clocks.md.
"""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules

from ..coordinator import Coordinator
from .arguments import finite_number
from .node_fault_block import NodeFaultBlock, node_list

# The label of every clock fault (not a ROS name: it never collides with a topic's).
CLOCK_LABEL = "clock"


def skew_clock(nodes: str | Iterable[str], offset_s: float = 0.0, rate: float = 1.0, *,
               pids: Iterable[int] | None = None,
               coordinator: Coordinator | None = None) -> NodeFaultBlock:
    """For the block, the ROS clock of ``nodes`` reads ``offset_s`` off and runs at ``rate``.

    In the processes hosting ``nodes``, each node's clock (``node.get_clock()``) reads
    ``origin + offset_s + rate * (real - origin)`` (``origin``: its reading when the fault
    reached it): ``now()``, the stamps the node writes from it, ``Time`` comparisons.
    rcl timers, ``Rate``, the waits of ``Clock.sleep_for``/``sleep_until``,
    ``time.time()``, other nodes' clocks and DDS timestamps are not affected. A
    ``use_sim_time`` node's reading of /clock is skewed the same way.

    The entry's step (``offset_s``) and the exit's return to real time (minus the
    deviation at that moment) each run the node's clock jump callbacks
    (``Clock.create_jump_callback``) whose threshold the step passes, before the block
    enters (exits); the drift of a ``rate`` fires none. Counters: ``skewed``
    (readings), ``jumps`` (callbacks run at entry).

    Args:
        nodes: a fully-qualified node name or a list of them.
        offset_s: seconds added to the clock (negative: behind), within a year.
        rate: how fast the clock runs, within (0, 1000] (1.0: real speed).
        pids: narrow the fault to these processes.
        coordinator: the run (default: the current coordinator).

    Raises TypeError, ValueError before anything is sent; LookupError at entry for a node
    not on the ROS graph (listing those there) or in no agent's process;
    FaultLimitError at entry if a node's clock is already skewed by an open block.
    """
    node_names = node_list("nodes", nodes)
    params = {"offset_s": finite_number("offset_s", offset_s),
              "rate": finite_number("rate", rate)}
    rules.check_params("skew_clock", params)
    return NodeFaultBlock("skew_clock", CLOCK_LABEL, params, node_names,
                          coordinator=coordinator, pids=pids)


def jump_clock(nodes: str | Iterable[str], offset_s: float, *,
               pids: Iterable[int] | None = None,
               coordinator: Coordinator | None = None) -> NodeFaultBlock:
    """The ROS clock of ``nodes`` jumps ``offset_s`` (forward or back) at entry, and back
    to real time at exit: :func:`skew_clock` with ``offset_s`` and ``rate=1``.

    The jump runs the clock's jump callbacks its size passes (``min_forward`` for a jump
    forward, ``min_backward`` back) before the block enters, as rcl does when ROS time
    jumps; the return at exit runs them again with the opposite delta.

    Raises as :func:`skew_clock`; ValueError for ``offset_s == 0`` (no jump).
    """
    offset = finite_number("offset_s", offset_s)
    if offset == 0:
        raise ValueError("offset_s must not be 0: a jump of 0 s is no jump")
    return skew_clock(nodes, offset_s=offset, rate=1.0, pids=pids, coordinator=coordinator)
