"""reaction and recovery: how long the graph took to react to a fault, and to recover.

::

    with drop_messages("/scan", 1.0) as lost:
        reaction(cmd, stopped, to=lost, within=0.5)     # seconds from the entry barrier
    recovery(cmd, moving, after=lost, within=2.0)       # seconds from the exit

Both wait on a :class:`~faultplane.topic_watch.TopicWatch` for the first message that
satisfies the predicate and arrived at or after the block's ``entered_at`` (resp.
``left_at``), at most ``within`` seconds after it; both put a typed event
(``reaction`` / ``recovery``, :mod:`faultplane.events`) on the run's bus, so an open
``mcap_capture`` records the verdict on its timeline, passed or not; both raise an
AssertionError saying what was seen instead when no such message came in time.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

from .events import Measured, ReactionMeasured, RecoveryMeasured
from .topic_watch import Predicate, Sample, TopicWatch, describe_predicate


class FaultTimes(Protocol):
    """What reaction/recovery read of a fault handle (every handle of faultplane has it)."""

    @property
    def fault_id(self) -> str: ...

    @property
    def kind(self) -> str: ...

    @property
    def entered_at(self) -> float | None: ...

    @property
    def left_at(self) -> float | None: ...


def _shown(sample: Sample, origin: float) -> str:
    text = repr(sample.message)
    text = text if len(text) <= 300 else text[:297] + "..."
    return f"at +{sample.time - origin:.3f} s: {text}"


def _check(watch: object, predicate: object, handle: object, within: object,
           describe: object, requirement: object) -> float:
    if not isinstance(watch, TopicWatch):
        raise TypeError(f"watch must be a TopicWatch (faultplane.watch(topic)), got "
                        f"{type(watch).__name__}")
    if not callable(predicate):
        raise TypeError(f"predicate must be callable (message -> bool), got "
                        f"{type(predicate).__name__}")
    for name in ("entered_at", "left_at", "fault_id", "kind"):
        if not hasattr(handle, name):
            raise TypeError(f"expected the handle a fault block binds (with ... as handle), "
                            f"got {type(handle).__name__}")
    if isinstance(within, bool) or not isinstance(within, int | float) or \
            not math.isfinite(within) or within < 0:
        raise ValueError(f"within must be a finite number of seconds >= 0, got {within!r}")
    for name, value in (("describe", describe), ("requirement", requirement)):
        if value is not None and not isinstance(value, str):
            raise TypeError(f"{name} must be a str or None, got {type(value).__name__}")
    return float(within)


def _measure(event: type[Measured], watch: TopicWatch, predicate: Predicate,
             handle: FaultTimes, origin: float, within: float, describe: str | None,
             requirement: str | None, since: str) -> float:
    name = describe if describe is not None else describe_predicate(predicate)
    deadline = origin + within
    sample: Sample | None
    try:
        sample = watch.first(predicate, after=origin, timeout=max(0.0, deadline - time.time()))
    except TimeoutError:
        sample = None
    seconds = sample.time - origin if sample is not None else None
    ok = seconds is not None and seconds <= within
    if ok:
        assert sample is not None
        detail = f"first {_shown(sample, origin)}"
    else:
        detail = watch.describe_miss(predicate, origin, within)
        if sample is not None:
            detail = f"the first came too late, {_shown(sample, origin)}\n{detail}"
    watch.coordinator.events.emit(event(
        fault_id=handle.fault_id, kind=handle.kind, topic=watch.topic, predicate=name,
        seconds=seconds, within=within, ok=ok, requirement=requirement, detail=detail))
    if not ok:
        raise AssertionError(f"{event.NAME} of {watch.topic} to {handle.kind} "
                             f"{handle.fault_id}: no message satisfying {name} within "
                             f"{within:g} s of the block's {since}\n{detail}")
    assert seconds is not None
    return seconds


def _judge(event: type[Measured], watch: TopicWatch, predicate: Predicate, handle: object,
           within: object, describe: object, requirement: object) -> float:
    """Check the arguments, find the block's instant ``event`` counts from, measure."""
    bound = _check(watch, predicate, handle, within, describe, requirement)
    times: FaultTimes = handle  # type: ignore[assignment]  # _check: it has the fields
    entry = event is ReactionMeasured
    origin = times.entered_at if entry else times.left_at
    if origin is None:
        raise ValueError(f"{times.kind} {times.fault_id}: " + (
            "the block was not entered (no entry barrier to count from)" if entry else
            "the block has not exited yet (call recovery after the with block)"))
    return _measure(event, watch, predicate, times, origin, bound,
                    describe, requirement, "entry" if entry else "exit")  # type: ignore[arg-type]


def reaction(watch: TopicWatch, predicate: Predicate, *, to: FaultTimes, within: float,
             describe: str | None = None, requirement: str | None = None) -> float:
    """Seconds from the entry barrier of the fault block ``to`` (its ``entered_at``) to
    the arrival at ``watch`` of the first message that satisfies ``predicate``.

    Waits until ``entered_at + within`` at most (call it inside the block, or after).
    Records a ``reaction`` event on the run's timeline (``describe``: the predicate's
    name there, default its ``__name__``; ``requirement``: the requirement ID it
    confirms). Raises AssertionError, saying what was seen instead (the last messages,
    their count, the longest gap, a predicate's exception), if none came in time.
    """
    return _judge(ReactionMeasured, watch, predicate, to, within, describe, requirement)


def recovery(watch: TopicWatch, predicate: Predicate, *, after: FaultTimes, within: float,
             describe: str | None = None, requirement: str | None = None) -> float:
    """Seconds from the exit of the fault block ``after`` (its ``left_at``) to the
    arrival at ``watch`` of the first message that satisfies ``predicate``; call it after
    the block. The rest as :func:`reaction` (a ``recovery`` event)."""
    return _judge(RecoveryMeasured, watch, predicate, after, within, describe, requirement)
