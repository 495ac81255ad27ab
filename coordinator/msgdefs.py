"""ROS 2 message definitions as MCAP ``ros2msg`` schemas, from the installed ``.msg`` files.

An MCAP ``ros2msg`` schema is the concatenated definition rosbag2 writes: the text of the
message's own ``.msg`` file, then, for every message type it depends on (recursively,
each once, depth first, a message's dependencies in sorted order), a line of 80 ``=``,
a line ``MSG: pkg/Name`` and that type's ``.msg`` text::

    std_msgs/Header header
    string data
    ================================================================================
    MSG: std_msgs/Header
    builtin_interfaces/Time stamp
    string frame_id
    ================================================================================
    MSG: builtin_interfaces/Time
    int32 sec
    uint32 nanosec

The ``.msg`` files come from the interface packages' ``share/<pkg>/msg/`` directories
(the PyPI wheels ship them), found with ``ament_index_python`` on ``AMENT_PREFIX_PATH``,
or under ``sys.prefix`` when that variable is not set.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import os
import re
import sys
from pathlib import Path
from typing import Any

SEPARATOR = "=" * 80

PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
    "time", "duration",  # ROS 1 builtins some definitions still parse; never files
})

# A field or constant line: a type (with an optional string bound and array suffix),
# whitespace, a name. Constants (``NAME=value``) are lines too, but of primitive types.
_FIELD = re.compile(
    r"^\s*(?P<type>[A-Za-z][A-Za-z0-9_]*(?:/[A-Za-z][A-Za-z0-9_]*){0,2})"
    r"(?:<=\d+)?(?:\[(?:<=)?\d*\])?\s+[A-Za-z_][A-Za-z0-9_]*")


class DefinitionNotFound(LookupError):
    """No ``.msg`` file for a message type (or one of its dependencies)."""


def split_type(type_name: str) -> tuple[str, str]:
    """``("std_msgs", "String")`` for ``std_msgs/msg/String`` or ``std_msgs/String``."""
    parts = type_name.strip().split("/")
    if len(parts) == 3 and parts[1] == "msg" and all(parts):
        return parts[0], parts[2]
    if len(parts) == 2 and all(parts):
        return parts[0], parts[1]
    raise ValueError(f"not a ROS 2 message type name: {type_name!r} "
                     "(expected pkg/msg/Name or pkg/Name)")


def message_class(type_name: str) -> Any:
    """The rclpy message class of ``pkg/msg/Name`` (ValueError, ImportError or
    AttributeError when it is not a message type of an installed package)."""
    package, name = split_type(type_name)
    return getattr(importlib.import_module(f"{package}.msg"), name)


def interface_class(type_name: str, kind: str) -> Any:
    """The rclpy class of ``pkg/<kind>/Name`` (``kind``: ``srv``, ``action``); errors as
    :func:`message_class`."""
    parts = type_name.strip().split("/")
    if len(parts) != 3 or parts[1] != kind or not all(parts):
        raise ValueError(f"not a ROS 2 {kind} type name: {type_name!r} (expected "
                         f"pkg/{kind}/Name)")
    return getattr(importlib.import_module(f"{parts[0]}.{kind}"), parts[2])


def _search_prefixes() -> list[Path]:
    value = os.environ.get("AMENT_PREFIX_PATH")
    if value:
        return [Path(p) for p in value.split(os.pathsep) if p]
    return [Path(sys.prefix)]


def find_msg_file(package: str, name: str) -> Path:
    """The ``share/<package>/msg/<name>.msg`` file of an installed interface package."""
    candidates: list[Path] = []
    if os.environ.get("AMENT_PREFIX_PATH"):
        try:
            from ament_index_python.packages import (
                PackageNotFoundError,
                get_package_share_directory,
            )
        except ImportError:  # pragma: no cover (the ROS wheels ship it)
            pass
        else:
            with contextlib.suppress(PackageNotFoundError, ValueError, LookupError):
                candidates.append(Path(get_package_share_directory(package)) / "msg")
    candidates.extend(prefix / "share" / package / "msg" for prefix in _search_prefixes())
    for directory in candidates:
        path = directory / f"{name}.msg"
        if path.is_file():
            return path
    raise DefinitionNotFound(
        f"no definition for {package}/msg/{name}: {name}.msg not found under "
        f"share/{package}/msg of {os.pathsep.join(str(p) for p in _search_prefixes())} "
        "(is the interface package installed, and AMENT_PREFIX_PATH set?)")


@functools.lru_cache(maxsize=512)
def _read(package: str, name: str) -> str:
    return find_msg_file(package, name).read_text(encoding="utf-8")


def _strip_comment(line: str) -> str:
    # A '#' starts a comment, except inside a string constant's value ("string X=a#b"),
    # which only a line with '=' before the '#' can have; those are constants of
    # primitive types and never name a dependency, so cutting at the first '#' is safe
    # for finding dependencies.
    return line.split("#", 1)[0]


def dependencies(package: str, text: str) -> list[str]:
    """The message types a ``.msg`` text uses, as sorted ``pkg/Name`` strings.

    Relative names (``PointField``) belong to ``package``; ``pkg/msg/Name`` is normalised
    to ``pkg/Name``. Primitive types are not dependencies.
    """
    found: set[str] = set()
    for raw_line in text.splitlines():
        line = _strip_comment(raw_line)
        if not line.strip():
            continue
        match = _FIELD.match(line)
        if match is None:
            continue
        type_name = match.group("type")
        if type_name in PRIMITIVE_TYPES:
            continue
        parts = type_name.split("/")
        if len(parts) == 1:
            found.add(f"{package}/{parts[0]}")
        elif len(parts) == 2:
            found.add(type_name)
        elif parts[1] == "msg":
            found.add(f"{parts[0]}/{parts[2]}")
        else:
            raise ValueError(f"unsupported field type {type_name!r} in a {package} message")
    return sorted(found)


def _resolve(package: str, name: str) -> tuple[str, str]:
    """(package, name) of a dependency, with ROS 1's bare ``Header`` as a fallback."""
    try:
        _read(package, name)
        return package, name
    except DefinitionNotFound:
        if name == "Header" and package != "std_msgs":
            _read("std_msgs", "Header")
            return "std_msgs", "Header"
        raise


