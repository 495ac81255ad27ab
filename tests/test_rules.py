"""The rulebook both sides apply: parameter bounds, per-topic limits, the kind table."""

from __future__ import annotations

from typing import Any

import pytest

from faultplane_agent import interceptors, rules
from faultplane_agent.protocol import FaultSpec


def _spec(kind: str, params: dict[str, Any], topic: str = "/t", n: int = 0) -> FaultSpec:
    return FaultSpec(fault_id=f"{kind}{n}", kind=kind, topic=topic, params=params)


def _drop(rate: float = 0.5, n: int = 0, topic: str = "/t") -> FaultSpec:
    return _spec("drop", {"rate": rate, "seed": 1}, topic, n)


def _delay(ms: float, jitter: float = 0, n: int = 0, **extra: Any) -> FaultSpec:
    return _spec("delay", {"ms": ms, "jitter_ms": jitter, **extra}, n=n)


def _corrupt(on_error: str = "drop", n: int = 0) -> FaultSpec:
    return _spec("corrupt", {"mutator": "m", "on_error": on_error}, n=n)


def _rate(hz: Any, n: int = 0) -> FaultSpec:
    return _spec("limit_rate", {"hz": hz}, n=n)


def _bandwidth(bytes_per_s: Any, queue: Any = 64, n: int = 0) -> FaultSpec:
    return _spec("limit_bandwidth", {"bytes_per_s": bytes_per_s, "queue": queue}, n=n)


@pytest.mark.parametrize("spec, problem", [
    (_drop(-0.1), "rate must be within"),
    (_drop(1.01), "rate must be within"),
    (_drop(float("nan")), "rate must be finite"),
    (_spec("drop", {"rate": "0.5", "seed": 1}), "rate must be a number"),
    (_spec("drop", {"rate": 0.5}), "seed must be an int"),
    (_spec("drop", {"rate": 0.5, "seed": True}), "seed must be an int"),
    (_delay(-1), "ms must be >= 0"),
    (_delay(10, -1), "jitter_ms must be >= 0"),
    (_delay(10, 21), "would go below 0"),
    (_delay(60_001), "exceeds the maximum of 60000 ms"),
    (_delay(59_000, 4_000), "exceeds the maximum"),
    (_delay(10, max_drain_ms=-1), "max_drain_ms must be within"),
    (_delay(10, max_drain_ms=5_001), "max_drain_ms must be within"),
    (_spec("delay", {"jitter_ms": 0}), "ms must be a number"),
    (_corrupt("ignore"), "on_error must be one of 'drop', 'raise_in_node'"),
    (_spec("pause", {}), "unknown fault kind 'pause'"),
    (_rate(0), r"hz must be within \(0, 100000\]"),
    (_rate(-1), "hz must be within"),
    (_rate(100_001), "hz must be within"),
    (_rate(float("inf")), "hz must be finite"),
    (_rate("5"), "hz must be a number"),
    (_bandwidth(0), "bytes_per_s must be within"),
    (_bandwidth(float("nan")), "bytes_per_s must be finite"),
    (_bandwidth(100, -1), r"queue must be within \[0, 1024\]"),
    (_bandwidth(100, 1025), "queue must be within"),
    (_bandwidth(100, 2.0), "queue must be an int"),
])
def test_out_of_bounds_parameters_are_named(spec: FaultSpec, problem: str) -> None:
    with pytest.raises(ValueError, match=problem):
        rules.validate(spec)


@pytest.mark.parametrize("spec", [
    _drop(0.0), _drop(1.0), _delay(0), _delay(10, 20), _delay(60_000),
    _delay(10, max_drain_ms=0), _delay(10, max_drain_ms=5_000), _corrupt("drop"),
    _corrupt("raise_in_node"), _spec("corrupt", {"mutator": "m"}),
    _rate(0.001), _rate(100_000), _bandwidth(1), _bandwidth(1e10, 0), _bandwidth(5, 1024),
])
def test_parameters_within_bounds_pass(spec: FaultSpec) -> None:
    rules.validate(spec)


@pytest.mark.parametrize("make, limit", [
    (lambda n: _drop(n=n), 8), (lambda n: _delay(1, n=n), 8), (lambda n: _corrupt(n=n), 4),
    (lambda n: _rate(10, n=n), 4), (lambda n: _bandwidth(10, n=n), 1),
])
def test_per_topic_limits(make: Any, limit: int) -> None:
    open_ones = [make(n) for n in range(limit - 1)]
    rules.validate(make(limit), open_ones)  # the last one allowed
    with pytest.raises(rules.FaultLimitError, match=f"at most {limit} are allowed"):
        rules.validate(make(limit + 1), [*open_ones, make(limit)])


def test_limits_count_the_same_kind_on_the_same_topic_only() -> None:
    others = [_drop(n=n, topic="/other") for n in range(8)] + [_corrupt(n=n) for n in range(4)]
    rules.validate(_drop(), others)
    assert issubclass(rules.FaultLimitError, ValueError)


def test_nested_delays_add_up_to_the_total_cap() -> None:
    rules.validate(_delay(30_000, n=2), [_delay(30_000, n=1)])
    # ms + jitter/2 of each counts: 29_000 + 1_000 + 30_001 > 60_000.
    with pytest.raises(ValueError, match="nested delays add"):
        rules.validate(_delay(30_001, n=2), [_delay(29_000, 2_000, n=1)])
    # Other kinds on the topic do not count towards it.
    rules.validate(_delay(60_000), [_drop(), _corrupt()])


def test_every_rulebook_kind_has_an_agent_stage_and_back() -> None:
    every = [*interceptors.stages(), *interceptors.service_stages(),
             *interceptors.action_stages(), *interceptors.node_stages()]
    assert {s.kind for s in every} == set(rules.KINDS)
    assert [s.kind for s in interceptors.stages()] == [
        "drop", "limit_rate", "corrupt", "corrupt_fields", "duplicate", "limit_bandwidth",
        "reorder", "delay"]
    assert [s.kind for s in interceptors.service_stages()] == [
        "drop_requests", "corrupt_responses", "delay_responses"]
    assert [s.kind for s in interceptors.action_stages()] == [
        "drop_feedback", "reject_goals", "abort_goals", "delay_results"]
    assert [s.kind for s in interceptors.node_stages()] == [
        "reject_parameters", "skew_clock", "partition"]
    # A stage sits on the endpoint its rulebook entry names.
    assert all(s.endpoint == rules.endpoint_of(s.kind) for s in every)
    with pytest.raises(ValueError, match="unknown fault kind"):
        interceptors.stage_for("pause")


def test_public_errors_are_the_rulebook_ones() -> None:
    import faultplane

    assert faultplane.FaultLimitError is rules.FaultLimitError
    assert faultplane.MutatorError is rules.MutatorError
    assert issubclass(rules.MutatorError, TypeError)
