"""A publisher's plan with its leading common stages in C (``faultplane_agent._fastpath``).

A publisher's plan (``topic_chain.PublisherPlan``) runs its stages in Python. Where the
extension is built and CPython has the GIL (``faultplane_agent.atomic``), the plan's
leading stages that can say what they decide in typed state (``Stage.fast_forms``: drop,
burst loss and duplicate at a constant rate, ``limit_rate`` at a constant ``hz``, a
single reorder, its held messages included) are decided and counted in C instead, which
then publishes what is left through the Python plan of the stages after them (or the
real publish): the same choices (the same seeded draws, ``native/src/fp_seeded.c``),
counts and removal semantics, at a fraction of the calls. A reorder's chosen message is
kept as the Python stage keeps it (a ``Held`` with a copy, made by the stage's
``snapshot``) in the fault's C ``HeldQueue`` for this publisher, and released from C
behind the ``hold``-th next message. A ``limit_bandwidth`` at a constant rate that is
the plan's last stage is sized and reserved in C (``RESERVE_LINK``); a message that must
wait goes to the stage's Python hold. Anything else (a schedule, a holding stage in
front, a stage without forms) stays on the Python plan.

``PATH`` says which path this process uses ("c" or "python"); the agent's state reports
it. ``FAULTPLANE_FASTPATH=0`` in the environment forces the Python path (the parity
tests compare both).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from types import ModuleType
from typing import TYPE_CHECKING, Any

from .atomic import STRAIGHT_LINE_ATOMIC

if TYPE_CHECKING:
    from .interceptors import Stage
    from .registry import PublisherEntry
    from .topic_chain import InstalledFault, TopicChain

ENV_FASTPATH = "FAULTPLANE_FASTPATH"

# (stage, its faults that apply to the publisher, whether it passes held messages on).
PlannedStages = tuple[tuple["Stage", tuple["InstalledFault", ...], bool], ...]
MakePlan = Callable[["TopicChain", PlannedStages], Any]


def _load() -> tuple[ModuleType | None, str]:
    if os.environ.get(ENV_FASTPATH, "1") == "0":
        return None, f"python ({ENV_FASTPATH}=0)"
    if not STRAIGHT_LINE_ATOMIC:
        return None, "python (no GIL: the C counts rely on it)"
    try:
        from . import _fastpath  # type: ignore[attr-defined]
    except ImportError as error:
        return None, f"python (faultplane_agent._fastpath not built: {error})"
    # A build older than this source (an editable install not rebuilt) lacks what the
    # plan uses: the Python path then, not an AttributeError in every node's import.
    missing = [name for name in REQUIRED_NAMES if not hasattr(_fastpath, name)]
    if missing:
        return None, (f"python (faultplane_agent._fastpath is older than its source, "
                      f"missing {', '.join(missing)}: rebuild with pip install -e .)")
    return _fastpath, "c"


# What this module takes from the extension.
REQUIRED_NAMES = ("Plan", "HeldQueue", "reserve")


_fastpath, DESCRIPTION = _load()
PATH: str = "c" if _fastpath is not None else "python"
"""The per-message path of this process's publisher plans: "c" or "python"
(``DESCRIPTION`` says why)."""


def plan(chain: TopicChain, entry: PublisherEntry, stages: PlannedStages,
         make_plan: MakePlan) -> Any:
    """``entry``'s interceptor for ``stages``: a C plan of their leading stages with a form
    (and ``make_plan``'s for the rest), else ``make_plan(chain, stages)``."""
    if _fastpath is None:
        return make_plan(chain, stages)
    forms: list[tuple[Any, ...]] = []
    taken = 0
    for stage, faults, onward in stages:
        stage_forms = None if onward else stage.fast_forms(faults, entry)
        if stage_forms is None:
            break
        forms.extend(stage_forms)
        taken += 1
    if not taken:
        return make_plan(chain, stages)
    rest = stages[taken:]
    on_rest = make_plan(chain, rest).on_publish if rest else None
    return _fastpath.Plan(chain, forms, on_rest, chain.line, _behind_backlog(chain),
                          stages[:taken])


def _behind_backlog(chain: TopicChain) -> Callable[[PublisherEntry, int, Any, Any], None]:
    """What a C plan without later stages publishes with while ``chain``'s line drains a
    removed delay's backlog: the chain queues the message behind it."""
    def behind(entry: PublisherEntry, seq: int, msg: Any, publish: Any) -> None:
        chain.on_publish(entry, seq, msg, publish, ())
    return behind


# The C plan's type, when there is one (``topic_chain.is_plan_of`` checks by it).
PLAN_TYPES: tuple[type, ...] = (_fastpath.Plan,) if _fastpath is not None else ()

# The C line of a reorder's held messages, when there is one: the reorder stage keeps
# every line in it on both paths, so a plan rebuilt from C to Python (or back) while
# messages are held finds them (None: ``reorder.HeldLine``).
HELD_QUEUE: type | None = _fastpath.HeldQueue if _fastpath is not None else None

# limit_bandwidth's reservation of a link in C, when there is one: (link, waiting,
# busy_s, now, queue) -> the wait (-1: the FIFO is full). The stage reserves through it
# on both paths, so the C plan's reservations and the Python stage's never interleave.
RESERVE_LINK: Callable[[Any, int, float, float, int], float] | None = (
    _fastpath.reserve if _fastpath is not None else None)
