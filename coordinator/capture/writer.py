"""The capture's MCAP file: claimed for one writer (``flock``), written by a thread of its
own from a queue (so disk and compression never stall reception), finished at exit."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import queue
import threading
import time
from pathlib import Path
from typing import IO, Any

from faultplane_agent import __version__

from .event_msg import EVENT_MSG_DEFINITION, EVENT_MSG_TYPE, encode_event, event_stamp_ns
from .handle import Capture, CaptureError
from .timeline import EVENT_JSON_SCHEMA, EVENTS_TOPIC

log = logging.getLogger("faultplane.capture")

METADATA_NAME = "faultplane"
FLUSH_PERIOD_S = 1.0
COMPRESSIONS = ("zstd", "lz4", "none")

_files_lock = threading.Lock()
_writing: dict[tuple[int, int], Path] = {}  # (st_dev, st_ino) -> path, captures open here
_STOP = object()


def claim_file(path: Path) -> IO[bytes]:
    """Open ``path`` for writing, empty, holding an exclusive ``flock`` until it is closed.

    The lock is on the file (any name or link of it), per open file description: a second
    capture to the same file is refused whether it runs in this process, in a thread or
    in another process (pytest-xdist workers, two runs); the registry of this process's
    files also covers file systems that emulate ``flock`` per process. The file is
    emptied only once the lock is held, so a refused capture leaves the other's file
    untouched.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    key: tuple[int, int] | None = None
    try:
        info = os.fstat(fd)
        with _files_lock:
            holder = _writing.get((info.st_dev, info.st_ino))
            writer = f"the capture to {holder} in this process" if holder else None
            if writer is None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError as exc:
                    if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                        raise
                    writer = "a capture in another process"
                else:
                    key = (info.st_dev, info.st_ino)
                    _writing[key] = path
        if writer is not None:
            raise CaptureError(f"faultplane capture {path}: the file is already being "
                               f"written by {writer}; two captures cannot share a file "
                               "(give each its own path)")
        os.ftruncate(fd, 0)
        return open(fd, "wb", closefd=True)  # closed by CaptureWriter.finish
    except BaseException:
        if key is not None:
            with _files_lock:
                _writing.pop(key, None)
        os.close(fd)
        raise


def release_file(fh: IO[bytes]) -> None:
    """Forget ``fh``'s file as written here (its lock goes with its descriptor)."""
    with contextlib.suppress(OSError, ValueError):
        info = os.fstat(fh.fileno())
        with _files_lock:
            _writing.pop((info.st_dev, info.st_ino), None)


