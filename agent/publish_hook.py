"""The per-publisher ``publish`` hook, what it calls, and the startup gate.

Every publisher gets an instance-level ``publish`` that numbers the message, hands it to
the publish tap if a capture taps the stream (before any fault), then to its entry's
interceptor (the topic's chain, or the startup gate) if there is one, else calls the
original at once: that is the whole idle cost.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from .registry import PublisherEntry

PublishTap = Callable[[PublisherEntry, int, Any], None]


class PublishHooks:
    """What every publish hook of one agent reads on each publish.

    ``tap`` is set by the agent's ``Tap`` while a capture taps the published stream
    (before the faults), else None.
    """

    def __init__(self) -> None:
        self.tap: PublishTap | None = None


def attach_publisher(publisher: Any, entry: PublisherEntry, hooks: PublishHooks) -> None:
    """Give ``publisher`` its numbered ``publish`` (an instance attribute; idempotent)."""
    if "publish" in vars(publisher):
        return
    original = type(publisher).publish.__get__(publisher)
    next_seq = entry.next_seq

    def publish(msg: Any) -> None:
        seq = next_seq()
        tap = hooks.tap
        if tap is not None:
            tap(entry, seq, msg)
        chain = entry.interceptor
        if chain is None:
            return original(msg)  # type: ignore[no-any-return]
        return chain.on_publish(entry, seq, msg, original)  # type: ignore[no-any-return]

    publish.__doc__ = original.__doc__
    publish.__faultplane__ = True  # type: ignore[attr-defined]
    publisher.publish = publish


def detach_publisher(publisher: Any) -> None:
    """Restore the class's ``publish`` on ``publisher``."""
    bound = vars(publisher).get("publish")
    if bound is not None and getattr(bound, "__faultplane__", False):
        del publisher.publish


class StartupGate:
    """Holds a new process's first publishes until the agent has synced the fault set.

    A process that starts while a fault block is open should not get messages through
    unfaulted before its agent learnt of the block. Each new publisher starts behind
    this gate; it waits at most until ``deadline`` (so a process whose coordinator is
    unreachable is delayed once, boundedly), then gets out of the way for good. The
    executor's takes (subscriptions, service requests and responses) and a client's
    calls wait on the same gate (``Agent.before_take``).
    """

    def __init__(self, synced: threading.Event, deadline: float) -> None:
        self.synced = synced
        self.deadline = deadline

    @property
    def is_open(self) -> bool:
        """Synced, or past the deadline: nothing waits here any more."""
        return self.synced.is_set() or time.monotonic() >= self.deadline

    def wait(self) -> None:
        """Until the agent has synced, at most until the deadline."""
        if self.synced.is_set():
            return
        remaining = self.deadline - time.monotonic()
        if remaining > 0:
            self.synced.wait(remaining)

    def on_publish(self, entry: PublisherEntry, seq: int, msg: Any,
                   publish: Callable[[Any], None]) -> None:
        self.wait()
        current = entry.interceptor
        if current is self:
            entry.interceptor = None
            publish(msg)
            return
        if current is None:
            publish(msg)
            return
        current.on_publish(entry, seq, msg, publish)
