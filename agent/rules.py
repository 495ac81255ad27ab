"""The rulebook both sides apply to a fault: limits, counter names, errors, validation.

Imported by the coordinator (at the call, so bad input fails before anything is sent)
and by every agent (on install, so a command that got past a coordinator, or was
forged, is refused the same way). Like ``protocol``, it imports nothing of the agent:
the coordinator imports only these two modules from ``faultplane_agent``.

Each fault kind has one ``KindRules`` entry in ``KINDS``: how many may be open on one
topic, and the check of its parameters.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from .protocol import FaultSpec
from .schedules import finite_number, values_of

# What every agent counts per fault (the ack of a removal carries them).
COUNTER_NAMES = ("seen", "dropped", "mutated", "delayed", "overflowed", "errors", "drained",
                 "duplicated", "reordered",
                 # reject_goals / reject_parameters: goals or parameters refused;
                 # abort_goals: goals ended; reject_parameters: parameters let through;
                 # skew_clock: clock readings transformed, jump callbacks fired.
                 "rejected", "aborted", "passed", "skewed", "jumps",
                 # partition: messages cut between its sides.
                 "cut")

# delay_messages: the most a topic may be held (nested delays add), and its exit's drain.
MAX_TOTAL_DELAY_MS = 60_000
# A delay's exit releases what is still held paced, over at most this long (the default
# of ``delay_messages(max_drain_ms=)``); the upper limit keeps it under the exit barrier.
DEFAULT_MAX_DRAIN_MS = 2_000
MAX_DRAIN_LIMIT_MS = 5_000
# How much longer than its max_drain_ms a delay's removal waits for the drain to end.
DRAIN_SLACK_S = 1.0

# corrupt_topic(on_error=): a failing mutator's message is not published (the node goes
# on), or the exception propagates in the node's publish()/callback.
ON_ERROR_DROP = "drop"
ON_ERROR_RAISE_IN_NODE = "raise_in_node"
ON_ERROR_CHOICES = (ON_ERROR_DROP, ON_ERROR_RAISE_IN_NODE)

# limit_rate(hz=) and limit_bandwidth(bytes_per_s=, queue=): the bounds of each value
# (a schedule's too). The queue is held on a delay line, whose capacity bounds it.
MAX_RATE_HZ = 100_000.0
MAX_BYTES_PER_S = 10e9
DEFAULT_BANDWIDTH_QUEUE = 64
MAX_BANDWIDTH_QUEUE = 1024


class FaultLimitError(ValueError):
    """More concurrent faults on one topic than the documented limits allow."""


class MutatorError(TypeError):
    """The mutator returned something that is not a message of the topic's type."""


def _number(params: Mapping[str, Any], name: str, default: float | None = None) -> float:
    """A finite number parameter (a ValueError naming it otherwise: an agent refuses)."""
    try:
        return finite_number(name, params.get(name, default))
    except TypeError as exc:
        raise ValueError(str(exc)) from None


def _scheduled(params: Mapping[str, Any], name: str,
               default: float | None = None) -> tuple[float, ...]:
    """Every value a number-or-schedule parameter takes (ValueError naming it otherwise)."""
    try:
        return values_of(name, params.get(name, default))
    except TypeError as exc:  # the agent's refusals are ValueErrors
        raise ValueError(str(exc)) from None


def _check_within(params: Mapping[str, Any], name: str, low: float, high: float, *,
                  low_open: bool = False, shown: str = "") -> tuple[float, ...]:
    """The values of ``name`` (number or schedule), each within its bounds (``shown``)."""
    values = _scheduled(params, name)
    for value in values:
        if value > high or value < low or (low_open and value == low):
            bound = shown or (f"({low:g}, {high:g}]" if low_open else f"[{low:g}, {high:g}]")
            raise ValueError(f"{name} must be within {bound}, got {value!r}")
    return values


# drop_messages(burst=): the burst ratio's bounds (a longer one would look back further
# than a few blocks of draws to find a message's state).
MAX_BURST = 1000.0
# reorder_messages(hold=): how many messages a held one waits behind, at most.
MAX_HOLD = 1000


def _check_seeded(params: Mapping[str, Any]) -> None:
    """A seeded choice's ``rate`` (a number or a schedule) in [0, 1] and its ``seed``
    (drop, duplicate, reorder, drop_requests)."""
    _check_within(params, "rate", 0.0, 1.0, shown="[0.0, 1.0]")
    seed = params.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {seed!r}")


