"""The serialized (CDR) size of a ROS message, computed from its fields, not by serializing.

``limit_bandwidth`` needs every message's size on the publish path; serializing a small
String costs about as much as publishing it. This walks the message's fields as
``rosidl`` describes them (``SLOT_TYPES``) with the XCDR1 rules rmw uses: a 4-byte
encapsulation header, each primitive aligned to its size (at most 8) from the end of the
header, a string as a uint32 length + its UTF-8 bytes + NUL, a sequence as a uint32
count + its elements. Per type, the walk is generated once as one Python function
(``_SizerSource``): the fields unrolled, the offsets of the fixed-size part folded into
constants, the generic walk only for sequences of strings or messages (a String: one
call, 0.2 µs against 0.4 µs for the walk of closures). Checked against
``rclpy.serialization.serialize_message`` by the tests; a type it does not describe (wide
strings, long double) falls back to serializing.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

ENCAPSULATION = 4

_PRIMITIVE_SIZES = {
    "boolean": 1, "octet": 1, "char": 1, "uint8": 1, "int8": 1,
    "int16": 2, "uint16": 2, "int32": 4, "uint32": 4, "float": 4,
    "int64": 8, "uint64": 8, "double": 8,
}

# offset -> offset after the field (the message object is the first argument).
Walk = Callable[[Any, int], int]


class Unsupported(Exception):
    """A field type this module does not size (the caller serializes instead)."""


def _align(offset: int, size: int) -> int:
    return offset + (-offset % size)


def _string_size(value: str) -> int:
    return len(value) if value.isascii() else len(value.encode("utf-8"))


def _element(slot: Any) -> Callable[[Any, int], int]:
    """offset after one value of ``slot``'s type (not a sequence/array)."""
    kind = type(slot).__name__
    if kind == "BasicType":
        size = _PRIMITIVE_SIZES.get(slot.typename)
        if size is None:
            raise Unsupported(slot.typename)
        align = min(size, 8)
        return lambda value, offset: _align(offset, align) + size
    if kind in ("UnboundedString", "BoundedString"):
        return lambda value, offset: _align(offset, 4) + 4 + _string_size(value) + 1
    if kind == "NamespacedType":
        walk = _walker_for_class(_message_class(slot))
        return lambda value, offset: walk(value, offset)
    raise Unsupported(kind)


def _message_class(slot: Any) -> type:
    module = importlib.import_module(".".join(slot.namespaces))
    cls: type = getattr(module, slot.name)
    return cls


def _fixed_size(cls: type) -> bool:
    """Whether every message of ``cls`` has one size (no string or sequence inside)."""
    def fixed(slot: Any) -> bool:
        kind = type(slot).__name__
        if kind == "Array":
            return fixed(slot.value_type)
        if kind == "NamespacedType":
            return _fixed_size(_message_class(slot))
        return kind == "BasicType"
    return all(fixed(slot) for slot in cls.SLOT_TYPES)  # type: ignore[attr-defined]


def _field(name: str, slot: Any) -> Walk:
    kind = type(slot).__name__
    if kind in ("UnboundedSequence", "BoundedSequence", "Array"):
        inner = slot.value_type
        counted = kind != "Array"
        if type(inner).__name__ == "BasicType" and inner.typename in _PRIMITIVE_SIZES:
            size = _PRIMITIVE_SIZES[inner.typename]
            align = min(size, 8)

            def primitives(msg: Any, offset: int) -> int:
                values = getattr(msg, name)
                if counted:
                    offset = _align(offset, 4) + 4
                return _align(offset, align) + size * len(values)
            return primitives
        element = _element(inner)

        def elements(msg: Any, offset: int) -> int:
            values = getattr(msg, name)
            if counted:
                offset = _align(offset, 4) + 4
            for value in values:
                offset = element(value, offset)
            return offset
        return elements
    element = _element(slot)
    return lambda msg, offset: element(getattr(msg, name), offset)


_walkers: dict[type, Walk] = {}


def _walker_for_class(cls: type) -> Walk:
    """offset after a message of ``cls`` (nested or, at offset 0, the whole payload)."""
    walk = _walkers.get(cls)
    if walk is None:
        names = [n.lstrip("_") for n in cls.__slots__ if n != "_check_fields"]  # type: ignore[attr-defined]
        fields = [_field(n, s) for n, s in zip(names, cls.SLOT_TYPES, strict=True)]  # type: ignore[attr-defined]
        if not fields:  # an empty structure is serialized as one uint8
            fields = [lambda msg, offset: offset + 1]

        def walk(msg: Any, offset: int) -> int:
            for field in fields:
                offset = field(msg, offset)
            return offset
        _walkers[cls] = walk
    return walk


