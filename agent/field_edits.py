"""Declarative field edits (``corrupt_topic(fields=...)``): what they are on the wire, how
they are checked against a message type, and how they are applied to an rclpy message.

Unlike a Python mutator, an edit is data, so the native layer applies the same edits in
C (``native/src/fields.c``). One edit is ``{"path": "a.b.c", "op": ...}`` with ``op``:

- ``"nan"``: a float or double field (every element of an array or sequence) set to NaN;
- ``"set"`` with ``"value"``: a number, string or bool replacing the field (every
  element of an array or sequence of them);
- ``"noise"`` with ``"sigma"`` and ``"mean"``: a gaussian draw added to a float or double
  field (each element its own draw).

The noise draw is defined once, here and in C, so both sides give the same value for
the same seed, publisher identity, sequence number, path and element: the message's key
``m`` is the seeded draw of ``faultplane_agent.seeded`` (at a publisher
``mix64(base(identity) ^ seq)``, at a subscriber that of its source timestamp and
publication number), with the stream ``corrupt_fields``; element ``i`` of ``path`` takes
``h1 = mix64(m ^ blake2b64(path) ^ 2i)``, ``h2 = mix64(m ^ blake2b64(path) ^ (2i + 1))``
and Box-Muller: ``sqrt(-2 ln u1) cos(2 pi u2)``, ``u1 = ((h1 >> 11) + 1) / 2**53``,
``u2 = (h2 >> 11) / 2**53``; the field becomes ``(value + mean) + sigma * z`` in double,
rounded to the field's type.

Imports nothing of rclpy at module level: the rulebook (``check_wire``) runs on the
coordinator too.
"""

from __future__ import annotations

import array
import hashlib
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .seeded import RECEIVED, SeededChoice, mix64, uniforms

OPS = ("nan", "set", "noise")
# The stream of the noise draws (seeded.SeededChoice's), apart from every other kind's.
STREAM = "corrupt_fields"
MAX_EDITS = 16
MAX_PATH_CHARS = 200
MAX_STRING_CHARS = 256
MAX_SIGMA = 1e12
_PATH = re.compile(r"[a-z][a-z0-9_]*(\.[a-z][a-z0-9_]*)*")
_MASK = (1 << 64) - 1
_INV_2_53 = 2.0 ** -53

FLOAT_TYPES = frozenset({"float", "double", "float32", "float64"})
INT_TYPES = {"int8": (-2**7, 2**7 - 1), "uint8": (0, 2**8 - 1), "byte": (0, 2**8 - 1),
             "octet": (0, 2**8 - 1), "char": (0, 2**8 - 1),
             "int16": (-2**15, 2**15 - 1), "uint16": (0, 2**16 - 1),
             "int32": (-2**31, 2**31 - 1), "uint32": (0, 2**32 - 1),
             "int64": (-2**63, 2**63 - 1), "uint64": (0, 2**64 - 1)}


def check_wire(edits: object) -> list[dict[str, Any]]:
    """The edits as sent, checked for form (ValueError naming the bad one): the rulebook's
    check, on both sides. Paths are checked against a type by :func:`check_against_type`."""
    if not isinstance(edits, list) or not edits:
        raise ValueError(f"fields must be a non-empty list of edits, got {edits!r:.80}")
    if len(edits) > MAX_EDITS:
        raise ValueError(f"fields has {len(edits)} edits: at most {MAX_EDITS}")
    paths: set[str] = set()
    for edit in edits:
        if not isinstance(edit, Mapping):
            raise ValueError(f"a field edit must be a mapping, got {edit!r:.80}")
        path = edit.get("path")
        if not isinstance(path, str) or len(path) > MAX_PATH_CHARS or not _PATH.fullmatch(path):
            raise ValueError(f"field path {path!r:.80} is not a dotted path of field names "
                             f"(lowercase letters, digits, _; at most {MAX_PATH_CHARS} chars)")
        if path in paths:
            raise ValueError(f"field path {path!r} is edited twice")
        paths.add(path)
        _check_op(path, edit)
    return list(edits)  # type: ignore[arg-type]


def _check_op(path: str, edit: Mapping[str, Any]) -> None:
    op = edit.get("op")
    if op == "set":
        _check_constant(path, edit.get("value"))
    elif op == "noise":
        for name in ("sigma", "mean"):
            value = edit.get(name)
            if isinstance(value, bool) or not isinstance(value, int | float) or \
                    not math.isfinite(value) or abs(value) > MAX_SIGMA:
                raise ValueError(f"field {path!r}: noise {name} must be a finite number "
                                 f"of magnitude at most {MAX_SIGMA:g}, got {value!r}")
        if edit["sigma"] < 0:
            raise ValueError(f"field {path!r}: noise sigma must be >= 0, got "
                             f"{edit['sigma']!r}")
    elif op != "nan":
        raise ValueError(f"field {path!r}: unknown edit {op!r} (one of {', '.join(OPS)})")


