"""What a report shows, read from a capture file: each channel's arrival times, the fault
blocks (bands), the kill/pause/respawn markers, the measured reactions and recoveries,
the requirement verdicts, and the run's identity."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from faultplane_agent import protocol

from ..capture import EVENTS_TOPIC, METADATA_NAME
from ..capture_inspect import (
    CaptureFileError,
    CaptureInfo,
    describe_event,
    fault_text,
    inspect_capture,
    iter_capture_messages,
)


class ReportError(ValueError):
    """The file cannot be reported on: missing, not MCAP, not finished, not a capture.
    The message names the file."""


# The timeline events a report draws as markers, and their short labels.
MARKER_EVENTS: dict[str, str] = {
    "node_kill": "kill", "node_exit": "exit", "node_respawn": "respawn",
    "node_pause": "pause", "node_resume": "resume",
}
# The measurement events (emitted by faultplane.reaction / faultplane.recovery).
MEASUREMENT_EVENTS = ("reaction", "recovery")


@dataclass
class TopicSeries:
    """One channel: its arrival (log) times, seconds since the run's origin."""

    topic: str
    type: str
    times: np.ndarray[Any, np.dtype[np.float64]]

    @property
    def messages(self) -> int:
        return int(self.times.size)


@dataclass
class FaultBand:
    """One fault block: from its install (every agent acknowledged) to its removal."""

    id: str
    fault_id: str
    kind: str
    topic: str
    label: str  # kind, topic and parameters, as `capture info` says them
    params: dict[str, Any]
    seed: int | None
    placement: str
    start: float  # seconds since the origin
    end: float
    open_at_end: bool  # still installed when the capture stopped
    counters: dict[str, int] = field(default_factory=dict)


@dataclass
class Marker:
    """A kill, exit, respawn, pause or resume, at its time."""

    id: str
    event: str
    label: str
    time: float
    detail: str


@dataclass
class Measurement:
    """A measured reaction (from a fault block's entry) or recovery (from its exit)."""

    id: str
    event: str  # "reaction" or "recovery"
    fault_id: str
    kind: str
    topic: str
    predicate: str
    seconds: float | None  # None: never within `within`
    within: float | None
    ok: bool
    requirement: str | None
    detail: str
    at: float | None  # when the predicate held, seconds since the origin (None: unknown)


@dataclass
class TestOutcome:
    """What the pytest plugin knows of the test that made the capture."""

    __test__: ClassVar[bool] = False  # not a pytest test class

    nodeid: str
    outcome: str  # "passed", "failed" or "skipped"
    requirements: list[str] = field(default_factory=list)
    message: str = ""


@dataclass
class Verdict:
    requirement: str
    verdict: str  # "passed", "failed", "skipped" or "not measured"
    evidence: list[str]


