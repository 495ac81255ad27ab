"""drop_feedback: chosen feedback messages of an action's goals never reach the client."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent import rules

from ..coordinator import Coordinator
from ..names import validate_action_name
from .action_block import ActionFaultBlock
from .seeded import SeededBlock, rate_and_seed


class DropFeedbackBlock(ActionFaultBlock, SeededBlock):
    """Entered one at a time per action, with a salt of its own (as nested drops)."""


def drop_feedback(action: str, rate: float, seed: int | None = None, *,
                  nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                  coordinator: Coordinator | None = None) -> ActionFaultBlock:
    """Drop the feedback of ``action``'s goals with probability ``rate``, per message.

    At the servers a dropped feedback is not published (``publish_feedback`` returns);
    at client placement (a server without an agent) it never reaches the goal's
    feedback callback. The decision is a pure function of the seed, the action, the
    goal's key (its goal message and sequence number, as ``reject_goals``) and the
    feedback's number within the goal (from 1: at a client the n-th received).

    Counters: ``seen`` (feedback decided), ``dropped``. Arguments and errors as
    ``reject_goals``.
    """
    validate_action_name(action)
    params = rate_and_seed(rate, seed)
    rules.check_params("drop_feedback", params)
    return DropFeedbackBlock("drop_feedback", action, params, coordinator=coordinator,
                             nodes=nodes, pids=pids)
