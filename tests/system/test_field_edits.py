"""corrupt_topic(fields=...) in Python agents: rclpy LaserScan talker -> rclpy listener."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from faultplane import NAN, Coordinator, corrupt_topic, noise
from tests.helpers import PYTHON, node_script, wait_until
from tests.scans import check_noise, python_ranges, scans

pytestmark = pytest.mark.system

SCAN_NODES = node_script("scan_nodes.py")


def start_scans(coord: Coordinator, out: Path) -> None:
    coord.spawn([PYTHON, SCAN_NODES, "listener", "scan_listener", "/scan", str(out)])
    coord.spawn([PYTHON, SCAN_NODES, "talker", "lidar", "/scan", "10"])
    coord.wait_for(["/lidar", "/scan_listener"])
    wait_until(lambda: scans(out), 30, "a first scan at the listener")


def test_field_edits_set_nan_strings_and_numbers_at_an_rclpy_publisher(
        faultplane: Coordinator, tmp_path: Path) -> None:
    out = tmp_path / "scans.txt"
    start_scans(faultplane, out)
    fields = {"ranges": NAN, "header.frame_id": "wrong", "range_max": 7}
    with corrupt_topic("/scan", fields=fields) as fault:
        assert fault.placement == "publisher"
        wait_until(lambda: sum(s.frame_id == "wrong" for s in scans(out)) >= 10, 30,
                   "10 edited scans")
        assert fault.read_counters().mutated >= 10
    edited = [s for s in scans(out) if s.frame_id == "wrong"]
    assert all(np.isnan(s.ranges).all() and s.range_max == 7.0 for s in edited)
    assert all(s.range_max == 30.0 and not np.isnan(s.ranges).any()
               for s in scans(out) if s.frame_id != "wrong"), "an unedited scan was touched"


def test_field_noise_at_an_rclpy_publisher_is_the_defined_draw(
        faultplane: Coordinator, tmp_path: Path) -> None:
    out = tmp_path / "scans.txt"
    start_scans(faultplane, out)
    with corrupt_topic("/scan", fields={"ranges": noise(sigma=0.5, mean=0.25),
                                        "range_max": 9.5}, seed=1234) as fault:
        wait_until(lambda: sum(s.range_max == 9.5 for s in scans(out)) >= 4, 30,
                   "4 scans with noise")
        wire = fault.params["fields"]
    check_noise([s for s in scans(out) if s.range_max == 9.5], wire, 1234, "/lidar#0",
                python_ranges, mean=0.25, sigma=0.5)


BAD_FIELDS: list[tuple[dict[str, object], type[Exception], str]] = [
    ({"header.frame": "x"}, ValueError, "has no field 'frame'"),
    ({"header.frame_id": NAN}, ValueError, "'header.frame_id' is string"),
    ({"ranges": "x"}, ValueError, "'ranges' is float"),
    ({"header": 1}, ValueError, "names a message"),
    ({"header.stamp.sec": 2**40}, ValueError, "does not fit"),
    ({"range_max": math.inf}, ValueError, "inf is not a value"),
    ({"Ranges": NAN}, ValueError, "not a dotted path"),
    ({"ranges": object()}, TypeError, "a value must be"),
    ({}, ValueError, "non-empty"),
]


def test_a_bad_field_path_or_value_is_refused_at_entry_and_installs_nothing(
        faultplane: Coordinator, tmp_path: Path) -> None:
    out = tmp_path / "scans.txt"
    start_scans(faultplane, out)
    for fields, error, says in BAD_FIELDS:
        with pytest.raises(error, match=says):
            with corrupt_topic("/scan", fields=fields):
                pass
        assert faultplane.active_faults() == [], fields
    assert all(a.faults == [] for a in faultplane.agents())


def test_corrupt_topic_takes_exactly_one_of_mutator_and_fields() -> None:
    with pytest.raises(TypeError, match="mutator must be callable, got NoneType"):
        corrupt_topic("/scan")
    with pytest.raises(TypeError, match="exactly one of mutator and fields"):
        corrupt_topic("/scan", lambda m: m, fields={"ranges": NAN})
    with pytest.raises(TypeError, match="seed= is for fields="):
        corrupt_topic("/scan", lambda m: m, seed=3)
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        noise(sigma=-1.0)