def _check_drop(params: Mapping[str, Any]) -> None:
    _check_seeded(params)
    burst = _number(params, "burst", 1.0)
    if not 1.0 <= burst <= MAX_BURST:
        raise ValueError(f"burst must be within [1.0, {MAX_BURST:g}] (1.0: independent "
                         f"loss), got {params.get('burst')!r}")
    if burst != 1.0 and isinstance(params.get("rate"), Mapping):
        # The Gilbert chain's transition odds follow from one long-run rate.
        raise ValueError("burst needs a constant rate: a scheduled rate is independent "
                         "loss only (burst=1.0)")


def _check_reorder(params: Mapping[str, Any]) -> None:
    _check_seeded(params)
    hold = params.get("hold")
    if isinstance(hold, bool) or not isinstance(hold, int):
        raise ValueError(f"hold must be an int, got {hold!r}")
    if not 1 <= hold <= MAX_HOLD:
        raise ValueError(f"hold must be within [1, {MAX_HOLD}], got {hold!r}")


def _check_corrupt(params: Mapping[str, Any]) -> None:
    on_error = params.get("on_error", ON_ERROR_DROP)
    if on_error not in ON_ERROR_CHOICES:
        raise ValueError(f"on_error must be one of {', '.join(map(repr, ON_ERROR_CHOICES))}, "
                         f"got {on_error!r}")


def _check_corrupt_fields(params: Mapping[str, Any]) -> None:
    from .field_edits import check_wire  # pure: no rclpy

    _check_corrupt(params)
    check_wire(params.get("fields"))
    seed = params.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {seed!r}")


def _check_delay(params: Mapping[str, Any]) -> None:
    ms_values = _scheduled(params, "ms")
    jitter = _number(params, "jitter_ms", 0)
    drain = _number(params, "max_drain_ms", DEFAULT_MAX_DRAIN_MS)
    if min(ms_values) < 0:
        raise ValueError(f"ms must be >= 0, got {min(ms_values)!r}")
    ms = min(ms_values)
    if jitter < 0:
        raise ValueError(f"jitter_ms must be >= 0, got {params.get('jitter_ms')!r}")
    if jitter > 2 * ms:
        raise ValueError(f"jitter_ms must be at most 2 * ms ({2 * ms:g}), got "
                         f"{params.get('jitter_ms')!r}: the hold ms ± jitter_ms/2 would go "
                         f"below 0")
    if held_ms(params) > MAX_TOTAL_DELAY_MS:
        raise ValueError(f"delay of {held_ms(params):.0f} ms exceeds the maximum of "
                         f"{MAX_TOTAL_DELAY_MS} ms")
    if not 0 <= drain <= MAX_DRAIN_LIMIT_MS:
        raise ValueError(f"max_drain_ms must be within [0, {MAX_DRAIN_LIMIT_MS}], got "
                         f"{params.get('max_drain_ms')!r}")


def _check_limit_rate(params: Mapping[str, Any]) -> None:
    _check_within(params, "hz", 0.0, MAX_RATE_HZ, low_open=True)


def _check_limit_bandwidth(params: Mapping[str, Any]) -> None:
    _check_within(params, "bytes_per_s", 0.0, MAX_BYTES_PER_S, low_open=True)
    queue = params.get("queue", DEFAULT_BANDWIDTH_QUEUE)
    if isinstance(queue, bool) or not isinstance(queue, int):
        raise ValueError(f"queue must be an int, got {queue!r}")
    if not 0 <= queue <= MAX_BANDWIDTH_QUEUE:
        raise ValueError(f"queue must be within [0, {MAX_BANDWIDTH_QUEUE}], got {queue!r}")


def _check_abort(params: Mapping[str, Any]) -> None:
    after = _number(params, "after_ms")
    if not 0 <= after <= MAX_TOTAL_DELAY_MS:
        raise ValueError(f"after_ms must be within [0, {MAX_TOTAL_DELAY_MS}], got "
                         f"{params.get('after_ms')!r}")


def _check_delays_on_topic(spec: FaultSpec, delays: list[FaultSpec]) -> None:
    total = sum(held_ms(s.params) for s in delays) + held_ms(spec.params)
    if total > MAX_TOTAL_DELAY_MS:
        raise ValueError(f"total delay on {spec.topic} would be {total:.0f} ms "
                         f"(nested delays add): at most {MAX_TOTAL_DELAY_MS} ms")


# reject_parameters(reason=): the longest reason (it travels in every refused result).
MAX_REASON_CHARS = 1000
# skew_clock: the largest offset (a year either way) and the rate's bounds.
MAX_CLOCK_OFFSET_S = 365 * 86400.0
MAX_CLOCK_RATE = 1000.0