class _SizerSource:
    """The source of one type's size function: its fields' walk unrolled, the offset
    kept as a constant while every field so far has a fixed size (then in ``o``)."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.static: int | None = 0  # the offset while it is known, else None (in ``o``)
        self.env: dict[str, Any] = {}
        self._names = 0

    def _local(self, prefix: str) -> str:
        self._names += 1
        return f"{prefix}{self._names}"

    def advance(self, align: int, size: int) -> None:
        """A value of a fixed ``size`` at the next multiple of ``align``."""
        if self.static is not None:
            self.static = _align(self.static, align) + size
        else:
            self.lines.append(f"o += (-o % {align}) + {size}" if align > 1 else f"o += {size}")

    def dynamic(self) -> None:
        """From here on the offset depends on the message: it lives in ``o``."""
        if self.static is not None:
            self.lines.append(f"o = {self.static}")
            self.static = None

    def message(self, cls: type, access: str) -> None:
        names = [n.lstrip("_") for n in cls.__slots__ if n != "_check_fields"]  # type: ignore[attr-defined]
        slots = cls.SLOT_TYPES  # type: ignore[attr-defined]
        if not names:  # an empty structure is serialized as one uint8
            self.advance(1, 1)
        for name, slot in zip(names, slots, strict=True):
            if not name.isidentifier():
                raise Unsupported(name)
            self.field(f"{access}.{name}", access, name, slot)

    def field(self, value: str, parent: str, name: str, slot: Any) -> None:
        kind = type(slot).__name__
        if kind == "BasicType":
            size = _PRIMITIVE_SIZES.get(slot.typename)
            if size is None:
                raise Unsupported(slot.typename)
            self.advance(min(size, 8), size)
        elif kind in ("UnboundedString", "BoundedString"):
            self.dynamic()
            self.lines += [f"v = {value}",
                           "o += (-o % 4) + 5 + (len(v) if v.isascii() else len(v.encode()))"]
        elif kind == "NamespacedType":
            nested = self._local("m")
            self.lines.append(f"{nested} = {value}")
            self.message(_message_class(slot), nested)
        elif kind in ("UnboundedSequence", "BoundedSequence", "Array"):
            inner = slot.value_type
            primitive = (type(inner).__name__ == "BasicType"
                         and inner.typename in _PRIMITIVE_SIZES)
            length = getattr(slot, "size", None) if kind == "Array" else None
            if primitive and isinstance(length, int):
                size = _PRIMITIVE_SIZES[inner.typename]
                self.advance(min(size, 8), size * length)
            elif primitive:
                size = _PRIMITIVE_SIZES[inner.typename]
                self.dynamic()
                self.lines += [f"o += (-o % 4) + 4 + (-(o + (-o % 4) + 4) % {min(size, 8)})"
                               f" + {size} * len({value})"]
            else:  # strings or messages in a sequence: the generic walk of each element
                walk = self._local("walk")
                self.env[walk] = _field(name, slot)
                self.dynamic()
                self.lines.append(f"o = {walk}({parent}, o)")
        else:
            raise Unsupported(kind)

    def function(self, fixed: bool) -> Callable[[Any], int]:
        """The size function (a fixed-size type's payload is padded to 4 bytes)."""
        if self.static is not None:
            total = self.static + ENCAPSULATION
            self.lines.append(f"return {_align(total, 4) if fixed else total}")
        elif fixed:
            self.lines += [f"o += {ENCAPSULATION}", "return o + (-o % 4)"]
        else:
            self.lines.append(f"return o + {ENCAPSULATION}")
        source = "def size(msg):\n" + "".join(f"    {line}\n" for line in self.lines)
        namespace = dict(self.env)
        exec(compile(source, "<cdr_size>", "exec"), namespace)  # identifiers and ints only
        sizer: Callable[[Any], int] = namespace["size"]
        return sizer


def _compiled_sizer(cls: type) -> Callable[[Any], int]:
    """``cls``'s size function, generated once: one frame per message, the fixed part of
    the layout folded into constants (a String: one length and an addition)."""
    source = _SizerSource()
    source.message(cls, "msg")
    return source.function(_fixed_size(cls))


_sizers: dict[type, Callable[[Any], int]] = {}

# A flat type's layout for the C plan (``faultplane_agent._fastpath``): per field, its
# size if a primitive, its attribute name if a string.
FlatLayout = tuple[int | str, ...]


def flat_layout(cls: type) -> tuple[FlatLayout, bool] | None:
    """``cls``'s fields as the C plan sizes them, and whether the type is fixed-size;
    None unless every field is a primitive or a string (the C plan then calls
    ``cdr_size``). The C walk is this module's (tests/test_fast_plan.py compares)."""
    slots = getattr(cls, "SLOT_TYPES", None)
    names = getattr(cls, "__slots__", None)
    if slots is None or names is None:
        return None
    names = [n.lstrip("_") for n in names if n != "_check_fields"]
    if not names or len(names) != len(slots):
        return None  # an empty structure (one uint8): left to cdr_size
    layout: list[int | str] = []
    for name, slot in zip(names, slots, strict=True):
        kind = type(slot).__name__
        if kind == "BasicType" and slot.typename in _PRIMITIVE_SIZES:
            layout.append(_PRIMITIVE_SIZES[slot.typename])
        elif kind in ("UnboundedString", "BoundedString"):
            layout.append(name)
        else:
            return None
    return tuple(layout), all(isinstance(item, int) for item in layout)


def _serialized_length(msg: Any) -> int:
    from rclpy.serialization import serialize_message

    return len(serialize_message(msg))


def cdr_size(msg: Any) -> int:
    """The length of ``serialize_message(msg)`` (serializing only for unsupported types)."""
    sizer = _sizers.get(type(msg))
    if sizer is None:
        try:
            sizer = _compiled_sizer(type(msg))
            sizer(msg)  # a nested type it cannot size shows on the first message
        except (Unsupported, AttributeError, ImportError, TypeError, ValueError):
            sizer = _serialized_length  # e.g. a wide string: serialize, from now on at once
        _sizers[type(msg)] = sizer
    return sizer(msg)
