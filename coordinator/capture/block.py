"""The ``with`` block :func:`mcap_capture` returns: it puts the capture's parts together
(writer, timeline, recorder, tap) and takes them apart at exit, however it exits."""

from __future__ import annotations

import itertools
import json
import logging
import os
import re
import socket
import tempfile
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType

from faultplane_agent import __version__

from ..block_lifecycle import RunBlock
from ..coordinator import Coordinator
from ..events import (
    AgentJoined,
    AgentPresent,
    CaptureStarted,
    CaptureStopped,
    Event,
    FaultActive,
)
from ..names import validate_topic_name
from .handle import Capture, CaptureError, current_test_id, hold_for_test
from .identity import run_identity
from .recorder import MATCH_TIMEOUT_S, QOS_DEPTH, RECORDER_NODE_PREFIX, Recorder
from .tap import TapReceiver
from .timeline import Timeline
from .writer import COMPRESSIONS, CaptureWriter

log = logging.getLogger("faultplane.capture")

_counter = itertools.count(1)


class CaptureBlock(RunBlock):
    """The ``with`` block :func:`mcap_capture` returns (entered once)."""

    what = "capture"

    def __init__(self, path: str | os.PathLike[str] | None, topics: Iterable[str] | None, *,
                 coordinator: Coordinator | None, include_published: bool, qos_depth: int,
                 compression: str, match_timeout: float) -> None:
        if isinstance(topics, str):
            raise TypeError("topics must be a list of topic names, not a str")
        self._topics = None if topics is None else [validate_topic_name(t) for t in topics]
        if isinstance(qos_depth, bool) or not isinstance(qos_depth, int) or qos_depth < 1:
            raise ValueError(f"qos_depth must be a positive int, got {qos_depth!r}")
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        if not match_timeout >= 0:
            raise ValueError(f"match_timeout must be >= 0, got {match_timeout!r}")
        if not isinstance(include_published, bool):
            raise TypeError("include_published must be a bool")
        super().__init__(coordinator)
        self._include_published = include_published
        self._requested_path = Path(path) if path is not None else None
        self._qos_depth = qos_depth
        self._compression = compression
        self._match_timeout = match_timeout
        self._stop = threading.Event()
        self._writer: CaptureWriter | None = None
        self._timeline: Timeline | None = None
        self._recorder: Recorder | None = None
        self._tap: TapReceiver | None = None
        self.capture: Capture | None = None

    # ------------------------------------------------------------------ entry
    def __enter__(self) -> Capture:
        coord = self.enter_once()
        test_id = current_test_id()
        path = self._requested_path or _default_path(coord, test_id)
        path.parent.mkdir(parents=True, exist_ok=True)
        cap = self.capture = Capture(path, coord.session_id, test_id)
        writer = self._writer = CaptureWriter(cap, compression=self._compression)
        timeline = self._timeline = Timeline(cap, writer.put)
        recorder = self._recorder = Recorder(
            cap, topics=self._topics, qos_depth=self._qos_depth,
            match_timeout=self._match_timeout, put=writer.put, record=timeline.record,
            stop=self._stop)
        if self._include_published:
            self._tap = TapReceiver(coord, cap, topics=self._topics, put=writer.put,
                                    record=timeline.record, skip=recorder.skip,
                                    stop=self._stop)
        try:
            writer.open()
            cap.started_at = time.time()
            self.listen()
            self._write_start_events(coord)
            writer.start()
            recorder.start(coord.graph.node.context,
                           f"{RECORDER_NODE_PREFIX}_{coord.session_id}_{next(_counter)}")
            if self._tap is not None:
                self._tap.start()
        except BaseException:
            self._close(None)
            raise
        if test_id is not None:
            hold_for_test(cap)
        log.info("faultplane: capturing to %s", path)
        return cap

    def _write_start_events(self, coord: Coordinator) -> None:
        assert self.capture is not None and self._timeline is not None
        record = self._timeline.record
        now = time.time()
        active = coord.active_faults()
        record(CaptureStarted(time=now, path=str(self.capture.path), session=coord.session_id,
                              test_id=self.capture.test_id, topics=self._topics,
                              active_faults=len(active)))
        for spec in active:  # faults opened before the capture: their seeds matter too
            record(FaultActive(time=now, fault_id=spec.fault_id, kind=spec.kind,
                               topic=spec.topic, params=dict(spec.params),
                               placement=spec.placement))
        for agent in coord.agents():
            record(AgentPresent(time=now, agent=agent.agent_id, pid=agent.pid,
                                nodes=list(agent.nodes)))

    def on_event(self, event: Event) -> None:
        assert self._timeline is not None
        self._timeline.record(event)
        if self._tap is not None and isinstance(event, AgentJoined) and \
                not self._stop.is_set():
            self._tap.add_agent(event.agent)  # a process that joins gets the tap too

    # ------------------------------------------------------------------ exit
    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        error = self._close(exc)
        if error is not None and exc_type is None:
            raise CaptureError(f"faultplane capture {self.capture.path if self.capture else ''}"
                               f": {error}")

    def _close(self, exc: BaseException | None) -> str | None:
        """Stop recording, finish the file; the first error, if any (never raises)."""
        cap, writer, recorder = self.capture, self._writer, self._recorder
        errors: list[str] = []
        self._stop.set()
        if recorder is not None and not recorder.join(5.0):
            errors.append("the recording thread did not stop")
        steps = [] if recorder is None else [recorder.destroy]
        if self._tap is not None:
            steps.append(self._tap.stop)
        for step in steps:
            try:
                step()
            except Exception as e:
                log.debug("faultplane capture: cleanup failed", exc_info=True)
                errors.append(f"{type(e).__name__}: {e}")
        if self.entered:
            self.stop_listening()
        if writer is None or cap is None:
            return errors[0] if errors else None
        opened = writer.opened
        stopped_counts: dict[str, int] = {}  # filled in when it is written
        if opened and self._timeline is not None:
            cap.stopped_at = time.time()
            self._timeline.record(CaptureStopped(
                time=cap.stopped_at, counts=stopped_counts,
                exception=None if exc is None else f"{type(exc).__name__}: {exc}"[:2000]))
        writer.stop()
        if cap.error:
            errors.append(cap.error)
            stopped_counts.update(cap.counts)  # not written: the handle says what it holds
        finish_error = writer.finish(self._metadata(cap, exc) if cap.error is None else None)
        if finish_error is not None:
            errors.append(finish_error)
        if opened:
            cap.mark_finished(errors)
            log.info("faultplane: capture %s: %s", cap.path, cap.counts)
        return errors[0] if errors else None

    def _metadata(self, cap: Capture, exc: BaseException | None) -> dict[str, str]:
        """The file's ``faultplane`` metadata record."""
        return {
            "faultplane_version": __version__,
            "session_id": cap.session_id,
            "test_id": cap.test_id or "",
            "seeds": json.dumps(cap.seeds),
            "started_at": _iso(cap.started_at),
            "stopped_at": _iso(cap.stopped_at),
            "topics": json.dumps(cap.topics, sort_keys=True),
            "skipped_topics": json.dumps(cap.skipped, sort_keys=True),
            "domain_id": str(self.coordinator.domain_id),
            "recorder_node": cap.recorder_node,
            "include_published": json.dumps(self._include_published),
            "host": socket.gethostname(),
            "pid": str(os.getpid()),
            "outcome": "ok" if exc is None else f"{type(exc).__name__}: {exc}"[:2000],
            **run_identity(),
        }