def _check_reject_parameters(params: Mapping[str, Any]) -> None:
    names = params.get("names")
    if names is not None and (not isinstance(names, list) or not names
                              or not all(isinstance(n, str) and n for n in names)):
        raise ValueError(f"names must be None or a non-empty list of parameter names, "
                         f"got {names!r}")
    reason = params.get("reason")
    if not isinstance(reason, str) or len(reason) > MAX_REASON_CHARS:
        raise ValueError(f"reason must be a str of at most {MAX_REASON_CHARS} characters, "
                         f"got {reason!r:.80}")


def _check_skew_clock(params: Mapping[str, Any]) -> None:
    offset = _number(params, "offset_s", 0.0)
    rate = _number(params, "rate", 1.0)
    if abs(offset) > MAX_CLOCK_OFFSET_S:
        raise ValueError(f"offset_s must be within [-{MAX_CLOCK_OFFSET_S:g}, "
                         f"{MAX_CLOCK_OFFSET_S:g}], got {params.get('offset_s')!r}")
    if not 0.0 < rate <= MAX_CLOCK_RATE:
        raise ValueError(f"rate must be within (0, {MAX_CLOCK_RATE:g}], got "
                         f"{params.get('rate')!r}")


def _check_clocks_apart(spec: FaultSpec, open_skews: list[FaultSpec]) -> None:
    """A node's clock has one skew at a time (two would not say which runs on top)."""
    for other in open_skews:
        shared = sorted(set(spec.target_nodes) & set(other.target_nodes))
        if shared:
            raise FaultLimitError(f"the clock of {', '.join(shared)} is already skewed by an "
                                  f"open skew_clock/jump_clock block: one at a time per node")


# partition(direction=): which way its edges are cut.
PARTITION_DIRECTIONS = ("both", "a_to_b", "b_to_a")
# partition: the most nodes on one side (the shim's line carries each side's names).
MAX_PARTITION_SIDE = 32


def _check_partition_side(params: Mapping[str, Any], name: str) -> list[str]:
    side = params.get(name)
    if not isinstance(side, list) or not side or not all(
            isinstance(n, str) and n.startswith("/") for n in side):
        raise ValueError(f"{name} must be a non-empty list of fully-qualified node names, "
                         f"got {side!r:.120}")
    if len(side) > MAX_PARTITION_SIDE:
        raise ValueError(f"{name} names {len(side)} nodes: at most {MAX_PARTITION_SIDE}")
    return side


def _check_partition(params: Mapping[str, Any]) -> None:
    side_a = _check_partition_side(params, "side_a")
    side_b = _check_partition_side(params, "side_b")
    both = sorted(set(side_a) & set(side_b))
    if both:
        raise ValueError(f"{', '.join(both)} on both sides of the partition: a node is on "
                         f"one side")
    direction = params.get("direction")
    if direction not in PARTITION_DIRECTIONS:
        raise ValueError(f"direction must be one of "
                         f"{', '.join(map(repr, PARTITION_DIRECTIONS))}, got {direction!r}")


def partition_receivers(params: Mapping[str, Any]) -> list[str]:
    """The nodes whose subscriptions a partition cuts at: the side(s) it cuts into."""
    direction = params["direction"]
    return [*(params["side_b"] if direction in ("both", "a_to_b") else []),
            *(params["side_a"] if direction in ("both", "b_to_a") else [])]


@dataclass(frozen=True)
class KindRules:
    """What the rulebook knows of one fault kind.

    ``check_params`` raises ValueError naming a parameter out of bounds; ``check_topic``
    (optional) checks a new fault against the open ones of its kind on its topic.
    ``endpoint`` is what the kind's faults name and sit on: ``"topic"`` (publishers or
    subscriptions), ``"service"`` (servers or clients; the spec's ``topic`` is then the
    service's name), ``"action"`` (action servers or clients; ``topic`` is the
    action's name) or ``"node"`` (the node objects of ``target_nodes``; the spec's
    ``topic`` is a label: the node's name, ``clock``). Both sides route on it, never on
    the kind's name. ``runs_python``: its faults run the test's Python code (a mutator),
    which a native process cannot.
    """

    kind: str
    max_per_topic: int
    check_params: Callable[[Mapping[str, Any]], None]
    check_topic: Callable[[FaultSpec, list[FaultSpec]], None] | None = None
    endpoint: str = "topic"
    # Its faults run the test's Python code (a mutator): only an agent with Python (not a
    # native process) applies them, so placement looks past the others' endpoints.
    runs_python: bool = False


