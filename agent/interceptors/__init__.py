"""Fault kinds as plug-ins: one module per kind, each registering its ``Stage``.

A stage is what one fault kind does to the messages of a topic chain
(``faultplane_agent.topic_chain``): the chain runs its stages in ``order`` (drop 10,
limit_rate 15, corrupt 20, limit_bandwidth 25, delay 30: a dropped message is never
mutated or held, a held message is already corrupted), giving each the faults of its
kind that apply to the message. A stage returns the message to pass on, or ``CONSUMED``
when it dropped it, refused it or took it over (a held message is released by the stage
itself, through the ``publish`` / ``deliver`` it was given: for a stage that ``holds``,
that sends the message on through the stages after it).

The chain and the fault table look kinds up here; they never name one. A new kind is a
module in this package that calls :func:`register` at import, plus its import at the
bottom of this file (and its entry in ``faultplane_agent.rules.KINDS``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..topic_chain import InstalledFault, TopicChain

# What a stage returns for a message that goes no further.
CONSUMED: Any = object()

Deliver = Callable[[Any], Any]
Defer = Callable[[Callable[[], None]], None]


class Stage(Protocol):
    """One fault kind's work in a topic chain (one instance serves every chain)."""

    kind: ClassVar[str]
    order: ClassVar[int]
    # True for a kind that holds messages on the chain's line (overflow is counted on it).
    holds: ClassVar[bool]

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> Any:
        """The per-fault state (``InstalledFault.state``); raises to refuse the install."""

    def installed(self, chain: TopicChain, fault: InstalledFault) -> None:
        """``fault`` (which applies in this process) joined ``chain``."""

    def removed(self, chain: TopicChain, fault: InstalledFault,
                remaining: Sequence[InstalledFault]) -> int:
        """``fault`` left ``chain`` (``remaining``: its kind's others); messages released."""

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        """At a publisher: the message to pass on, or ``CONSUMED``."""

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        """At a subscription (``key``: source timestamp, publication sequence number)."""


class BaseStage:
    """Defaults for a stage that keeps no state of its own in the chain."""

    holds: ClassVar[bool] = False

    def installed(self, chain: TopicChain, fault: InstalledFault) -> None:
        return None

    def removed(self, chain: TopicChain, fault: InstalledFault,
                remaining: Sequence[InstalledFault]) -> int:
        return 0


_stages: dict[str, Stage] = {}


def register(stage: Stage) -> Stage:
    """Make ``stage`` the one of its kind (a module calls this once, at import)."""
    if stage.kind in _stages:
        raise ValueError(f"fault kind {stage.kind!r} is registered twice")
    _stages[stage.kind] = stage
    return stage


def stage_for(kind: str) -> Stage:
    """The stage of ``kind`` (ValueError for a kind this agent does not have)."""
    found = _stages.get(kind)
    if found is None:
        raise ValueError(f"unknown fault kind {kind!r}")
    return found


def stages() -> tuple[Stage, ...]:
    """Every registered stage, in chain order."""
    return tuple(sorted(_stages.values(), key=lambda s: s.order))


# The built-in kinds (each registers itself).
from . import corrupt, delay, drop, limit_bandwidth, limit_rate  # noqa: E402

__all__ = ["CONSUMED", "BaseStage", "Stage", "corrupt", "delay", "drop", "limit_bandwidth",
           "limit_rate", "register", "stage_for", "stages"]
