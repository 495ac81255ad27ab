"""The ``Capture`` handle ``with mcap_capture() as cap:`` binds, and the captures that wait
to be handed to the pytest plugin (the test that started them)."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any

_registry_lock = threading.Lock()
_unreported: list[Capture] = []


class CaptureError(RuntimeError):
    """The capture could not write its file: raised at entry when the file is already being
    written by another capture (of this process or another), at exit when writing failed
    (unless the block itself raised)."""


class Capture:
    """What ``with mcap_capture(...) as cap:`` binds.

    ``path`` is the MCAP file. ``counts`` (messages written per topic), ``topics``
    (recorded topic -> type) and ``events`` (the timeline so far) are live while the
    block is open and final after it; ``finished`` is True once the file is complete.
    The ``note_*``, ``add_*``, ``fail`` and ``mark_finished`` methods are the capture's
    own (its recorder, writer and timeline fill the handle), not for tests.
    """

    def __init__(self, path: Path, session_id: str, test_id: str | None) -> None:
        self.path = path
        self.session_id = session_id
        self.test_id = test_id
        self.started_at: float | None = None
        self.stopped_at: float | None = None
        self.finished = False
        self.error: str | None = None
        self.recorder_node = ""
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._topics: dict[str, str] = {}
        self._skipped: dict[str, str] = {}
        self._counts: dict[str, int] = {}
        self._events: list[dict[str, Any]] = []
        self._seeds: list[int] = []

    @property
    def topics(self) -> dict[str, str]:
        """Recorded topics and their types (``std_msgs/msg/String``)."""
        with self._lock:
            return dict(self._topics)

    @property
    def skipped(self) -> dict[str, str]:
        """Topics that could not be recorded, and why (e.g. no message definition)."""
        with self._lock:
            return dict(self._skipped)

    @property
    def counts(self) -> dict[str, int]:
        """Messages written to the file per topic (``/faultplane/events`` included)."""
        with self._lock:
            return dict(self._counts)

    def count(self, topic: str) -> int:
        """Messages written so far on ``topic``."""
        with self._lock:
            return self._counts.get(topic, 0)

    @property
    def events(self) -> list[dict[str, Any]]:
        """The timeline events recorded so far, as written to ``/faultplane/events``."""
        with self._lock:
            return list(self._events)

    @property
    def seeds(self) -> list[int]:
        """The seeds of the faults seen during the capture, in order of appearance."""
        with self._lock:
            return list(self._seeds)

    def wait_for(self, topic: str, count: int = 1, timeout: float = 10.0) -> bool:
        """Wait until at least ``count`` messages of ``topic`` are written; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._counts.get(topic, 0) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.finished or self.error is not None:
                    return self._counts.get(topic, 0) >= count
                self._cond.wait(remaining)
            return True

    def __repr__(self) -> str:
        state = "finished" if self.finished else "recording"
        return f"<Capture {self.path} {state} topics={sorted(self.topics)}>"

    # -- filled by the capture's parts
    def note_topic(self, topic: str, type_name: str) -> None:
        with self._lock:
            self._topics[topic] = type_name

    def note_skipped(self, topic: str, reason: str) -> None:
        with self._lock:
            self._skipped[topic] = reason

    def is_skipped(self, topic: str) -> bool:
        with self._lock:
            return topic in self._skipped

    def fail(self, error: str) -> None:
        with self._cond:
            if self.error is None:
                self.error = error
            self._cond.notify_all()

    def set_final_counts(self, stopped: dict[str, Any], events_topic: str) -> None:
        """Put the file's final counts, ``stopped`` itself included, into it."""
        with self._lock:
            counts = dict(self._counts)
            counts[events_topic] = counts.get(events_topic, 0) + 1
            stopped["counts"] = counts

    def add_count(self, topic: str) -> None:
        with self._cond:
            self._counts[topic] = self._counts.get(topic, 0) + 1
            self._cond.notify_all()

    def add_event(self, record: dict[str, Any]) -> None:
        with self._lock:
            self._events.append(record)
            seed = record.get("seed")
            if isinstance(seed, int) and not isinstance(seed, bool) and \
                    seed not in self._seeds:
                self._seeds.append(seed)

    def mark_finished(self, errors: list[str]) -> None:
        """The file is complete (no ``errors``), or the first of them is the error."""
        with self._cond:
            self.finished = not errors
            if errors and self.error is None:
                self.error = errors[0]
            self._cond.notify_all()


# ---------------------------------------------------------------------- pytest glue


def current_test_id() -> str | None:
    """The pytest node id of the running test (from ``PYTEST_CURRENT_TEST``), or None."""
    value = os.environ.get("PYTEST_CURRENT_TEST")
    if not value:
        return None
    return value.rsplit(" (", 1)[0] if value.endswith(")") else value


def hold_for_test(capture: Capture) -> None:
    """Keep ``capture`` until the pytest plugin takes it (its test's report)."""
    with _registry_lock:
        _unreported.append(capture)


def take_all_captures() -> list[Capture]:
    """Every capture not handed out yet (their tests never reported: an interruption)."""
    with _registry_lock:
        mine = list(_unreported)
        _unreported.clear()
    return mine


def has_captures(test_id: str) -> bool:
    """Whether captures started under ``test_id`` wait to be handed out."""
    with _registry_lock:
        return any(c.test_id == test_id for c in _unreported)


def take_captures(test_id: str) -> list[Capture]:
    """Captures started under ``test_id`` not handed out yet (for the pytest plugin)."""
    with _registry_lock:
        mine = [c for c in _unreported if c.test_id == test_id]
        _unreported[:] = [c for c in _unreported if c.test_id != test_id]
    return mine
