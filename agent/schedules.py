"""Schedules: a fault parameter that changes over the block's life (``ramp``, ``steps``).

A value type shared by both sides, like ``protocol`` and ``rules`` (it imports nothing
of the agent): the coordinator builds and validates a schedule at the call, it travels
in the fault's parameters as a small JSON object, and every agent rebuilds (and so
re-validates) it on install. A stage reads the value in force through one helper,
:class:`ScheduledValue`, so a kind takes a schedule for a parameter with one line.

Time counts from the instant the entry barrier returned, on the wall clock
(``time.time()``, shared by every process of a host; across hosts as synchronised as
their clocks). The coordinator sends that instant after the barrier (a second command,
``protocol.CMD_START_SCHEDULE``) and keeps it in the fault's parameters
(``SCHEDULE_ORIGIN``), so an agent that (re)connects later learns it with the fault.
Until an agent has it, the schedule holds its value at t = 0.
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

# The parameter the coordinator adds once the entry barrier returned: its wall time.
SCHEDULE_ORIGIN = "schedule_origin"
# The most steps one schedule may have (it travels in every install).
MAX_STEPS = 1000


def finite_number(name: str, value: object) -> float:
    """``value`` as a float if it is a finite int or float (not a bool), else an error.

    TypeError for another type, ValueError for NaN or an infinity (both naming it).
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return number


@dataclass(frozen=True)
class Ramp:
    """From ``start`` at t = 0 linearly to ``end`` at ``over_s``, then ``end``."""

    start: float
    end: float
    over_s: float

    def __post_init__(self) -> None:
        for name in ("start", "end", "over_s"):
            object.__setattr__(self, name, finite_number(f"ramp {name}", getattr(self, name)))
        if self.over_s <= 0:
            raise ValueError(f"ramp over_s must be > 0, got {self.over_s!r}")

    def at(self, t_s: float) -> float:
        if t_s >= self.over_s:
            return self.end
        if t_s <= 0:
            return self.start
        return self.start + (self.end - self.start) * (t_s / self.over_s)

    def values(self) -> tuple[float, ...]:
        """The values it takes at its extremes (a range check needs no others)."""
        return (self.start, self.end)

    def to_wire(self) -> dict[str, Any]:
        return {"schedule": "ramp", "start": self.start, "end": self.end,
                "over_s": self.over_s}


@dataclass(frozen=True)
class Steps:
    """``value`` from each ``t_s`` on (before the first step: the first value)."""

    points: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        points = self.points
        if isinstance(points, str | bytes) or not isinstance(points, Iterable):
            raise TypeError(f"steps must be a list of (t_s, value) pairs, got "
                            f"{type(points).__name__}")
        checked: list[tuple[float, float]] = []
        for point in points:
            if isinstance(point, str | bytes) or not isinstance(point, Iterable):
                raise TypeError(f"each step must be a (t_s, value) pair, got {point!r}")
            pair = tuple(point)
            if len(pair) != 2:
                raise TypeError(f"each step must be a (t_s, value) pair, got {point!r}")
            t_s, value = finite_number("step t_s", pair[0]), finite_number("step value", pair[1])
            if t_s < 0:
                raise ValueError(f"step times must be >= 0, got {pair[0]!r}")
            if checked and t_s <= checked[-1][0]:
                raise ValueError(f"step times must increase: {pair[0]!r} follows "
                                 f"{checked[-1][0]!r}")
            checked.append((t_s, value))
        if not checked:
            raise ValueError("steps is empty: give at least one (t_s, value)")
        if len(checked) > MAX_STEPS:
            raise ValueError(f"{len(checked)} steps: at most {MAX_STEPS}")
        object.__setattr__(self, "points", tuple(checked))
        object.__setattr__(self, "_times", [t for t, _ in checked])

    def at(self, t_s: float) -> float:
        index = bisect.bisect_right(self._times, t_s) - 1  # type: ignore[attr-defined]
        return self.points[max(index, 0)][1]

    def values(self) -> tuple[float, ...]:
        return tuple(v for _, v in self.points)

    def to_wire(self) -> dict[str, Any]:
        return {"schedule": "steps", "points": [list(p) for p in self.points]}


Schedule = Ramp | Steps


def ramp(start: float, end: float, over_s: float) -> Ramp:
    """A parameter going linearly from ``start`` to ``end`` over ``over_s`` seconds."""
    return Ramp(start, end, over_s)


def steps(points: Iterable[tuple[float, float]]) -> Steps:
    """A parameter that takes ``value`` from each ``t_s`` on: ``[(0, 0.1), (2, 0.5)]``."""
    return Steps(points)  # type: ignore[arg-type]


def from_wire(data: Mapping[str, Any]) -> Schedule:
    """The schedule a parameter's JSON describes (ValueError/TypeError if malformed)."""
    kind = data.get("schedule")
    if kind == "ramp":
        return Ramp(data.get("start"), data.get("end"), data.get("over_s"))  # type: ignore[arg-type]
    if kind == "steps":
        return Steps(data.get("points"))  # type: ignore[arg-type]
    raise ValueError(f"unknown schedule {kind!r}: ramp or steps")


def is_schedule(value: object) -> bool:
    """Whether a parameter's value (as on the wire) is a schedule."""
    return isinstance(value, Mapping)


def values_of(name: str, value: object) -> tuple[float, ...]:
    """Every value a parameter can take: a number's, or its schedule's extremes.

    ValueError (NaN, infinite, malformed schedule) or TypeError (not a number), naming it.
    """
    if isinstance(value, Mapping):
        try:
            return from_wire(value).values()
        except (TypeError, ValueError) as exc:
            raise type(exc)(f"{name}: {exc}") from None
    return (finite_number(name, value),)


def value_at(value: object, origin: float | None, now: float) -> float:
    """A parameter's value in force at wall time ``now`` (t = 0 until ``origin`` is known)."""
    if not isinstance(value, Mapping):
        return float(value)  # type: ignore[arg-type]
    t_s = 0.0 if origin is None else now - float(origin)
    return from_wire(value).at(t_s)


class ScheduledValue:
    """One parameter of one installed fault, as a stage reads it on every message.

    A constant costs an attribute read; a schedule reads the fault's origin (set in its
    parameters when the coordinator's start arrives) and the wall clock.
    """

    __slots__ = ("_params", "_schedule", "constant")

    def __init__(self, params: Mapping[str, Any], name: str,
                 default: float | None = None) -> None:
        raw = params.get(name, default)
        self._params = params
        self._schedule: Schedule | None = from_wire(raw) if isinstance(raw, Mapping) else None
        self.constant: float | None = None if self._schedule is not None else float(raw)  # type: ignore[arg-type]

    @property
    def scheduled(self) -> bool:
        return self._schedule is not None

    def now(self) -> float:
        """The value in force now."""
        schedule = self._schedule
        if schedule is None:
            return self.constant  # type: ignore[return-value]
        origin = self._params.get(SCHEDULE_ORIGIN)
        return schedule.at(0.0 if origin is None else time.time() - float(origin))
