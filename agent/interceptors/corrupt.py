"""corrupt: run the test's mutator on the deserialised message.

Corrupting serialized bytes would be no corruption at all (Fast DDS discards malformed
CDR, which turns it into a drop), so the mutator always gets a message object: at a
publisher a copy (``copy_message``), since the node may reuse its object.
"""

from __future__ import annotations

import array
import base64
import copy
from collections.abc import Callable
from typing import Any

_ATOMIC = frozenset({str, int, float, bool, bytes, type(None)})
_slots: dict[type, tuple[str, ...] | None] = {}


def _message_slots(cls: type) -> tuple[str, ...] | None:
    """The slots of a rosidl message class (its fields' storage), else None."""
    slots = _slots.get(cls, ())
    if slots == ():
        found = getattr(cls, "__slots__", None)
        is_message = found is not None and hasattr(cls, "get_fields_and_field_types")
        slots = _slots[cls] = tuple(found) if is_message and found is not None else None
    return slots


def copy_message(msg: Any) -> Any:
    """A deep copy of a ROS message, slot by slot.

    Measured on this machine: a String 0.4 µs (``copy.deepcopy`` 7-18 µs, serialize +
    deserialize 8 µs), a 720-beam LaserScan 4 µs (deepcopy 21-60 µs, serde 20-32 µs), a
    4 MB PointCloud2 0.33 ms (deepcopy 0.35 ms, serde 7-8 ms). Anything that is not a
    rosidl message, or a field of an unexpected type, gets ``copy.deepcopy``.
    """
    cls = type(msg)
    slots = _message_slots(cls)
    if slots is None:
        return copy.deepcopy(msg)
    new = object.__new__(cls)
    for slot in slots:
        value = getattr(msg, slot)
        kind = type(value)
        if kind in _ATOMIC:
            pass
        elif kind is array.array:
            value = value.__copy__()
        elif kind is list:
            value = [v if type(v) in _ATOMIC else copy_message(v) for v in value]
        elif _message_slots(kind) is not None:
            value = copy_message(value)
        else:  # numpy arrays (fixed-size fields), anything else
            value = copy.deepcopy(value)
        setattr(new, slot, value)
    return new


class MutatorError(TypeError):
    """The mutator returned something that is not a message of the topic's type."""


def load_mutator(blob: str) -> Callable[[Any], Any]:
    """Unpickle a mutator shipped by value. Call only on a verified (signed) command."""
    import cloudpickle

    fn = cloudpickle.loads(base64.b64decode(blob))
    if not callable(fn):
        raise MutatorError(f"shipped mutator is not callable: {type(fn).__name__}")
    return fn  # type: ignore[no-any-return]


class Corruptor:
    """Applies one mutator and checks that it returned a message of the same type."""

    def __init__(self, mutator: Callable[[Any], Any]) -> None:
        self.mutator = mutator

    def apply(self, msg: Any) -> Any:
        out = self.mutator(msg)
        if type(out) is not type(msg):
            raise MutatorError(
                f"mutator {getattr(self.mutator, '__name__', self.mutator)!r} returned "
                f"{type(out).__name__}, expected {type(msg).__name__}")
        return out