KINDS: dict[str, KindRules] = {rules.kind: rules for rules in (
    KindRules("drop", max_per_topic=8, check_params=_check_drop),
    KindRules("corrupt", max_per_topic=4, check_params=_check_corrupt, runs_python=True),
    # corrupt_topic(fields=): declarative edits, applied by Python agents and the shim.
    KindRules("corrupt_fields", max_per_topic=4, check_params=_check_corrupt_fields),
    KindRules("delay", max_per_topic=8, check_params=_check_delay,
              check_topic=_check_delays_on_topic),
    KindRules("duplicate", max_per_topic=4, check_params=_check_seeded),
    KindRules("reorder", max_per_topic=4, check_params=_check_reorder),
    KindRules("limit_rate", max_per_topic=4, check_params=_check_limit_rate),
    KindRules("limit_bandwidth", max_per_topic=1, check_params=_check_limit_bandwidth),
    # On services: a response is held, dropped or mutated as a message is (same bounds).
    KindRules("drop_requests", max_per_topic=8, check_params=_check_seeded,
              endpoint="service"),
    KindRules("delay_responses", max_per_topic=8, check_params=_check_delay,
              check_topic=_check_delays_on_topic, endpoint="service"),
    KindRules("corrupt_responses", max_per_topic=4, check_params=_check_corrupt,
              endpoint="service", runs_python=True),
    # On actions: goals rejected or aborted, feedback dropped, results held.
    KindRules("reject_goals", max_per_topic=8, check_params=_check_seeded, endpoint="action"),
    KindRules("abort_goals", max_per_topic=4, check_params=_check_abort, endpoint="action"),
    KindRules("drop_feedback", max_per_topic=8, check_params=_check_seeded, endpoint="action"),
    KindRules("delay_results", max_per_topic=8, check_params=_check_delay,
              check_topic=_check_delays_on_topic, endpoint="action"),
    # On nodes: the node's parameter-set calls; the ROS clock its nodes read.
    KindRules("reject_parameters", max_per_topic=8, check_params=_check_reject_parameters,
              endpoint="node"),
    KindRules("skew_clock", max_per_topic=8, check_params=_check_skew_clock,
              check_topic=_check_clocks_apart, endpoint="node"),
    # Between nodes: the topic edges from one set of nodes to another, cut.
    KindRules("partition", max_per_topic=8, check_params=_check_partition, endpoint="node"),
)}

# Where a fault on each kind of endpoint can sit (``FaultSpec.placement``).
PLACEMENTS = {"topic": ("publisher", "subscriber"), "service": ("server", "client"),
              "action": ("action_server", "action_client"), "node": ("node",)}


def endpoint_of(kind: str) -> str:
    """``"topic"``, ``"service"``, ``"action"`` or ``"node"``: what faults of ``kind``
    name (see ``KindRules``)."""
    return rules_for(kind).endpoint


def rules_for(kind: str) -> KindRules:
    """The rules of ``kind`` (ValueError for a kind nobody knows)."""
    found = KINDS.get(kind)
    if found is None:
        raise ValueError(f"unknown fault kind {kind!r}")
    return found


def held_ms(params: Mapping[str, Any]) -> float:
    """How long a delay holds a message at most, on average: ``ms + jitter_ms/2``.

    A scheduled ``ms`` counts with its largest value.
    """
    return max(values_of("ms", params.get("ms", 0))) + float(params.get("jitter_ms", 0)) / 2


def max_drain_s(params: Mapping[str, Any]) -> float:
    """A delay's ``max_drain_ms`` in seconds (the default if not given)."""
    return float(params.get("max_drain_ms", DEFAULT_MAX_DRAIN_MS)) / 1000.0


def check_params(kind: str, params: Mapping[str, Any]) -> None:
    """ValueError naming the first parameter of ``kind`` out of its bounds."""
    rules_for(kind).check_params(params)


def check_against(spec: FaultSpec, open_faults: Iterable[FaultSpec]) -> None:
    """The per-topic rules: ``spec`` beside the open faults of its kind on its topic.

    FaultLimitError past the kind's limit; then the kind's ``check_topic`` (delay: a
    ValueError if the delays would add up to more than ``MAX_TOTAL_DELAY_MS``).
    """
    kind_rules = rules_for(spec.kind)
    same = [s for s in open_faults if s.topic == spec.topic and s.kind == spec.kind]
    count = len(same) + 1
    if count > kind_rules.max_per_topic:
        raise FaultLimitError(f"{count} concurrent {spec.kind} blocks on {spec.topic}: at "
                              f"most {kind_rules.max_per_topic} are allowed")
    if kind_rules.check_topic is not None:
        kind_rules.check_topic(spec, same)


def validate(spec: FaultSpec, open_faults: Iterable[FaultSpec] = ()) -> None:
    """The one validation of a fault spec: its parameters, then the per-topic rules."""
    check_params(spec.kind, spec.params)
    check_against(spec, open_faults)
