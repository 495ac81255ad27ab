"""The capture's timeline: the ``/faultplane/events`` channel, the JSON schema of each
event's JSON text (the ``json`` field of its ``FaultEvent``, see :mod:`.event_msg`), and
the :class:`Timeline` that numbers the events and queues them for the writer."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from ..events import EVENT_NAMES, CaptureStopped, Event
from .handle import Capture

log = logging.getLogger("faultplane.capture")

EVENTS_TOPIC = "/faultplane/events"

# The JSON schema of an event's JSON text (draft 2020-12). Every event has ``event``, ``time`` and
# ``seq``; the other properties depend on the event (see docs/capture.md).
EVENT_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "https://faultplane.dev/schemas/event.json",
    "title": "faultplane/Event",
    "description": "One event of a faultplane run's timeline.",
    "type": "object",
    "required": ["event", "time", "seq"],
    "properties": {
        "event": {"type": "string", "description": ", ".join(EVENT_NAMES) + ", ..."},
        "time": {"type": "number", "description": "unix time of the event, seconds"},
        "seq": {"type": "integer", "description": "order of the event in this capture"},
        "fault_id": {"type": "string"},
        "kind": {"type": "string", "description": "drop, delay, corrupt, kill, ..."},
        "topic": {"type": "string"},
        "params": {"type": "object"},
        "seed": {"type": ["integer", "null"]},
        "placement": {"type": "string", "enum": ["publisher", "subscriber"]},
        "agents": {"type": "array", "items": {"type": "string"}},
        "requested_at": {"type": "number"},
        "counters": {"type": "object", "additionalProperties": {"type": "integer"}},
        "agent": {"type": "string"},
        "pid": {"type": "integer"},
        "nodes": {"type": "array", "items": {"type": "string"}},
        "node": {"type": "string"},
        "name": {"type": "string"},
        "returncode": {"type": ["integer", "null"]},
        "error": {"type": "string"},
    },
    "additionalProperties": True,
}


class Timeline:
    """Numbers the capture's events (``seq``) in the order they come, fills in what a
    fault's earlier events said (``fault_removed`` lacks ``params`` and ``seed``), and
    hands each record to the handle and to ``put`` (the writer's queue), in seq order;
    nothing after ``capture_stopped``."""

    def __init__(self, capture: Capture, put: Callable[[tuple[Any, ...]], None]) -> None:
        self._capture = capture
        self._put = put
        self._seq = 0
        self._lock = threading.Lock()
        self._closed = False
        self._fault_info: dict[str, dict[str, Any]] = {}

    def record(self, event: Event) -> None:
        with self._lock:  # queued in seq order; nothing after capture_stopped
            if self._closed:
                log.debug("faultplane capture: %s after capture_stopped, not recorded",
                          event.event_name)
                return
            self._closed = isinstance(event, CaptureStopped)
            self._seq += 1
            record = self._enrich(event.to_dict(), self._seq)
            self._capture.add_event(record)
            self._put(("event", record))

    def _enrich(self, record: dict[str, Any], seq: int) -> dict[str, Any]:
        if not isinstance(record.get("time"), int | float):
            record["time"] = time.time()
        record["seq"] = seq
        fault_id = record.get("fault_id")
        params = record.get("params")
        if isinstance(fault_id, str):
            known = self._fault_info.setdefault(fault_id, {})
            if isinstance(params, dict):
                known["params"] = params
            for key in ("kind", "topic", "placement"):
                if key in record:
                    known[key] = record[key]
            for key, value in known.items():  # e.g. fault_removed lacks params and seed
                record.setdefault(key, value)
        params = record.get("params")
        if "seed" not in record and isinstance(params, dict) and "seed" in params:
            record["seed"] = params["seed"]
        return record