def _check_constant(path: str, value: object) -> None:
    if isinstance(value, str):
        if len(value) > MAX_STRING_CHARS or not value.isprintable():
            raise ValueError(f"field {path!r}: a string value must be printable and at most "
                             f"{MAX_STRING_CHARS} characters, got {value!r:.80}")
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"field {path!r}: use faultplane.NAN for NaN; inf is not a "
                             f"value (got {value!r})")
    elif not isinstance(value, bool | int):
        raise ValueError(f"field {path!r}: a value must be a number, a string, a bool, "
                         f"faultplane.NAN or faultplane.noise(), got "
                         f"{type(value).__name__}")


def shim_word(edits: Sequence[Mapping[str, Any]]) -> str:
    """The edits in the shim's line form (``native/src/fp_fields.h``): ``path=nan``,
    ``path=noise:<sigma>:<mean>``, ``path=f:<number>``, ``path=i:<int>``, ``path=b:<0|1>``,
    ``path=s:<hex of the UTF-8 bytes>``, joined by ``,`` (no spaces: one word)."""
    words = []
    for edit in edits:
        op, path = edit["op"], edit["path"]
        if op == "nan":
            words.append(f"{path}=nan")
        elif op == "noise":
            words.append(f"{path}=noise:{float(edit['sigma'])!r}:{float(edit['mean'])!r}")
        else:
            value = edit["value"]
            if isinstance(value, bool):
                words.append(f"{path}=b:{int(value)}")
            elif isinstance(value, int):
                words.append(f"{path}=i:{value}")
            elif isinstance(value, float):
                words.append(f"{path}=f:{value!r}")
            else:
                words.append(f"{path}=s:{str(value).encode().hex()}")
    return ",".join(words)


# ---------------------------------------------------------------------- against a type

@dataclass(frozen=True)
class FieldKind:
    """What a path names in a type: the scalar type ("float", "int32", "string",
    "boolean", ...) and whether it is an array or sequence of it."""

    scalar: str
    repeated: bool


def _slot_types(cls: type) -> dict[str, Any]:
    names = list(cls.get_fields_and_field_types())  # type: ignore[attr-defined]
    return dict(zip(names, cls.SLOT_TYPES, strict=True))  # type: ignore[attr-defined]


def field_kind(cls: type, path: str) -> FieldKind:
    """What ``path`` names in message class ``cls`` (ValueError naming the bad part)."""
    from rosidl_parser import definition as d  # type: ignore[import-untyped]

    current: type = cls
    parts = path.split(".")
    for depth, name in enumerate(parts):
        fields = _slot_types(current)
        slot = fields.get(name)
        where = ".".join(parts[:depth]) or _type_name(cls)
        if slot is None:
            raise ValueError(f"field path {path!r}: {where} ({_type_name(current)}) has no "
                             f"field {name!r} (its fields: {', '.join(fields)})")
        repeated = isinstance(slot, d.AbstractNestedType)
        element = slot.value_type if repeated else slot
        last = depth == len(parts) - 1
        if isinstance(element, d.NamespacedType):
            if repeated:
                raise ValueError(f"field path {path!r}: {name!r} is a sequence of messages: "
                                 f"a path cannot go through one")
            if last:
                named = "/".join([*element.namespaces, element.name])
                raise ValueError(f"field path {path!r} names a message ({named}), not a "
                                 f"number, string or bool: name one of its fields")
            current = _message_class(element)
            continue
        if not last:
            raise ValueError(f"field path {path!r}: {name!r} is not a message")
        if isinstance(element, d.AbstractGenericString):
            return FieldKind("string", repeated)
        return FieldKind(str(element.typename), repeated)
    raise AssertionError("unreachable")


def _message_class(element: Any) -> type:
    import importlib

    module = importlib.import_module(".".join(element.namespaces))
    return getattr(module, element.name)  # type: ignore[no-any-return]


def _type_name(cls: type) -> str:
    module = cls.__module__.split(".")
    return f"{module[0]}/msg/{cls.__name__}" if module else cls.__name__


