"""What the field-edit tests read: the scans a scan listener (C or rclpy) recorded, and
the values the Python agent's editor gives a scan (the reference both sides must meet)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from faultplane_agent.field_edits import FieldEditor

BEAMS = 360


@dataclass
class Scan:
    frame_id: str
    range_max: float
    ranges: np.ndarray


def scans(path: Path) -> list[Scan]:
    """Every complete scan recorded in ``path`` (values as float32)."""
    if not path.exists():
        return []
    found = []
    for line in path.read_text().splitlines():
        words = line.split()
        if len(words) == 2 + BEAMS:
            found.append(Scan(words[0], float(np.float32(words[1])),
                              np.array(words[2:], dtype=np.float64).astype(np.float32)))
    return found


def c_ranges(seq: int) -> np.ndarray:
    """scan_talker.c's ranges of message ``seq`` (float32 arithmetic, as in C)."""
    value = np.float32(0.5) + np.float32(seq) / np.float32(1000.0)
    return np.full(BEAMS, value, dtype=np.float32)


def python_ranges(seq: int) -> np.ndarray:
    """scan_nodes.py's ranges of message ``seq`` (a double rounded to float32)."""
    return np.full(BEAMS, np.float32(0.5 + seq / 1000), dtype=np.float32)


def edited_ranges(fields: list[dict[str, object]], seed: int, topic: str, identity: str,
                  seq: int, ranges: np.ndarray) -> np.ndarray:
    """The ranges the Python agent's editor makes of ``ranges`` (message ``seq`` of
    publisher ``identity``), rounded to float32 as the wire does."""
    from sensor_msgs.msg import LaserScan

    editor = FieldEditor(fields, seed, topic)
    scan = LaserScan()
    scan.ranges = [float(r) for r in ranges]
    editor.apply(scan, editor.published_key(identity, seq))
    return np.array(scan.ranges, dtype=np.float32)


def check_noise(edited: list[Scan], wire: list[dict[str, object]], seed: int, identity: str,
                original: Callable[[int], np.ndarray], mean: float, sigma: float) -> None:
    """Each scan's ranges are exactly what the Python agent's editor gives message
    ``frame_id`` of ``identity`` on /scan; over them all (at least 1000 values) the noise
    has ``mean`` and ``sigma`` within 0.05 (about 4 standard errors)."""
    for scan in edited:
        seq = int(scan.frame_id)
        expected = edited_ranges(wire, seed, "/scan", identity, seq, original(seq))
        assert np.array_equal(scan.ranges, expected), f"scan {seq}: not the seeded draw"
    deltas = np.concatenate([s.ranges.astype(np.float64) - original(int(s.frame_id))
                             for s in edited])
    assert deltas.size >= 1000, deltas.size
    assert abs(deltas.mean() - mean) < 0.05 and abs(deltas.std() - sigma) < 0.05, (
        deltas.mean(), deltas.std())
