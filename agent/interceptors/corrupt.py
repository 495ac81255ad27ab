"""corrupt: run the test's mutator on the deserialised message.

Corrupting serialized bytes would be no corruption at all (Fast DDS discards malformed
CDR, which turns it into a drop), so the mutator always gets a message object: at a
publisher a copy (``copy_message``), since the node may reuse its object.
"""

from __future__ import annotations

import array
import base64
import copy
import logging
import traceback
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from ..rules import ON_ERROR_RAISE_IN_NODE, MutatorError
from . import CONSUMED, BaseStage, Defer, Deliver, register

if TYPE_CHECKING:
    from ..protocol import FaultSpec
    from ..registry import PublisherEntry
    from ..topic_chain import InstalledFault, TopicChain

log = logging.getLogger("faultplane.agent.corrupt")

# Mutator errors sent as events per fault and process (with their traceback); every
# error is counted, but a mutator failing at 1 kHz must not flood the control plane.
MAX_ERROR_EVENTS = 10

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


class CorruptStage(BaseStage):
    """Runs each applicable mutator in turn on the message (a copy at a publisher)."""

    kind: ClassVar[str] = "corrupt"
    order: ClassVar[int] = 20

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> Any:
        return build_corruptor(mutator_blob)

    def published_key(self, identity: str, seq: int) -> Callable[[Any], int] | None:
        """How a fault's state keys a published message, for states that take a key
        (None: a mutator takes none)."""
        return None

    def received_key(self, key: tuple[int, int]) -> Callable[[Any], int] | None:
        """As :meth:`published_key`, for a message received with ``key``."""
        return None

    def on_publish(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> Any:
        if isinstance(msg, bytes):
            publisher = entry.ref()
            if publisher is not None:
                from rclpy.serialization import deserialize_message
                msg = deserialize_message(msg, publisher.msg_type)
        else:  # the node may reuse this object: the mutator must not edit it
            msg = copy_message(msg)
        return corrupt_all(chain, faults, msg, self.published_key(entry.identity, seq))

    def on_receive(self, chain: TopicChain, faults: Sequence[InstalledFault],
                   key: tuple[int, int], msg: Any, deliver: Deliver, defer: Defer,
                   msg_type: Any) -> Any:
        raw = isinstance(msg, bytes)
        if raw:
            from rclpy.serialization import deserialize_message
            msg = deserialize_message(msg, msg_type)
        # this callback's own object: no copy needed
        msg = corrupt_all(chain, faults, msg, self.received_key(key))
        if msg is CONSUMED:
            return CONSUMED
        if raw:
            from rclpy.serialization import serialize_message
            msg = serialize_message(msg)
        return msg


def build_corruptor(mutator_blob: str | None) -> Corruptor:
    """The corruptor of a shipped mutator (MutatorError if the command carries none)."""
    if not mutator_blob:
        raise MutatorError("corrupt command carries no mutator")
    return Corruptor(load_mutator(mutator_blob))


def corrupt_all(chain: TopicChain, faults: Sequence[InstalledFault], msg: Any,
                message_key: Callable[[Any], int] | None = None) -> Any:
    """``msg`` through each fault's mutator in turn (counted); ``CONSUMED`` if one failed.

    ``message_key``: for a state whose ``apply`` takes the message's seeded key too (a
    field edit's noise), that key from the fault's state."""
    for f in faults:
        chain.count(f, "seen")
        msg = corrupt_one(chain, f, msg, message_key)
        if msg is CONSUMED:
            return CONSUMED
    return msg


def corrupt_one(chain: TopicChain, fault: InstalledFault, msg: Any,
                message_key: Callable[[Any], int] | None = None) -> Any:
    """The mutated message; ``CONSUMED`` if the mutator failed (unless it must raise)."""
    if not chain.count(fault, "mutated"):  # removed since this message came in
        return msg
    try:
        if message_key is not None:
            return fault.state.apply(msg, message_key(fault.state))
        return fault.state.apply(msg)
    except Exception as exc:
        errors = chain.move_count(fault, "mutated", "errors")
        raise_in_node = fault.spec.params.get("on_error") == ON_ERROR_RAISE_IN_NODE
        if errors == 1:
            log.warning("faultplane: the %s mutator on %s raised %s: %s; %s",
                        fault.spec.kind, chain.topic, type(exc).__name__, exc,
                        "raising it here (on_error=raise_in_node)" if raise_in_node
                        else "its messages are not delivered while it fails")
        if errors <= MAX_ERROR_EVENTS:
            chain.emit({"event": "mutator_error", "topic": chain.topic,
                        "fault_id": fault.spec.fault_id, "count": errors,
                        "error": f"{type(exc).__name__}: {exc}",
                        "traceback": traceback.format_exc()})
        if raise_in_node:
            raise
        return CONSUMED


register(CorruptStage())
