"""corrupt_topic(fields=...): declarative field edits, applied in Python agents and in the
native layer alike (``faultplane_agent.field_edits`` defines them).

Where the paths are checked: here, at entry, against the topic's type as the ROS graph
(or an agent) reports it, so a bad path or a value of the wrong type is a ValueError
naming it before anything is sent; the form of each edit is checked at the call. Each
agent checks the form again on install (the rulebook) and the type of each message it
edits (a node whose type differs from the graph's gets a mutator error, as a failing
mutator).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from faultplane_agent import field_edits

from ..coordinator import Coordinator
from ..msgdefs import message_class
from .arguments import finite_number, optional_int
from .block import FaultBlock

NAN = math.nan
"""``corrupt_topic(fields={path: faultplane.NAN})``: the float field (each element) NaN."""


@dataclass(frozen=True)
class Noise:
    """A seeded gaussian draw added to a float field: ``faultplane.noise(sigma=...)``."""

    sigma: float
    mean: float = 0.0


def noise(sigma: float, mean: float = 0.0) -> Noise:
    """Gaussian noise (standard deviation ``sigma``, mean ``mean``) added to a float or
    double field, each element its own draw, from the block's seed (the same values in
    a Python and a native process for one seed, publisher and sequence number).

    Raises TypeError (not a number), ValueError (negative or non-finite ``sigma``).
    """
    sigma = finite_number("sigma", sigma)
    mean = finite_number("mean", mean)
    if sigma < 0:
        raise ValueError(f"sigma must be >= 0, got {sigma!r}")
    return Noise(sigma, mean)


def edits_of(fields: object) -> list[dict[str, Any]]:
    """``fields`` (``{path: value}``) as edits on the wire; TypeError/ValueError naming the
    bad path or value."""
    if not isinstance(fields, Mapping):
        raise TypeError(f"fields must be a dict of field path -> value, got "
                        f"{type(fields).__name__}")
    edits: list[dict[str, Any]] = []
    for path, value in fields.items():
        if not isinstance(path, str):
            raise TypeError(f"a field path must be a str, got {path!r}")
        if isinstance(value, Noise):
            edits.append({"path": path, "op": "noise", "sigma": value.sigma,
                          "mean": value.mean})
        elif isinstance(value, float) and math.isnan(value):
            edits.append({"path": path, "op": "nan"})
        elif isinstance(value, str | bool | int | float):
            edits.append({"path": path, "op": "set", "value": value})
        else:
            raise TypeError(f"field {path!r}: a value must be a number, a string, a bool, "
                            f"faultplane.NAN or faultplane.noise(), got {type(value).__name__}")
    return field_edits.check_wire(edits)


class FieldsBlock(FaultBlock):
    """A corrupt_fields block: its paths checked against the topic's type at entry."""

    def check_target(self, coord: Coordinator) -> None:
        super().check_target(coord)
        edits = self.spec.params["fields"]
        for type_name in sorted(topic_types(coord, self.spec.topic)):
            try:
                cls = message_class(type_name)
            except (ImportError, AttributeError, ValueError):
                continue  # not importable here: each agent checks what it edits
            field_edits.check_against_type(edits, cls)


def topic_types(coord: Coordinator, topic: str) -> set[str]:
    """The type names of ``topic`` the graph and the agents report."""
    types = set(coord.graph.topics().get(topic, []))
    for agent in coord.agents():
        types.update(str(e["type"]) for e in (*agent.publishers, *agent.subscriptions)
                     if e.get("topic") == topic and e.get("type") not in (None, "", "?"))
    return types


def fields_block(topic: str, fields: object, seed: object, on_error: str, *,
                 nodes: Iterable[str] | None, pids: Iterable[int] | None,
                 coordinator: Coordinator | None) -> FieldsBlock:
    """The block of ``corrupt_topic(topic, fields=..., seed=...)`` (arguments checked)."""
    import secrets

    from faultplane_agent import rules

    chosen = optional_int("seed", seed)
    params = {"fields": edits_of(fields), "seed": secrets.randbits(63) if chosen is None
              else chosen, "seed_given": chosen is not None, "on_error": on_error}
    rules.check_params("corrupt_fields", params)
    return FieldsBlock("corrupt_fields", topic, params, coordinator=coordinator,
                       nodes=nodes, pids=pids)


__all__ = ["NAN", "Noise", "fields_block", "noise"]
