"""corrupt_topic: run a mutator on every message of a topic, in the publishing process."""

from __future__ import annotations

import base64
import os
import sys
import sysconfig
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from faultplane_agent import rules
from faultplane_agent.rules import ON_ERROR_DROP

from ..coordinator import Coordinator
from ..names import validate_topic_name
from .block import FaultBlock
from .corrupt_fields import fields_block

_INSTALLED_ROOTS = tuple(os.path.realpath(p) for p in {
    sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"],
    sysconfig.get_paths()["stdlib"]})


def _ship(mutator: Callable[[Any], Any]) -> str:
    """Pickle ``mutator`` by value (cloudpickle) for the agents, or raise TypeError."""
    import cloudpickle

    module = sys.modules.get(getattr(mutator, "__module__", "") or "")
    by_value = False
    path = os.path.realpath(getattr(module, "__file__", "") or "") if module else ""
    # A function from a test file must travel by value: agents cannot import the test.
    if module is not None and module.__name__ != "__main__" and path and \
            not path.startswith(_INSTALLED_ROOTS):
        cloudpickle.register_pickle_by_value(module)
        by_value = True
    try:
        blob = cloudpickle.dumps(mutator)
    except Exception as exc:
        raise TypeError(f"mutator cannot be shipped to the node processes (not picklable "
                        f"by cloudpickle): {exc}") from exc
    finally:
        if by_value and module is not None:
            cloudpickle.unregister_pickle_by_value(module)
    return base64.b64encode(blob).decode("ascii")


def corrupt_params(kind: str, mutator: Callable[[Any], Any],
                   on_error: str) -> tuple[dict[str, Any], str]:
    """A corrupt's checked parameters (for ``kind``'s rulebook) and its shipped mutator."""
    if not callable(mutator):
        raise TypeError(f"mutator must be callable, got {type(mutator).__name__}")
    name = getattr(mutator, "__qualname__", repr(mutator))
    params = {"mutator": name, "on_error": on_error}
    rules.check_params(kind, params)
    return params, _ship(mutator)


def corrupt_topic(topic: str, mutator: Callable[[Any], Any] | None = None, *,
                  fields: Mapping[str, Any] | None = None, seed: int | None = None,
                  on_error: str = ON_ERROR_DROP,
                  nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                  coordinator: Coordinator | None = None) -> FaultBlock:
    """Apply ``mutator``, or the declarative edits ``fields``, to every message on
    ``topic``, between publisher and subscribers (exactly one of the two).

    ``fields`` maps a dotted field path (``"header.frame_id"``, ``"pose.position.x"``;
    an array or sequence of numbers: every element) to ``faultplane.NAN``,
    ``faultplane.noise(sigma=, mean=0.0)`` (a gaussian draw added, from ``seed``:
    random if None, on ``handle.seed``), or a number, string or bool replacing it. The
    edits are data, so native processes (rmw_faultplane) apply them too; the paths and
    values are checked against the topic's type at entry (ValueError naming the bad
    one, nothing installed). ``on_error`` applies to a node whose message type lacks a
    path. ``seed`` is for ``fields`` only.

    The mutator receives a deserialised copy of the message (the node's own object is
    never touched, even when the node reuses it) and must return a message of the same
    type (it may mutate the copy in place and return it). It is shipped by value
    (cloudpickle) inside a command signed with the run's secret, so lambdas and closures
    from the test file work.

    If it raises (or returns another type), ``on_error`` decides what the node sees:
    ``"drop"`` (default): that message is not published (or, at subscriber placement,
    not delivered) and the node goes on; ``"raise_in_node"``: the exception propagates in
    the node's ``publish()`` (or subscription callback), which ends a node that does not
    catch it. Either way the test gets ``RemoteMutatorError``, with the remote traceback,
    at its first ``handle.counters`` / ``.read_counters()`` / ``.placement`` / ``.active``
    / ``.check()`` after the error reached the coordinator, and at the latest at block
    exit (once per block).

    Raises TypeError (not callable, not picklable; both or neither of mutator and
    fields), ValueError (bad topic, unknown ``on_error``, a bad field path or value),
    FaultLimitError (more than 4 corrupt blocks of either form) at entry, nothing
    installed.
    """
    validate_topic_name(topic)
    if fields is not None and mutator is None:
        return fields_block(topic, fields, seed, on_error, nodes=nodes, pids=pids,
                            coordinator=coordinator)
    if fields is not None:
        raise TypeError("corrupt_topic takes exactly one of mutator and fields=")
    if mutator is None:
        raise TypeError("mutator must be callable, got NoneType (or give fields= for "
                        "declarative edits)")
    if seed is not None:
        raise TypeError("seed= is for fields= (a mutator draws its own randomness)")
    params, blob = corrupt_params("corrupt", mutator, on_error)
    return FaultBlock("corrupt", topic, params,
                      coordinator=coordinator, nodes=nodes, pids=pids,
                      mutator_blob=blob)
