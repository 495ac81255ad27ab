"""Fault kinds as plug-ins: one module per kind, each registering its ``Stage``.

A stage is what one fault kind does to the messages of a topic chain
(``faultplane_agent.topic_chain``): the chain runs its stages in ``order`` (drop 10,
limit_rate 15, corrupt 20, corrupt_fields 21, duplicate 23, limit_bandwidth 25, reorder
26, delay 30: a dropped message is never mutated, duplicated or held; both copies of a
duplicate carry the same corruption and are reordered and delayed as two messages),
giving each the faults of its kind that apply to the message. A stage returns the
message to pass on, ``Several`` messages to pass on in order (a duplicate, a held
message released after the current one), or ``CONSUMED`` when it dropped it, refused
it or took it over (a held message is released by the stage itself, through
``TopicChain.pass_on`` / ``pass_on_received``, or the ``publish`` / ``deliver`` it was
given: for a stage that ``holds``, that sends the message on through the stages after
it).

The chain and the fault table look kinds up here; they never name one. A new kind is a
module in this package that calls :func:`register` at import, plus its import at the
bottom of this file (and its entry in ``faultplane_agent.rules.KINDS``).

A kind on services is a ``ServiceStage`` (``endpoint = "service"``, usually on
``BaseServiceStage``): it sees a service chain's requests and responses
(``faultplane_agent.service_chain``) instead of a topic's messages. A kind on actions is
an ``ActionStage`` (``endpoint = "action"``, usually on ``BaseActionStage``): it sees an
action chain's goals, their acceptance, feedback and results
(``faultplane_agent.action_chain``).

A kind on nodes is a ``NodeStage`` (``endpoint = "node"``, on ``BaseNodeStage``): a node
chain (``faultplane_agent.node_chain``) tells it, per node object, which of its faults
apply to that node now (none: undo what it did to the node).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, cast

if TYPE_CHECKING:
    from ..action_chain import ActionChain
    from ..node_chain import NodeChain
    from ..protocol import FaultSpec
    from ..registry import ActionEntry, PublisherEntry, ServiceEntry, SubscriptionEntry
    from ..service_chain import ServiceChain
    from ..topic_chain import InstalledFault, TopicChain

# A stage's per-publisher decision as the C plan holds it (``Stage.fast_form``):
# ("drop" | "duplicate", fault, base, threshold[, enter, stay]) or
# ("limit_rate", fault, due times, stream, period, forgiven), ("reorder", fault, base,
# threshold, reorderer); see native/fastpath/fastpath.c.
FastForm = tuple[Any, ...]

# What a stage returns for a message that goes no further.
CONSUMED: Any = object()

Deliver = Callable[[Any], Any]


class Defer(Protocol):
    """Runs a callable in a subscription's executor thread (one per wrapped subscription).

    ``entry`` is that subscription: a stage keeps per-subscription state under it.
    """

    entry: SubscriptionEntry

    def __call__(self, fn: Callable[[], None]) -> None: ...

    @property
    def pending(self) -> bool:
        """Whether callables deferred earlier have not all run yet: a message taken now
        goes behind them (a released message is never overtaken by a newer one)."""
        ...


class Several:
    """What a stage returns to pass on more than one message, in this order.

    Each item is a message and, at a subscription, the delivery of its own
    ``MessageInfo`` (None: the current message's), for a held message released later.
    """

    __slots__ = ("items",)

    def __init__(self, items: list[tuple[Any, Deliver | None]]) -> None:
        self.items = items


# A service request or response's key: the client's identity and its request number.
RequestKey = tuple[str, int]
Send = Callable[[Any], None]
# An accepted goal's abort: ``abort(go)`` ends it ABORTED in its executor's thread if it
# is still active and ``go()`` (called there, just before) says so.
Abort = Callable[[Callable[[], bool]], None]


class StageLifecycle(Protocol):
    """What every kind's stage has, on topics or services (the fault table's view)."""

    kind: ClassVar[str]
    order: ClassVar[int]
    # True for a kind that holds messages on the chain's line (overflow is counted on it).
    holds: ClassVar[bool]
    # "topic" (a ``Stage``) or "service" (a ``ServiceStage``).
    endpoint: ClassVar[str]

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> Any:
        """The per-fault state (``InstalledFault.state``); raises to refuse the install."""

    def installed(self, chain: TopicChain, fault: InstalledFault) -> None:
        """``fault`` (which applies in this process) joined ``chain``."""

    def removed(self, chain: TopicChain, fault: InstalledFault,
                remaining: Sequence[InstalledFault]) -> int:
        """``fault`` left ``chain`` (``remaining``: its kind's others); messages released."""


class ServiceStage(StageLifecycle, Protocol):
    """One fault kind's work in a service chain: on requests, then on their responses."""

    def on_request(self, chain: ServiceChain, faults: Sequence[InstalledFault],
                   entry: ServiceEntry, key: RequestKey, request: Any) -> Any:
        """Before the server's callback (or the client's send): the request, or ``CONSUMED``."""

    def on_response(self, chain: ServiceChain, faults: Sequence[InstalledFault],
                    entry: ServiceEntry, key: RequestKey, response: Any, send: Send) -> Any:
        """Before it is sent (or reaches the client's future): the response, or ``CONSUMED``
        (dropped, or taken over: the stage calls ``send`` itself later)."""


class ActionStage(StageLifecycle, Protocol):
    """One fault kind's work in an action chain: goals, acceptance, feedback, results."""

    def on_goal(self, chain: ActionChain, faults: Sequence[InstalledFault],
                entry: ActionEntry, key: RequestKey, goal: Any) -> Any:
        """Before the goal callback (or the client's send): the goal, or ``CONSUMED`` (the
        client sees it rejected)."""

    def on_accepted(self, chain: ActionChain, faults: Sequence[InstalledFault],
                    entry: ActionEntry, key: RequestKey, abort: Abort) -> None:
        """The goal was accepted (its response sent, or received): ``abort`` can end it."""

    def on_feedback(self, chain: ActionChain, faults: Sequence[InstalledFault],
                    entry: ActionEntry, key: RequestKey, feedback: Any) -> Any:
        """Before it is published (or reaches the feedback callback): the feedback, or
        ``CONSUMED``. ``key``: the goal's key's text and the feedback's number in it."""

    def on_result(self, chain: ActionChain, faults: Sequence[InstalledFault],
                  entry: ActionEntry, result: Any, send: Send) -> Any:
        """Before it is sent (or completes the client's result future): the result, or
        ``CONSUMED`` (taken over: the stage calls ``send`` itself later)."""
class NodeStage(StageLifecycle, Protocol):
    """One fault kind's work on node objects (parameters, clocks)."""

    def on_node(self, chain: NodeChain, faults: Sequence[InstalledFault], name: str,
                node: Any) -> None:
        """``faults`` (of the kind, applied here) now apply to node ``name`` (``node``: its
        object, None once destroyed); empty: restore the node as it was."""


class Stage(StageLifecycle, Protocol):
    """One fault kind's work in a topic chain (one instance serves every chain)."""

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        """At a publisher: the message to pass on, or ``CONSUMED``."""

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        """At a subscription (``key``: source timestamp, publication sequence number)."""

    def fast_forms(self, faults: Sequence[InstalledFault],
                   entry: PublisherEntry) -> list[FastForm] | None:
        """What ``faults`` (the stage's at ``entry``) decide at its publishes, one form
        each, as the C plan's typed state (``faultplane_agent.fast_plan``), or None: the
        stage runs in Python."""


class BaseStage:
    """Defaults for a stage that keeps no state of its own in the chain."""

    holds: ClassVar[bool] = False
    endpoint: ClassVar[str] = "topic"

    def installed(self, chain: TopicChain, fault: InstalledFault) -> None:
        return None

    def removed(self, chain: TopicChain, fault: InstalledFault,
                remaining: Sequence[InstalledFault]) -> int:
        return 0

    def fast_forms(self, faults: Sequence[InstalledFault],
                   entry: PublisherEntry) -> list[FastForm] | None:
        return None


def fast_forms_of(kind: str, faults: Sequence[InstalledFault], identity: Any,
                  ) -> list[FastForm] | None:
    """``(kind, fault, *fault.state.fast_form(identity))`` for each of ``faults``, or None
    if one of their states has no form (a schedule)."""
    forms = []
    for fault in faults:
        state_form = fault.state.fast_form(identity)
        if state_form is None:
            return None
        forms.append((kind, fault, *state_form))
    return forms


class BaseServiceStage(BaseStage):
    """Defaults for a service stage: requests and responses pass through."""

    endpoint: ClassVar[str] = "service"

    def on_request(self, chain: ServiceChain, faults: Sequence[InstalledFault],
                   entry: ServiceEntry, key: RequestKey, request: Any) -> Any:
        return request

    def on_response(self, chain: ServiceChain, faults: Sequence[InstalledFault],
                    entry: ServiceEntry, key: RequestKey, response: Any, send: Send) -> Any:
        return response


class BaseActionStage(BaseStage):
    """Defaults for an action stage: everything passes through."""

    endpoint: ClassVar[str] = "action"

    def on_goal(self, chain: ActionChain, faults: Sequence[InstalledFault],
                entry: ActionEntry, key: RequestKey, goal: Any) -> Any:
        return goal

    def on_accepted(self, chain: ActionChain, faults: Sequence[InstalledFault],
                    entry: ActionEntry, key: RequestKey, abort: Abort) -> None:
        return None

    def on_feedback(self, chain: ActionChain, faults: Sequence[InstalledFault],
                    entry: ActionEntry, key: RequestKey, feedback: Any) -> Any:
        return feedback

    def on_result(self, chain: ActionChain, faults: Sequence[InstalledFault],
                  entry: ActionEntry, result: Any, send: Send) -> Any:
        return result


class BaseNodeStage(BaseStage):
    """Defaults for a node stage."""

    endpoint: ClassVar[str] = "node"


_stages: dict[str, StageLifecycle] = {}
# Per endpoint, its stages in chain order: sorted once, not on every chain rebuild (an
# install's and a removal's), and again after a registration.
_ordered: dict[str, tuple[StageLifecycle, ...]] = {}


def register(stage: StageLifecycle) -> StageLifecycle:
    """Make ``stage`` the one of its kind (a module calls this once, at import)."""
    if stage.kind in _stages:
        raise ValueError(f"fault kind {stage.kind!r} is registered twice")
    _stages[stage.kind] = stage
    _ordered.clear()
    return stage


def stage_for(kind: str) -> StageLifecycle:
    """The stage of ``kind`` (ValueError for a kind this agent does not have)."""
    found = _stages.get(kind)
    if found is None:
        raise ValueError(f"unknown fault kind {kind!r}")
    return found


def _of_endpoint(endpoint: str) -> tuple[StageLifecycle, ...]:
    found = _ordered.get(endpoint)
    if found is None:
        found = _ordered[endpoint] = tuple(sorted(
            (s for s in _stages.values() if s.endpoint == endpoint), key=lambda s: s.order))
    return found


def stages() -> tuple[Stage, ...]:
    """Every registered topic stage, in chain order."""
    return cast("tuple[Stage, ...]", _of_endpoint("topic"))


def service_stages() -> tuple[ServiceStage, ...]:
    """Every registered service stage, in chain order."""
    return cast("tuple[ServiceStage, ...]", _of_endpoint("service"))


def action_stages() -> tuple[ActionStage, ...]:
    """Every registered action stage, in chain order."""
    return cast("tuple[ActionStage, ...]", _of_endpoint("action"))


def node_stages() -> tuple[NodeStage, ...]:
    """Every registered node stage, in order."""
    return cast("tuple[NodeStage, ...]", _of_endpoint("node"))


# The built-in kinds (each registers itself).
from . import (  # noqa: E402
    abort_goals,
    corrupt,
    corrupt_fields,
    corrupt_responses,
    delay,
    delay_responses,
    delay_results,
    drop,
    drop_feedback,
    drop_requests,
    duplicate,
    limit_bandwidth,
    limit_rate,
    partition,
    reject_goals,
    reject_parameters,
    reorder,
    skew_clock,
)

__all__ = [
    "CONSUMED",
    "Abort",
    "ActionStage",
    "BaseActionStage",
    "BaseNodeStage",
    "BaseServiceStage",
    "BaseStage",
    "Defer",
    "NodeStage",
    "ServiceStage",
    "Several",
    "Stage",
    "StageLifecycle",
    "abort_goals",
    "action_stages",
    "corrupt",
    "corrupt_fields",
    "corrupt_responses",
    "delay",
    "delay_responses",
    "delay_results",
    "drop",
    "drop_feedback",
    "drop_requests",
    "duplicate",
    "limit_bandwidth",
    "limit_rate",
    "node_stages",
    "partition",
    "register",
    "reject_goals",
    "reject_parameters",
    "reorder",
    "service_stages",
    "skew_clock",
    "stage_for",
    "stages",
]