def check_against_type(edits: Sequence[Mapping[str, Any]], cls: type) -> None:
    """ValueError naming the first edit whose path ``cls`` lacks or whose value does not
    fit the field's type."""
    for edit in edits:
        path, op = str(edit["path"]), edit["op"]
        kind = field_kind(cls, path)
        if op in ("nan", "noise"):
            if kind.scalar not in FLOAT_TYPES:
                raise ValueError(f"field {path!r} is {kind.scalar}: {op} needs a float or "
                                 f"double field")
            continue
        value = edit["value"]
        if kind.scalar in FLOAT_TYPES:
            ok = isinstance(value, int | float) and not isinstance(value, bool)
        elif kind.scalar in INT_TYPES:
            low, high = INT_TYPES[kind.scalar]
            ok = isinstance(value, int) and not isinstance(value, bool) and low <= value <= high
        elif kind.scalar == "boolean":
            ok = isinstance(value, bool)
        else:  # string, wstring
            ok = isinstance(value, str)
        if not ok:
            raise ValueError(f"field {path!r} is {kind.scalar}: {value!r:.80} does not fit it")


# ---------------------------------------------------------------------- the draw

def path_hash(path: str) -> int:
    """blake2b-64 of the path, read little-endian (fp_blake2b64 in C)."""
    return int.from_bytes(hashlib.blake2b(path.encode(), digest_size=8).digest(), "little")


def gaussian(message_key: int, path: str, index: int) -> float:
    """The standard normal draw of element ``index`` of ``path`` in the message keyed
    ``message_key`` (the module docstring's definition; fp_fields_gaussian in C)."""
    salt = message_key ^ path_hash(path)
    h1 = mix64(salt ^ (2 * index))
    h2 = mix64(salt ^ (2 * index + 1))
    return _box_muller(((h1 >> 11) + 1) * _INV_2_53, (h2 >> 11) * _INV_2_53)


def gaussians(message_key: int, hashed_path: int, count: int) -> list[float]:
    """:func:`gaussian` of elements ``0 .. count - 1`` at once: the hashing with numpy
    (``seeded.uniforms``), the logarithm and cosine with ``math`` (the C library's, as
    in C: numpy's own may differ in the last bit)."""
    import numpy as np

    draws = uniforms(message_key ^ hashed_path, 0, 2 * count)
    u1 = ((draws[0::2] >> np.uint64(11)).astype(np.float64) + 1.0) * _INV_2_53
    u2 = (draws[1::2] >> np.uint64(11)).astype(np.float64) * _INV_2_53
    return [_box_muller(a, b) for a, b in zip(u1.tolist(), u2.tolist(), strict=True)]


def _box_muller(u1: float, u2: float) -> float:
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


class FieldEditor:
    """Applies one fault's edits to rclpy messages, keyed for the noise draws."""

    def __init__(self, edits: Sequence[Mapping[str, Any]], seed: int, topic: str) -> None:
        self.edits = [dict(e) for e in check_wire(list(edits))]
        self._keys = SeededChoice(1.0, seed, topic, 0, STREAM)
        self._checked: set[type] = set()

    def published_key(self, identity: str, seq: int) -> int:
        return mix64(self._keys.identity_base(identity) ^ seq)

    def received_key(self, source_timestamp_ns: int, publication_seq: int) -> int:
        first = mix64(self._keys.identity_base(RECEIVED) ^ (source_timestamp_ns & _MASK))
        return mix64(first ^ publication_seq)

    def apply(self, msg: Any, message_key: int) -> Any:
        """``msg`` with every edit applied in place (ValueError if its type lacks a path)."""
        cls = type(msg)
        if cls not in self._checked:
            check_against_type(self.edits, cls)
            self._checked.add(cls)
        for edit in self.edits:
            *parents, name = str(edit["path"]).split(".")
            owner = msg
            for part in parents:
                owner = getattr(owner, part)
            current = getattr(owner, name)
            setattr(owner, name, _edited(current, edit, message_key))
        return msg


def _edited(current: Any, edit: Mapping[str, Any], message_key: int) -> Any:
    scalar = isinstance(current, str | bytes | bool | int | float)
    values = [current] if scalar else list(current)
    op = edit["op"]
    if op == "nan":
        new: list[Any] = [math.nan] * len(values)
    elif op == "set":
        value = edit["value"]
        is_float = bool(values) and isinstance(values[0], float)
        new = [float(value) if is_float else value] * len(values)
    else:  # (value + mean) + sigma * z, in double, as fields.c
        mean, sigma = float(edit["mean"]), float(edit["sigma"])
        draws = gaussians(message_key, path_hash(str(edit["path"])), len(values))
        new = [(float(v) + mean) + sigma * z for v, z in zip(values, draws, strict=True)]
    if scalar:
        return new[0]
    if isinstance(current, array.array):
        return array.array(current.typecode, new)
    if type(current).__module__ == "numpy":
        import numpy as np
        return np.array(new, dtype=current.dtype)
    return new