class CaptureWriter:
    """Owns the MCAP writer. Queue items (``put``): ``("msg", topic, data, log_time,
    publish_time, seq)``, ``("event", record)``, ``("channel", topic, schema name,
    definition, qos or None)``; the ``capture_stopped`` event is the last one written."""

    def __init__(self, capture: Capture, *, compression: str) -> None:
        self._capture = capture
        self._compression = compression
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.put = self._queue.put
        self._thread: threading.Thread | None = None
        self._file: IO[bytes] | None = None
        self._writer: Any = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._events_channel = 0

    @property
    def opened(self) -> bool:
        return self._writer is not None

    def open(self) -> None:
        """Claim the file and start it (header, the timeline's channel)."""
        from mcap.writer import CompressionType, Writer

        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                       "none": CompressionType.NONE}[self._compression]
        self._file = claim_file(self._capture.path)
        self._writer = Writer(self._file, compression=compression)
        self._writer.start(profile="ros2", library=f"faultplane/{__version__}")
        # The timeline is a ROS 2 message type of its own, defined in the file, so every
        # reader decodes every channel; its ``json`` field's schema rides in the metadata.
        schema_id = self._writer.register_schema(EVENT_MSG_TYPE, "ros2msg",
                                                 EVENT_MSG_DEFINITION.encode())
        metadata = {"jsonschema": json.dumps(EVENT_JSON_SCHEMA, separators=(",", ":"))}
        self._events_channel = self._writer.register_channel(EVENTS_TOPIC, "cdr", schema_id,
                                                             metadata)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._write_loop,
                                        name="faultplane-capture-writer", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Write everything queued so far, then end the thread."""
        self._queue.put(_STOP)
        if self._thread is not None:
            self._thread.join()

    def _write_loop(self) -> None:
        cap = self._capture
        writer = self._writer
        last_flush = time.monotonic()
        failed = ended = False
        while True:
            try:
                item = self._queue.get(timeout=FLUSH_PERIOD_S)
            except queue.Empty:
                item = None
            if item is _STOP:
                return
            if failed or ended:
                continue  # keep draining, so memory does not grow
            try:
                if item is not None:
                    ended = self._write(writer, cap, item)
                now = time.monotonic()
                if now - last_flush >= FLUSH_PERIOD_S:
                    writer.flush()  # a crash leaves at most a second unrecoverable
                    last_flush = now
            except Exception as exc:
                failed = True
                cap.fail(f"{type(exc).__name__}: {exc}")
                if isinstance(exc, OSError):  # disk full, quota, file size limit: no bug
                    log.error("faultplane capture: writing %s failed: %s; recording "
                              "stopped, the file is incomplete (%d messages written)",
                              cap.path, exc, sum(cap.counts.values()))
                else:
                    log.exception("faultplane capture: writing %s failed", cap.path)

    def _write(self, writer: Any, cap: Capture, item: tuple[Any, ...]) -> bool:
        """Write one queued item; True once it was the last (``capture_stopped``)."""
        kind = item[0]
        if kind == "msg":
            _, topic, data, log_time, publish_time, seq = item
            writer.add_message(self._channels[topic], log_time=log_time, data=data,
                               publish_time=publish_time, sequence=seq)
            cap.add_count(topic)
        elif kind == "event":
            record = item[1]
            last = bool(record.get("event") == "capture_stopped")
            if last:  # the file's final counts: everything queued before it is written
                cap.set_final_counts(record, EVENTS_TOPIC)
            stamp = event_stamp_ns(record)
            writer.add_message(self._events_channel, log_time=stamp, data=encode_event(record),
                               publish_time=stamp, sequence=int(record["seq"]) & 0xFFFFFFFF)
            cap.add_count(EVENTS_TOPIC)
            return last
        elif kind == "channel":
            _, topic, name, definition, qos = item
            schema_id = self._schemas.get(name)
            if schema_id is None:
                schema_id = self._schemas[name] = writer.register_schema(
                    name, "ros2msg", definition.encode())
            metadata = {"offered_qos_profiles": qos_yaml(qos)} if qos is not None else {
                "faultplane_published": "true"}
            self._channels[topic] = writer.register_channel(topic, "cdr", schema_id, metadata)
        return False

    def finish(self, metadata: dict[str, str] | None) -> str | None:
        """Write ``metadata`` (the ``faultplane`` record), the summary, and close the file;
        only close it when ``metadata`` is None (the writer failed already). The error,
        logged once, or None."""
        cap, writer, fh = self._capture, self._writer, self._file
        self._writer = self._file = None
        if fh is None:
            return None
        error: str | None = None
        try:
            if metadata is not None and writer is not None:
                writer.add_metadata(METADATA_NAME, metadata)
                writer.finish()
        except OSError as e:  # disk full, quota, file size limit: no bug
            error = f"{type(e).__name__}: {e}"
            log.error("faultplane capture: could not finish %s: %s; the file is incomplete",
                      cap.path, e)
        except Exception as e:
            error = f"{type(e).__name__}: {e}"
            log.exception("faultplane capture: could not finish %s", cap.path)
        finally:
            release_file(fh)
            try:
                fh.close()  # flushes: a full disk may show only here
            except OSError as e:
                # After an error, what is still buffered cannot be written either.
                if metadata is not None and error is None:
                    error = f"{type(e).__name__}: {e}"
                    log.error("faultplane capture: could not finish %s: %s; the file is "
                              "incomplete", cap.path, e)
        return error


def qos_yaml(qos: Any) -> str:
    """The channel metadata rosbag2 writes (``offered_qos_profiles``), for its readers."""
    return (
        f"- history: keep_last\n  depth: {qos.depth}\n"
        f"  reliability: {qos.reliability.name.lower()}\n"
        f"  durability: {qos.durability.name.lower()}\n"
        "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  liveliness: automatic\n"
        "  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
        "  avoid_ros_namespace_conventions: false\n")
