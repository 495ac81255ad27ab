"""corrupt_fields: declarative field edits (``corrupt_topic(fields=...)``), on the
deserialised message as corrupt's mutators, keyed for their noise draws.

The edits are data (``faultplane_agent.field_edits``), so the native layer applies the
very same ones in C, with the same noise for the same seed and message key.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

from ..field_edits import FieldEditor
from . import register
from .corrupt import CorruptStage

if TYPE_CHECKING:
    from ..protocol import FaultSpec


class CorruptFieldsStage(CorruptStage):
    """Applies each applicable fault's field edits in turn (a copy at a publisher)."""

    kind: ClassVar[str] = "corrupt_fields"
    order: ClassVar[int] = 21

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> FieldEditor:
        return FieldEditor(spec.params["fields"], int(spec.params["seed"]), spec.topic)

    def published_key(self, identity: str, seq: int) -> Callable[[Any], int] | None:
        return lambda editor: int(editor.published_key(identity, seq))

    def received_key(self, key: tuple[int, int]) -> Callable[[Any], int] | None:
        return lambda editor: int(editor.received_key(*key))


register(CorruptFieldsStage())