@dataclass
class RunData:
    path: Path
    origin: float  # unix time of the capture's start: time 0 of every plot
    duration: float
    topics: list[TopicSeries]
    bands: list[FaultBand]
    markers: list[Marker]
    measurements: list[Measurement]
    events: list[dict[str, Any]]
    metadata: dict[str, str]  # the capture's `faultplane` record
    info: CaptureInfo

    def verdicts(self, test: TestOutcome | None) -> list[Verdict]:
        """One verdict per requirement (the test's marker, then those the measurements
        name): failed if the test failed or one of its measurements is not ok."""
        names = list(test.requirements) if test is not None else []
        for m in self.measurements:
            if m.requirement and m.requirement not in names:
                names.append(m.requirement)
        out = []
        for name in names:
            mine = [m for m in self.measurements if m.requirement == name]
            evidence = [measurement_text(m) for m in mine]
            if test is not None:
                verdict = test.outcome
                if verdict == "passed" and not all(m.ok for m in mine):
                    verdict = "failed"
                if test.outcome == "failed" and test.message:
                    evidence.append(f"test failed: {test.message}")
            elif not mine:
                verdict = "not measured"
            else:
                verdict = "passed" if all(m.ok for m in mine) and \
                    self.metadata.get("outcome", "ok") == "ok" else "failed"
            out.append(Verdict(name, verdict, evidence))
        return out

    def identity(self) -> dict[str, str]:
        """The run's identity: who and what made it (from the capture's metadata)."""
        meta = self.metadata
        seeds = [f"{b.kind} {b.topic}: {b.seed}" for b in self.bands if b.seed is not None]
        return {
            "capture": str(self.path),
            "test": meta.get("test_id", "") or "-",
            "started": meta.get("started_at", "") or "-",
            "duration": f"{self.duration:.3f} s",
            "seeds": "; ".join(seeds) or "-",
            "git commit": meta.get("git_commit", "") or "unknown",
            "faultplane": meta.get("faultplane_version", "") or "unknown",
            "rclpy": meta.get("rclpy_version", "") or "unknown",
            "zenoh": meta.get("zenoh_version", "") or "unknown",
            "python": meta.get("python_version", "") or "unknown",
            "host": meta.get("host", "") or "-",
            "session": meta.get("session_id", "") or "-",
            "capture outcome": meta.get("outcome", "") or "-",
        }

    def to_json(self, test: TestOutcome | None) -> dict[str, Any]:
        """The page's own data (its ``faultplane-report-data`` script block)."""
        return {
            "version": 1,
            "capture": str(self.path),
            "origin": self.origin,
            "duration": self.duration,
            "test": asdict(test) if test is not None else None,
            "topics": [{"topic": t.topic, "type": t.type, "messages": t.messages}
                       for t in self.topics],
            "bands": [asdict(b) for b in self.bands],
            "markers": [asdict(m) for m in self.markers],
            "measurements": [asdict(m) for m in self.measurements],
            "verdicts": [asdict(v) for v in self.verdicts(test)],
            "identity": self.identity(),
        }


def measurement_text(m: Measurement) -> str:
    """``reaction /cmd_vel: 0.210 s (within 0.5 s) ok``."""
    took = "never" if m.seconds is None else f"{m.seconds:.3f} s"
    within = "" if m.within is None else f" (within {m.within:g} s)"
    return f"{m.event} {m.topic}: {took}{within} {'ok' if m.ok else 'FAILED'}"


# ---------------------------------------------------------------------- reading


def load_run(path: str | os.PathLike[str]) -> RunData:
    """Read a finished capture. Raises :class:`ReportError` naming the file if it is
    missing, not MCAP, not finished (its writer was killed) or not a faultplane
    capture (no timeline)."""
    target = Path(path)
    try:
        info = inspect_capture(target)
    except CaptureFileError as exc:
        raise ReportError(str(exc)) from None
    if not info.finished:
        raise ReportError(
            f"{target} is not finished (its writer did not close it"
            + (f": {info.damage}" if info.damage else "")
            + f"); `faultplane capture recover {target} OUT.mcap` writes a finished copy "
              "to report on")
    if info.channel(EVENTS_TOPIC) is None:
        raise ReportError(
            f"{target} is not a faultplane capture: it has no {EVENTS_TOPIC} timeline "
            f"(channels: {', '.join(c.topic for c in info.channels) or 'none'})")
    events = info.events
    origin = _first_time(events, "capture_started")
    if origin is None:
        origin = (info.start_ns or 0) / 1e9
    stopped = _first_time(events, "capture_stopped")
    end = stopped if stopped is not None else (info.end_ns or 0) / 1e9
    duration = max(end - origin, 1e-3)
    metadata = dict(info.metadata.get(METADATA_NAME, {}))
    bands = _bands(events, origin, duration)
    # The faulted topics first (in the order of their first fault), then the others.
    faulted = list(dict.fromkeys(b.topic for b in bands))
    topics = sorted(_series(target, info, origin),
                    key=lambda t: faulted.index(t.topic) if t.topic in faulted else
                    len(faulted))
    return RunData(path=target, origin=origin, duration=duration, topics=topics, bands=bands,
                   markers=_markers(events, origin),
                   measurements=_measurements(events, bands, origin),
                   events=events, metadata=metadata, info=info)


