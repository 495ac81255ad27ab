"""Node names from a command line: ``--ros-args`` remaps, namespaces, the executable.

:func:`node_names_from_cmdline` reads the node names a command line gives its process
(``--ros-args -r __node:=NAME``, ``--remap``, node-specific ``old:__node:=NAME``,
``__ns:=``, the legacy bare ``__node:=``, and the executable name as a last resort).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..graph import fully_qualified
from ..names import validate_node_name

log = logging.getLogger("faultplane.kill")

# ROS arguments (inside --ros-args) that take a value which is not a remap rule.
_ROS_OPTIONS_WITH_VALUE = frozenset({
    "-p", "--param", "--params-file", "-e", "--enclave", "--log-level",
    "--log-config-file", "--log-file-name",
})
_REMAP_OPTIONS = frozenset({"-r", "--remap"})
_NODE_KEYS = frozenset({"__node", "__name"})  # __name: the deprecated alias
_NS_KEY = "__ns"
_PYTHON = re.compile(r"python[0-9.]*\Z")
# Interpreter options that take a value (python -W x script.py).
_PYTHON_OPTIONS_WITH_VALUE = frozenset({"-W", "-X", "-Q"})


# ---------------------------------------------------------------------- command lines
@dataclass(frozen=True)
class Remap:
    """One remap rule of a command line: ``[node:]key:=value``."""

    node: str | None
    key: str
    value: str


@dataclass(frozen=True)
class CmdlineNames:
    """The fully-qualified node names a command line gives its process.

    ``explicit``: named by a ``__node`` remap. ``implicit``: the executable's name (with
    the ``__ns`` remap applied), used only when the command line has no ``__node`` remap:
    weak evidence, consulted only when no process names the node explicitly.
    """

    explicit: frozenset[str] = frozenset()
    implicit: frozenset[str] = frozenset()

    def __contains__(self, name: object) -> bool:
        return name in self.explicit or name in self.implicit


def _parse_remap(rule: str) -> Remap | None:
    if ":=" not in rule:
        return None
    lhs, value = rule.split(":=", 1)
    node: str | None = None
    if ":" in lhs and "://" not in lhs:
        node, lhs = lhs.split(":", 1)
    return Remap(node=node or None, key=lhs, value=value)


def ros_remaps(argv: Sequence[str]) -> list[Remap]:
    """The remap rules of ``argv``, in order.

    Rules are read after ``-r``/``--remap`` inside ``--ros-args`` sections (a ``--`` ends
    a section), and also as bare ``__node:=``/``__name:=``/``__ns:=`` tokens: inside a
    section, or anywhere in a command line without ``--ros-args`` (the older syntax some
    launchers and scripts still produce).
    """
    rules: list[Remap] = []
    in_ros_args = False
    tokens = list(argv)
    legacy = "--ros-args" not in tokens
    i = 0
    while i < len(tokens):
        token = tokens[i]
        if token == "--ros-args":
            in_ros_args = True
        elif token == "--" and in_ros_args:
            in_ros_args = False
        elif in_ros_args and token in _REMAP_OPTIONS:
            if i + 1 < len(tokens):
                rule = _parse_remap(tokens[i + 1])
                if rule is not None:
                    rules.append(rule)
            i += 1
        elif in_ros_args and token in _ROS_OPTIONS_WITH_VALUE:
            i += 1
        elif in_ros_args or legacy:
            rule = _parse_remap(token)
            if rule is not None and (rule.key in _NODE_KEYS or rule.key == _NS_KEY):
                rules.append(rule)
        i += 1
    return rules


def executable_name(argv: Sequence[str]) -> str | None:
    """The name a process is known by: its program, or for Python its script or module.

    ``/opt/ros/jazzy/lib/pkg/planner_server`` -> ``planner_server``; ``python3 -u
    talker.py`` -> ``talker``; ``python -m pkg.talker`` -> ``talker``; ``python -c ...``
    -> None.
    """
    if not argv:
        return None
    program = Path(argv[0]).name
    if not _PYTHON.match(program):
        return program.removesuffix(".py") or None
    i = 1
    while i < len(argv):
        arg = argv[i]
        if arg == "-m":
            return argv[i + 1].rsplit(".", 1)[-1] if i + 1 < len(argv) else None
        if arg.startswith("-m") and len(arg) > 2:
            return arg[2:].rsplit(".", 1)[-1]
        if arg == "-c" or arg.startswith("-c"):
            return None
        if arg in _PYTHON_OPTIONS_WITH_VALUE:
            i += 2
            continue
        if arg == "-":
            return None  # the script comes from stdin
        if not arg.startswith("-"):
            return Path(arg).name.removesuffix(".py") or None
        i += 1
    return None


def _namespace(value: str) -> str:
    value = value.strip()
    if not value.startswith("/"):
        value = "/" + value
    return value.rstrip("/")


def _valid(name: str) -> str | None:
    try:
        return validate_node_name(name)
    except (TypeError, ValueError):
        return None


def node_names_from_cmdline(argv: Sequence[str]) -> CmdlineNames:
    """The fully-qualified node names ``argv`` gives its process (see :class:`CmdlineNames`).

    As in rcl, the first matching rule wins: a node-specific rule (``talker:__node:=x``)
    names the node it targets, a global ``__node:=x`` names every other node; ``__ns``
    rules (global or node-specific) give the namespace, default ``/``.
    """
    rules = ros_remaps(argv)
    global_ns: str | None = None
    node_ns: dict[str, str] = {}
    for rule in rules:
        if rule.key != _NS_KEY:
            continue
        if rule.node is None:
            if global_ns is None:
                global_ns = _namespace(rule.value)
        else:
            node_ns.setdefault(rule.node, _namespace(rule.value))
    explicit: set[str] = set()
    seen_targets: set[str | None] = set()
    for rule in rules:
        if rule.key not in _NODE_KEYS or rule.node in seen_targets or not rule.value:
            continue
        seen_targets.add(rule.node)
        ns = node_ns.get(rule.node, global_ns) if rule.node is not None else global_ns
        name = _valid(fully_qualified(rule.value, ns or ""))
        if name is not None:
            explicit.add(name)
    implicit: set[str] = set()
    if not explicit:
        exe = executable_name(argv)
        if exe:
            name = _valid(fully_qualified(exe, global_ns or ""))
            if name is not None:
                implicit.add(name)
    return CmdlineNames(frozenset(explicit), frozenset(implicit))
