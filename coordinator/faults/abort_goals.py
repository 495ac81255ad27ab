"""abort_goals: every goal accepted during the block ends ABORTED ``after_ms`` later."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules

from ..coordinator import Coordinator
from ..names import validate_action_name
from .action_block import ActionFaultBlock
from .arguments import finite_number


def abort_goals(action: str, after_ms: float, *,
                nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                coordinator: Coordinator | None = None) -> ActionFaultBlock:
    """End every goal of ``action`` accepted during the block ABORTED, ``after_ms`` ms
    after its acceptance (unless it ended before): the client's result is
    ``STATUS_ABORTED`` with an empty result, and its goal handle's status says ABORTED.

    At the servers (every server has an agent) the goal is aborted on the server: its
    state becomes ABORTED (the status topic says so) and its result requests are
    answered ABORTED. The server's execute callback is not interrupted: it runs on with
    ``goal_handle.is_active`` False (a callback that polls it can return early), and its
    own ``succeed()``/``abort()`` at the end raises rclpy's invalid-transition error
    (logged by rclpy); what it returns is discarded. At client placement (a server
    without an agent) only the client sees the goal aborted; the server runs it to its
    end, and what it sends for the goal afterwards is dropped or rewritten ABORTED.

    A goal whose timer is still pending when the block exits is not aborted.

    Args:
        action: fully-qualified action name, e.g. ``/dock``.
        after_ms: 0 to 60000: how long after acceptance the goal ends.
        nodes / pids: narrow the fault to servers (or clients) of these nodes or processes.
        coordinator: the run (default: the current coordinator).

    Counters: ``seen`` (goals accepted), ``aborted`` (goals it ended).

    Raises TypeError, ValueError (after_ms out of range, bad name; an unknown action:
    LookupError; a topic's or service's name), FaultLimitError (more than 4 blocks on the
    action) at entry, with nothing installed.
    """
    validate_action_name(action)
    params = {"after_ms": finite_number("after_ms", after_ms)}
    rules.check_params("abort_goals", params)
    return ActionFaultBlock("abort_goals", action, params, coordinator=coordinator,
                            nodes=nodes, pids=pids)
