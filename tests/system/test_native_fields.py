"""corrupt_topic(fields=...) in native processes: the shim's edits (native/src/fields.c)
on a C LaserScan publisher, seen by C and rclpy listeners, and the noise draw both sides
share."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from faultplane import NAN, Coordinator, FaultInstallError, corrupt_topic, noise
from tests.helpers import PYTHON, node_script, wait_until
from tests.native import c_node, require_native_layer, wait_for_publisher
from tests.scans import c_ranges, check_noise, edited_ranges, python_ranges, scans

pytestmark = [pytest.mark.system, pytest.mark.native]

SCAN_NODES = node_script("scan_nodes.py")


@pytest.fixture(scope="module")
def build_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    require_native_layer()
    return tmp_path_factory.mktemp("c_nodes")


def c_scan_graph(coord: Coordinator, build_dir: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A C scan_talker (/lidar) on the shim, a C and an rclpy listener; their files."""
    c_out, py_out = tmp_path / "c_scans.txt", tmp_path / "py_scans.txt"
    coord.spawn([c_node("scan_listener", build_dir), "c_scan_listener", "/scan", str(c_out)],
                native=True)
    coord.spawn([PYTHON, SCAN_NODES, "listener", "py_scan_listener", "/scan", str(py_out)])
    coord.spawn([c_node("scan_talker", build_dir), "lidar", "/scan", "10", "2"], native=True)
    wait_for_publisher(coord, "/lidar", "/scan")
    wait_until(lambda: scans(c_out) and scans(py_out), 30, "a first scan at both listeners")
    return c_out, py_out


