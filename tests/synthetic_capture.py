"""A capture file of the example robot written without running it: the capture's own
writer (``CaptureWriter``), real CDR of the robot's message types at the robot's rates,
and a timeline of fault blocks shaped like the real ones. For the report's tests and its
benchmark (a 10-minute capture in seconds)."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from faultplane.capture.handle import Capture
from faultplane.capture.writer import CaptureWriter
from faultplane.msgdefs import message_definition, schema_name

# The example robot's topics (examples/robot/*.py): type and rate.
ROBOT_TOPICS: dict[str, tuple[str, float]] = {
    "/scan": ("sensor_msgs/msg/LaserScan", 20.0),
    "/odom": ("nav_msgs/msg/Odometry", 50.0),
    "/cmd_vel_nav": ("geometry_msgs/msg/Twist", 20.0),
    "/cmd_vel": ("geometry_msgs/msg/Twist", 50.0),
    "/safety/state": ("std_msgs/msg/String", 50.0),
}
QOS = SimpleNamespace(depth=10, reliability=SimpleNamespace(name="RELIABLE"),
                      durability=SimpleNamespace(name="VOLATILE"))


@dataclass
class Block:
    """A fault block on ``topic`` from ``start`` to ``end`` (seconds since the start):
    the share ``rate`` of its messages lost (1.0: all)."""

    kind: str
    topic: str
    start: float
    end: float
    rate: float = 1.0
    params: dict[str, Any] = field(default_factory=dict)
    seed: int | None = None


@dataclass
class Kill:
    """The node publishing ``topic`` killed at ``at``, back ``down`` seconds later."""

    name: str
    topic: str
    at: float
    down: float


def sample_message(type_name: str) -> bytes:
    """The CDR of one message of ``type_name``, as the robot publishes it."""
    from rclpy.serialization import serialize_message

    if type_name == "sensor_msgs/msg/LaserScan":
        from sensor_msgs.msg import LaserScan

        scan = LaserScan()
        scan.header.frame_id = "laser"
        scan.angle_min, scan.angle_max = -math.pi / 2, math.pi / 2
        scan.angle_increment = math.pi / 180
        scan.range_min, scan.range_max = 0.05, 30.0
        scan.ranges = [2.0] * 181
        return bytes(serialize_message(scan))
    if type_name == "nav_msgs/msg/Odometry":
        from nav_msgs.msg import Odometry

        return bytes(serialize_message(Odometry()))
    if type_name == "geometry_msgs/msg/Twist":
        from geometry_msgs.msg import Twist

        twist = Twist()
        twist.linear.x = 0.5
        return bytes(serialize_message(twist))
    from std_msgs.msg import String

    return bytes(serialize_message(String(data="ok")))


def robot_schedule(duration: float) -> tuple[list[Block], list[Kill]]:
    """A fault every 30 s of the run, in turn: a total /scan drop, a 30 % seeded drop,
    a 400 ms delay, a NaN corruption, a kill of the lidar driver (5 s blocks)."""
    blocks: list[Block] = []
    kills: list[Kill] = []
    turns = itertools.cycle(range(5))
    start = 10.0
    while start + 6 < duration:
        turn = next(turns)
        if turn == 0:
            blocks.append(Block("drop", "/scan", start, start + 5, 1.0, {"rate": 1.0}))
        elif turn == 1:
            blocks.append(Block("drop", "/scan", start, start + 5, 0.3,
                                {"rate": 0.3, "seed": 7}, seed=7))
        elif turn == 2:
            blocks.append(Block("delay", "/scan", start, start + 5, 0.0,
                                {"ms": 400.0, "jitter_ms": 0.0}))
        elif turn == 3:
            blocks.append(Block("corrupt", "/scan", start, start + 5, 0.0,
                                {"mutator": "nan_ranges", "on_error": "drop"}))
        else:
            kills.append(Kill("/lidar_driver", "/scan", start, 1.5))
        start += 30.0
    return blocks, kills


def _arrivals(topic: str, rate: float, duration: float, blocks: list[Block],
              kills: list[Kill]) -> Iterator[tuple[float, int]]:
    """(time since the start, sequence) of each message the capture receives."""
    period = 1.0 / rate
    n = 0
    t = period
    while t < duration:
        n += 1
        lost = any(b.topic == topic and b.start <= t < b.end and
                   (b.rate >= 1.0 or (n * 2654435761 % 1000) / 1000 < b.rate) for b in blocks)
        down = any(k.topic == topic and k.at <= t < k.at + k.down for k in kills)
        if not lost and not down:
            yield t, n
        t += period


def write_robot_capture(path: Path, duration: float, *, blocks: list[Block] | None = None,
                        kills: list[Kill] | None = None,
                        extra_events: list[dict[str, Any]] | None = None,
                        topics: dict[str, tuple[str, float]] | None = None,
                        start: float | None = None) -> Capture:
    """Write a finished capture of ``duration`` seconds of the example robot to ``path``.

    ``blocks`` and ``kills`` default to :func:`robot_schedule`; ``extra_events`` are
    timeline records with ``time`` in seconds since the start (e.g. measurements).
    """
    if blocks is None and kills is None:
        blocks, kills = robot_schedule(duration)
    blocks, kills = blocks or [], kills or []
    topics = ROBOT_TOPICS if topics is None else topics
    origin = time.time() - duration - 1.0 if start is None else start
    cap = Capture(path, "synthetic", None)
    writer = CaptureWriter(cap, compression="zstd")
    writer.open()
    writer.start()
    events: list[dict[str, Any]] = [
        {"event": "capture_started", "time": origin, "path": str(path),
         "session": "synthetic", "test_id": None, "topics": None, "active_faults": 0}]
    for topic, (type_name, _) in topics.items():
        writer.put(("channel", topic, schema_name(type_name), message_definition(type_name),
                    QOS))
        events.append({"event": "capture_topic", "time": origin + 0.02, "topic": topic,
                       "type": type_name, "publishers": 1, "reliability": "reliable",
                       "durability": "volatile"})
    for n, b in enumerate(blocks, start=1):
        fault = {"fault_id": f"fault-{n}", "kind": b.kind, "topic": b.topic,
                 "params": dict(b.params), "seed": b.seed, "placement": "publisher"}
        seen = int((b.end - b.start) * topics.get(b.topic, ("", 20.0))[1])
        events.append({"event": "fault_installed", "time": origin + b.start, **fault,
                       "agents": ["1-a", "2-b"], "requested_at": origin + b.start - 0.01})
        events.append({"event": "fault_removed", "time": origin + b.end, **fault,
                       "agents": ["1-a", "2-b"],
                       "counters": {"seen": seen, "dropped": int(seen * b.rate),
                                    "mutated": seen if b.kind == "corrupt" else 0,
                                    "delayed": seen if b.kind == "delay" else 0,
                                    "overflowed": 0, "errors": 0}})
    for k in kills:
        events += [
            {"event": "node_kill", "time": origin + k.at, "name": k.name, "pid": 4242,
             "signal": 15, "signal_name": "SIGTERM", "source": "graph"},
            {"event": "node_exit", "time": origin + k.at + 0.05, "name": k.name, "pid": 4242,
             "returncode": -15, "signal": 15, "escalated": False},
            {"event": "node_respawn", "time": origin + k.at + k.down, "name": k.name,
             "pid": 4343, "old_pid": 4242, "latency": k.down - 0.05, "evidence": "child",
             "visibility": "graph"}]
    for record in extra_events or []:
        events.append({**record, "time": origin + float(record["time"])})
    messages = []
    for topic, (type_name, rate) in topics.items():
        data = sample_message(type_name)
        for t, n in _arrivals(topic, rate, duration, blocks, kills):
            stamp = int((origin + t) * 1e9)
            messages.append((stamp, topic, data, n))
    messages.sort()
    events.sort(key=lambda e: float(e["time"]))
    events.append({"event": "capture_stopped", "time": origin + duration, "counts": {},
                   "exception": None})
    queue: list[tuple[int, int, tuple[Any, ...]]] = []
    for seq, record in enumerate(events, start=1):
        record["seq"] = seq
        queue.append((int(float(record["time"]) * 1e9), 0, ("event", record)))
    for stamp, topic, data, n in messages:
        queue.append((stamp, 1, ("msg", topic, data, stamp, stamp - 200_000, n)))
    queue.sort(key=lambda item: (item[0], item[1]))
    for _, _, item in queue:  # capture_stopped last: the writer ends with it
        writer.put(item)
    writer.stop()
    error = writer.finish({"faultplane_version": "synthetic", "session_id": "synthetic",
                           "test_id": "", "outcome": "ok", "python_version": "3.11",
                           "git_commit": "", "seeds": "[7]"})
    if error is not None:
        raise RuntimeError(f"could not write {path}: {error}")
    return cap