def mcap_capture(path: str | os.PathLike[str] | None = None,
                 topics: Iterable[str] | None = None, *,
                 coordinator: Coordinator | None = None, include_published: bool = False,
                 qos_depth: int = QOS_DEPTH,
                 compression: str = "zstd", match_timeout: float = MATCH_TIMEOUT_S) -> CaptureBlock:
    """Record what the graph's subscribers see, and the fault timeline, to an MCAP file.

    Args:
        path: the ``.mcap`` file to write (parents are created). Default: a new file
            under ``<run_dir>/captures/`` when the coordinator keeps its run directory
            (the pytest fixtures do), else under ``<tmp>/faultplane-captures/<session>/``,
            named after the test.
        topics: the topics to record (fully qualified). Default: every topic with a
            publisher on the graph at entry, and every one that gets one during the
            block (hidden topics and faultplane's own excepted). A listed topic that has
            no publisher yet is subscribed to as soon as one appears.
        coordinator: the run (default: the current coordinator).
        include_published: also record the undegraded stream, as published (before any
            fault), forwarded by the publishing processes' agents, on parallel channels
            ``/faultplane/published/<topic>``. Publishers without an agent are not
            forwarded; a process joining during the capture is tapped once it joins.
        qos_depth: history depth of the recording subscriptions (KEEP_LAST).
        compression: MCAP chunk compression, ``zstd`` (default), ``lz4`` or ``none``.
        match_timeout: at entry, wait at most this long for the recording subscriptions
            to match the publishers the graph lists, so recording starts at entry.

    The messages are recorded as received by the capture's own subscriptions (raw CDR,
    log time = reception, publish time = the publisher's source timestamp): when a
    topic's faults sit at the publishers, the recorder sees the degraded stream every
    subscriber sees; when they sit at the subscriptions, the in-process agent faults the
    recorder's subscriptions too. The file is finished when the block exits, however
    it exits. Raises ValueError/TypeError for bad arguments, at creation; CaptureError at
    entry if another capture (of this process or another) is writing the file, and at
    exit if the file could not be written (unless the block itself raised).
    """
    return CaptureBlock(path, topics, coordinator=coordinator,
                        include_published=include_published, qos_depth=qos_depth,
                        compression=compression, match_timeout=match_timeout)


def _iso(stamp: float | None) -> str:
    if stamp is None:
        return ""
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(stamp)) + \
        f".{int((stamp % 1) * 1e6):06d}Z"


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")[:100] or "capture"


def _default_path(coord: Coordinator, test_id: str | None) -> Path:
    if coord.keeps_run_dir:
        base = coord.run_dir / "captures"
    else:  # the run directory goes at stop: the evidence must outlive it
        base = Path(tempfile.gettempdir()) / "faultplane-captures" / coord.session_id
    stem = _safe_name(test_id.split("::")[-1]) if test_id else "capture"
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for n in itertools.count(1):
        path = base / f"{stem}-{stamp}-{n}.mcap"
        if not path.exists():
            return path
    raise AssertionError("unreachable")  # pragma: no cover