def test_a_c_publisher_s_field_edits_reach_c_and_python_listeners(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    outs = c_scan_graph(faultplane, build_dir, tmp_path)
    fields = {"ranges": NAN, "header.frame_id": "wrong", "range_max": 7}
    with corrupt_topic("/scan", fields=fields) as fault:
        assert fault.placement == "publisher"
        for out in outs:
            wait_until(lambda out=out: sum(s.frame_id == "wrong" for s in scans(out)) >= 10,
                       30, f"10 edited scans in {out.name}")
        assert fault.read_counters().mutated >= 10
    for out in outs:
        edited = [s for s in scans(out) if s.frame_id == "wrong"]
        assert all(np.isnan(s.ranges).all() and s.range_max == 7.0 for s in edited)
        assert all(s.range_max == 30.0 and not np.isnan(s.ranges).any()
                   for s in scans(out) if s.frame_id != "wrong"), out.name


def test_native_noise_is_the_python_agent_s_draw_with_its_statistics(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    outs = c_scan_graph(faultplane, build_dir, tmp_path)
    with corrupt_topic("/scan", fields={"ranges": noise(sigma=0.5, mean=0.25),
                                        "range_max": 9.5}, seed=1234) as fault:
        for out in outs:
            wait_until(lambda out=out: sum(s.range_max == 9.5 for s in scans(out)) >= 4,
                       30, f"4 scans with noise in {out.name}")
        wire = fault.params["fields"]
    for out in outs:  # the very values the Python agent's editor gives
        check_noise([s for s in scans(out) if s.range_max == 9.5], wire, 1234, "/lidar#0",
                    c_ranges, mean=0.25, sigma=0.5)


def test_an_rclpy_publisher_s_field_edits_reach_a_c_listener(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "c_scans.txt"
    faultplane.spawn([c_node("scan_listener", build_dir), "c_scan_listener", "/scan",
                      str(out)], native=True)
    faultplane.spawn([PYTHON, SCAN_NODES, "talker", "lidar", "/scan", "10"])
    wait_for_publisher(faultplane, "/lidar", "/scan")
    wait_until(lambda: scans(out), 30, "a first scan at the C listener")
    with corrupt_topic("/scan", fields={"ranges": noise(sigma=0.5), "range_max": 9.5},
                       seed=99) as fault:
        wait_until(lambda: sum(s.range_max == 9.5 for s in scans(out)) >= 3, 30,
                   "3 scans with noise")
        wire = fault.params["fields"]
    for scan in (s for s in scans(out) if s.range_max == 9.5):
        seq = int(scan.frame_id)
        assert np.array_equal(scan.ranges, edited_ranges(wire, 99, "/scan", "/lidar#0", seq,
                                                         python_ranges(seq)))


def test_the_shim_refuses_a_path_its_publisher_s_type_lacks(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # The coordinator checks the graph's type first; the shim checks again on install
    # against its own publishers: here the coordinator's check is skipped (no such type
    # importable), so the shim's refusal is what the entry meets.
    faultplane.spawn([c_node("scan_talker", build_dir), "lidar", "/scan", "10"], native=True)
    wait_for_publisher(faultplane, "/lidar", "/scan")
    from faultplane.faults import corrupt_fields

    block = corrupt_topic("/scan", fields={"range_maximum": 1.0})
    assert isinstance(block, corrupt_fields.FieldsBlock)
    block.check_target = lambda coord: None  # type: ignore[method-assign]
    with pytest.raises(FaultInstallError, match="has no field range_maximum"):
        with block:
            pass
    assert faultplane.active_faults() == []


def _tag(scan: object) -> object:
    scan.header.frame_id = "mutated"  # type: ignore[attr-defined]
    return scan


def test_a_python_mutator_on_a_native_publisher_moves_to_the_python_subscribers(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # The shim cannot run Python: a topic with a mutator is faulted at its Python
    # subscribers, as before the shim, and its field edits (which the shim applies) come
    # back to the publisher when the mutator's block ends.
    out = tmp_path / "py_scans.txt"
    faultplane.spawn([PYTHON, SCAN_NODES, "listener", "py_scan_listener", "/scan", str(out)])
    faultplane.spawn([c_node("scan_talker", build_dir), "lidar", "/scan", "10", "1"],
                     native=True)
    wait_for_publisher(faultplane, "/lidar", "/scan")
    wait_until(lambda: scans(out), 30, "a first scan")
    with corrupt_topic("/scan", fields={"range_max": 9.5}) as edits:
        assert edits.placement == "publisher"
        with corrupt_topic("/scan", _tag) as mutator:
            assert mutator.placement == "subscriber"
            wait_until(lambda: edits.placement == "subscriber", 10,
                       "the field edits to move to the subscribers too")
            wait_until(lambda: sum(s.frame_id == "mutated" and s.range_max == 9.5
                                   for s in scans(out)) >= 5, 30,
                       "5 scans both mutated and edited at the Python listener")
        wait_until(lambda: edits.placement == "publisher", 10,
                   "the field edits back at the native publisher")
        before = len(scans(out))
        wait_until(lambda: sum(s.range_max == 9.5 for s in scans(out)[before:]) >= 5, 30,
                   "5 scans edited by the shim again")


def test_at_the_subscribers_c_and_python_listeners_get_the_same_noise(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # A publisher without an agent puts the faults at the subscriptions: each listener
    # edits what it takes, keyed on what every subscriber sees of a message (its source
    # timestamp and publication number), so the C and the Python listener agree.
    c_out, py_out = tmp_path / "c_scans.txt", tmp_path / "py_scans.txt"
    faultplane.spawn([c_node("scan_listener", build_dir), "c_scan_listener", "/scan",
                      str(c_out)], native=True)
    faultplane.spawn([PYTHON, SCAN_NODES, "listener", "py_scan_listener", "/scan",
                      str(py_out)])
    faultplane.spawn([PYTHON, SCAN_NODES, "talker", "bare_lidar", "/scan", "10"],
                     agent=False)
    faultplane.wait_for(["/c_scan_listener", "/py_scan_listener"])
    wait_until(lambda: scans(c_out) and scans(py_out), 30, "a first scan at both listeners")
    wait_until(lambda: any(p["node"] == "/bare_lidar"
                           for p in faultplane.graph.publishers("/scan")), 30,
               "the coordinator's graph to list the publisher without an agent")
    with corrupt_topic("/scan", fields={"ranges": noise(sigma=0.5), "range_max": 9.5},
                       seed=5) as fault:
        assert fault.placement == "subscriber"
        for out in (c_out, py_out):
            wait_until(lambda out=out: sum(s.range_max == 9.5 for s in scans(out)) >= 4,
                       30, f"4 scans with noise in {out.name}")
    in_c = {s.frame_id: s for s in scans(c_out) if s.range_max == 9.5}
    in_py = {s.frame_id: s for s in scans(py_out) if s.range_max == 9.5}
    both = sorted(set(in_c) & set(in_py), key=int)
    assert len(both) >= 3, (sorted(in_c), sorted(in_py))
    for frame in both:
        assert np.array_equal(in_c[frame].ranges, in_py[frame].ranges), f"scan {frame}"
        assert not np.array_equal(in_c[frame].ranges, python_ranges(int(frame)))