def _first_time(events: list[dict[str, Any]], name: str) -> float | None:
    return next((float(e["time"]) for e in events
                 if e.get("event") == name and isinstance(e.get("time"), int | float)), None)


def _series(path: Path, info: CaptureInfo, origin: float) -> list[TopicSeries]:
    channels = [c for c in info.channels if c.topic != EVENTS_TOPIC]
    stamps: dict[str, list[int]] = {c.topic: [] for c in channels}
    for captured in iter_capture_messages(path, list(stamps)):
        stamps[captured.topic].append(captured.message.log_time)
    out: list[TopicSeries] = []
    for c in channels:
        times = np.sort(np.asarray(stamps[c.topic], dtype=np.int64)) / 1e9 - origin
        out.append(TopicSeries(c.topic, c.schema or "?", times.astype(np.float64)))
    return out


def _bands(events: list[dict[str, Any]], origin: float, duration: float) -> list[FaultBand]:
    open_bands: dict[str, FaultBand] = {}
    bands: list[FaultBand] = []
    for e in events:
        name, fault_id = e.get("event"), e.get("fault_id")
        if not isinstance(fault_id, str):
            continue
        at = min(max(float(e.get("time", origin)) - origin, 0.0), duration)
        if name in ("fault_installed", "fault_active") and fault_id not in open_bands:
            params = {k: v for k, v in (e.get("params") or {}).items()
                      if k not in protocol.INTERNAL_PARAMS}
            seed = e.get("seed")
            band = FaultBand(
                id=f"band-{len(bands)}", fault_id=fault_id, kind=str(e.get("kind", "?")),
                topic=str(e.get("topic", "?")), label=fault_text(e), params=params,
                seed=seed if isinstance(seed, int) and not isinstance(seed, bool) else None,
                placement=str(e.get("placement", "")),
                start=0.0 if name == "fault_active" else at, end=duration, open_at_end=True)
            open_bands[fault_id] = band
            bands.append(band)
        elif name == "fault_removed" and fault_id in open_bands:
            band = open_bands.pop(fault_id)
            band.end, band.open_at_end = at, False
            counters = e.get("counters")
            if isinstance(counters, dict):
                band.counters = {str(k): int(v) for k, v in counters.items()
                                 if isinstance(v, int)}
    return bands


def _markers(events: list[dict[str, Any]], origin: float) -> list[Marker]:
    markers: list[Marker] = []
    for e in events:
        short = MARKER_EVENTS.get(str(e.get("event")))
        if short is None or not isinstance(e.get("time"), int | float):
            continue
        markers.append(Marker(id=f"marker-{len(markers)}", event=str(e["event"]),
                              label=f"{short} {e.get('name', '')}".strip(),
                              time=float(e["time"]) - origin, detail=describe_event(e)))
    return markers


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def _measurements(events: list[dict[str, Any]], bands: list[FaultBand],
                  origin: float) -> list[Measurement]:
    by_fault = {b.fault_id: b for b in bands}
    out: list[Measurement] = []
    for e in events:
        name = e.get("event")
        if name not in MEASUREMENT_EVENTS:
            continue
        fault_id = str(e.get("fault_id") or "")
        seconds = _number(e.get("seconds"))
        band = by_fault.get(fault_id)
        at = None
        if band is not None and seconds is not None:
            at = (band.start if name == "reaction" else band.end) + seconds
        requirement = e.get("requirement")
        detail = e.get("detail")
        out.append(Measurement(
            id=f"measure-{len(out)}", event=str(name), fault_id=fault_id,
            kind=str(e.get("kind") or (band.kind if band else "")),
            topic=str(e.get("topic") or ""), predicate=str(e.get("predicate") or ""),
            seconds=seconds, within=_number(e.get("within")), ok=e.get("ok") is True,
            requirement=str(requirement) if requirement else None,
            detail=detail if isinstance(detail, str) else json.dumps(detail, default=str)
            if detail is not None else "", at=at))
    return out