@functools.lru_cache(maxsize=256)
def message_definition(type_name: str) -> str:
    """The concatenated ``ros2msg`` definition of ``type_name`` (e.g. ``std_msgs/msg/String``).

    Raises DefinitionNotFound when the type's ``.msg`` file (or a dependency's) is not
    installed, ValueError for a name that is not a message type.
    """
    package, name = split_type(type_name)
    root = _read(package, name)
    parts = [root]
    seen = {f"{package}/{name}"}

    def append_dependencies(pkg: str, text: str) -> None:
        for dep in dependencies(pkg, text):
            dep_pkg, dep_name = _resolve(*dep.split("/"))
            key = f"{dep_pkg}/{dep_name}"
            if key in seen:
                continue
            seen.add(key)
            dep_text = _read(dep_pkg, dep_name)
            parts.append(f"{SEPARATOR}\nMSG: {key}\n{dep_text}")
            append_dependencies(dep_pkg, dep_text)

    append_dependencies(package, root)
    out = parts[0]
    for part in parts[1:]:
        if not out.endswith("\n"):
            out += "\n"
        out += part
    return out


def schema_name(type_name: str) -> str:
    """The MCAP schema name rosbag2 uses for a type: ``pkg/msg/Name``."""
    package, name = split_type(type_name)
    return f"{package}/msg/{name}"


def clear_cache() -> None:
    """Forget definitions read so far (after installing interface packages)."""
    _read.cache_clear()
    message_definition.cache_clear()
