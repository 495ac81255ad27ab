"""corrupt: run the test's mutator on the deserialised message.

Corrupting serialized bytes would be no corruption at all (Fast DDS discards malformed
CDR, which turns it into a drop), so the mutator always gets a message object.
"""

from __future__ import annotations

import base64
from collections.abc import Callable
from typing import Any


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
