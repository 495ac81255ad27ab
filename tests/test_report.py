"""faultplane report on capture files written by the capture's own writer (no processes):
the page's plots, bands, markers, measurements and verdicts, the command line, bad
input. The real-run and browser tests are tests/system/test_report_browser.py."""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from faultplane.report import ReportError, TestOutcome, render_report
from faultplane.report.plots import label_places, rate_and_gap
from tests.report_page import assert_self_contained, read_report
from tests.synthetic_capture import Block, Kill, write_robot_capture

pytest.importorskip("matplotlib")

FAULTPLANE = str(Path(sys.executable).parent / "faultplane")

# The contract with faultplane.reaction / faultplane.recovery: the timeline records
# they write ("time" here in seconds since the capture's start).
MEASUREMENTS: list[dict[str, Any]] = [
    {"event": "reaction", "time": 4.6, "fault_id": "fault-1", "kind": "drop",
     "topic": "/cmd_vel", "predicate": "linear.x == 0", "seconds": 0.31, "within": 0.5,
     "ok": True, "requirement": "SAF-12", "detail": "first stop 0.310 s after the entry"},
    {"event": "recovery", "time": 7.9, "fault_id": "fault-1", "kind": "drop",
     "topic": "/cmd_vel", "predicate": "linear.x > 0", "seconds": None, "within": 1.0,
     "ok": False, "requirement": "SAF-13", "detail": "still stopped 1.0 s after the exit"},
]
BLOCKS = [Block("drop", "/scan", 4.0, 6.0, 1.0, {"rate": 1.0}),
          Block("drop", "/scan", 8.0, 10.0, 0.3, {"rate": 0.3, "seed": 7}, seed=7)]
KILLS = [Kill("/lidar_driver", "/scan", 12.0, 1.0)]


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("report") / "robot.mcap"
    write_robot_capture(path, 15.0, blocks=BLOCKS, kills=KILLS, extra_events=MEASUREMENTS)
    return path


def test_every_topic_has_a_plot_with_every_fault_block_a_labelled_band(
        capture: Path, tmp_path: Path) -> None:
    page = read_report(render_report(capture, tmp_path / "r.html"))
    data = page.data
    topics = [t["topic"] for t in data["topics"]]
    assert topics == ["/scan", "/odom", "/cmd_vel_nav", "/cmd_vel", "/safety/state"]
    bands = data["bands"]
    assert [(b["kind"], b["start"], b["end"]) for b in bands] == \
        [(b.kind, pytest.approx(b.start, abs=1e-3), pytest.approx(b.end, abs=1e-3))
         for b in BLOCKS]
    assert [b["label"] for b in bands] == ["drop /scan rate=1.0",
                                           "drop /scan rate=0.3 seed=7"]
    assert bands[1]["seed"] == 7 and bands[1]["counters"]["dropped"] == 12
    for n, topic in enumerate(topics):
        plot = f"p{n}"
        assert page.attrs[plot]["data-topic"] == topic
        assert "<svg" in page.html.split(f'id="{plot}"', 1)[1].split("</div>", 1)[0]
        for band in bands:
            assert f"{plot}-{band['id']}" in page.attrs, (topic, band["label"])
            assert page.text[f"{plot}-{band['id']}-label"] == band["label"]
        for marker in data["markers"]:
            assert f"{plot}-{marker['id']}" in page.attrs
            assert page.text[f"{plot}-{marker['id']}-label"] == marker["label"]
    assert [(m["label"], round(m["time"], 3)) for m in data["markers"]] == [
        ("kill /lidar_driver", 12.0), ("exit /lidar_driver", 12.05),
        ("respawn /lidar_driver", 13.0)]
    assert_self_contained(page.html)


def test_reactions_and_recoveries_are_measured_points_and_requirement_verdicts(
        capture: Path, tmp_path: Path) -> None:
    page = read_report(render_report(capture, tmp_path / "r.html"))
    measured = {m["event"]: m for m in page.data["measurements"]}
    assert measured["reaction"]["at"] == pytest.approx(4.0 + 0.31, abs=1e-3)
    assert measured["recovery"]["at"] is None  # never recovered: no point to draw
    cmd_vel = next(n for n, t in enumerate(page.data["topics"]) if t["topic"] == "/cmd_vel")
    reaction = measured["reaction"]["id"]
    assert page.text[f"p{cmd_vel}-{reaction}-label"] == "reaction 0.310 s"
    assert f"p0-{reaction}" not in page.attrs  # only on the watched topic's plot
    table = page.text["measurements"]
    assert "linear.x == 0" in table and "0.310 s" in table and "never" in table
    assert "still stopped 1.0 s after the exit" in table
    # From the file alone: each requirement's measurements decide.
    assert page.verdicts() == {"SAF-12": "passed", "SAF-13": "failed"}
    assert "reaction /cmd_vel: 0.310 s (within 0.5 s) ok" in page.text["verdicts"]


def test_the_test_outcome_decides_the_verdicts_when_the_plugin_knows_it(
        capture: Path, tmp_path: Path) -> None:
    failed = TestOutcome("tests/x.py::test_stop", "failed", ["SAF-12", "SAF-1"],
                         "AssertionError: stopped after 0.9 s")
    page = read_report(render_report(capture, tmp_path / "f.html", test=failed))
    assert page.verdicts() == {"SAF-12": "failed", "SAF-1": "failed", "SAF-13": "failed"}
    assert "tests/x.py::test_stop: failed" in page.text["test-outcome"]
    assert "stopped after 0.9 s" in page.text["verdicts"]
    passed = TestOutcome("tests/x.py::test_stop", "passed", ["SAF-1"])
    page = read_report(render_report(capture, tmp_path / "p.html", test=passed))
    # a measurement that failed fails its requirement even in a test that passed
    assert page.verdicts() == {"SAF-1": "passed", "SAF-12": "passed", "SAF-13": "failed"}
    assert page.data["test"]["requirements"] == ["SAF-1"]


def test_the_page_shows_the_runs_identity(capture: Path, tmp_path: Path) -> None:
    page = read_report(render_report(capture, tmp_path / "r.html"))
    identity = page.data["identity"]
    assert identity["seeds"] == "drop /scan: 7"
    assert identity["faultplane"] == "synthetic" and identity["python"] == "3.11"
    assert identity["git commit"] == "unknown"  # the synthetic file has none
    for key in ("seeds", "git commit", "faultplane", "rclpy", "zenoh", "python"):
        assert key in page.text["identity"]


def test_rate_and_gap_show_a_hole_in_a_stream() -> None:
    times = np.concatenate([np.arange(0.05, 4.0, 0.05), np.arange(6.0, 10.0, 0.05)])
    grid, rate, gap = rate_and_gap(times, 10.0)
    inside = (grid > 4.6) & (grid < 6.0)
    assert rate[inside].max() == 0.0
    assert gap[grid <= 6.0].max() == pytest.approx(2.0, abs=0.15)  # grows to the hole's
    steady = (grid > 1.0) & (grid < 3.9)
    assert rate[steady] == pytest.approx(20.0, abs=2.5)
    assert gap[steady].max() == pytest.approx(0.05, abs=0.01)


def test_a_channel_without_messages_is_silent_from_the_start() -> None:
    grid, rate, gap = rate_and_gap(np.array([], dtype=np.float64), 4.0)
    assert rate.max() == 0.0 and gap[-1] == pytest.approx(grid[-1])


def test_band_labels_never_overlap() -> None:
    spans = [(0.0, 1.0, "drop /scan rate=1.0"), (0.5, 2.0, "delay /scan ms=400"),
             (50.0, 51.0, "corrupt /scan"), (99.0, 100.0, "drop /odom rate=0.5")]
    places = label_places(spans, 100.0)
    assert [level for level, _ in places] == [0, 1, 0, 0]
    assert places[-1][1] is True  # at the right edge: ends at its band's end


def test_a_report_of_an_empty_run_says_so(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    write_robot_capture(path, 2.0, blocks=[], kills=[], topics={})
    page = read_report(render_report(path, tmp_path / "empty.html"))
    assert page.data["topics"] == [] and page.data["bands"] == []
    assert "No topic was recorded." in page.html and "No fault during the capture." in \
        page.html


# ---------------------------------------------------------------------- command line


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([FAULTPLANE, *args], capture_output=True, text=True, timeout=120)


def test_the_command_writes_the_page_and_prints_its_path(capture: Path,
                                                         tmp_path: Path) -> None:
    out = tmp_path / "sub" / "run.html"
    result = run_cli("report", str(capture), "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str(out)
    assert read_report(out).data["capture"] == str(capture)


def foreign_mcap(path: Path) -> None:
    """A finished ROS 2 MCAP file no faultplane capture wrote (no timeline)."""
    from mcap.writer import Writer

    from faultplane.msgdefs import message_definition

    with open(path, "wb") as fh:
        writer = Writer(fh)
        writer.start(profile="ros2", library="rosbag2")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg",
                                        message_definition("std_msgs/msg/String").encode())
        channel = writer.register_channel("/chatter", "cdr", schema)
        writer.add_message(channel, log_time=1, data=b"\x00\x01\x00\x00\x01\x00\x00\x00\x00",
                           publish_time=1)
        writer.finish()


def test_bad_input_is_a_one_line_error_naming_the_file(capture: Path,
                                                       tmp_path: Path) -> None:
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not a capture\n")
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(capture.read_bytes()[: capture.stat().st_size // 2])
    foreign = tmp_path / "rosbag2.mcap"
    foreign_mcap(foreign)
    cases = [
        (tmp_path / "missing.mcap", "no such capture file"),
        (not_mcap, "is not an MCAP file"),
        (truncated, "is not finished"),
        (foreign, "is not a faultplane capture: it has no /faultplane/events timeline"),
    ]
    for path, message in cases:
        out = tmp_path / f"{path.stem}.html"
        with pytest.raises(ReportError, match=message) as raised:
            render_report(path, out)
        assert str(path) in str(raised.value)
        result = run_cli("report", str(path), "-o", str(out))
        assert result.returncode == 2, (path, result.stdout, result.stderr)
        assert result.stderr.startswith("faultplane: error: ") and message in result.stderr
        assert str(path) in result.stderr
        assert len(result.stderr.splitlines()) == 1 and "Traceback" not in result.stderr
        assert not out.exists()  # nothing half-written
    assert "faultplane capture recover" in run_cli("report", str(truncated)).stderr
    result = run_cli("report", str(capture), "-o", str(capture))
    assert result.returncode == 2 and "other than the capture" in result.stderr


# ---------------------------------------------------------------------- pytest plugin

MARKER_TESTS = '''
import pytest


@pytest.mark.faultplane_requirement("SAF-1", "SAF-2")
def test_good():
    pass


@pytest.mark.faultplane_requirement()
def test_no_ids():
    pass


@pytest.mark.faultplane_requirement("SAF-3", level="high")
def test_keywords():
    pass


@pytest.mark.faultplane_requirement(" SAF-4")
def test_spaces():
    pass
'''


def run_pytest(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    (tmp_path / "test_marked.py").write_text(MARKER_TESTS)
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "--rootdir", str(tmp_path),
         str(tmp_path / "test_marked.py"), *args],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
        env={k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")})


def test_requirement_markers_in_junit_and_bad_markers_fail_at_setup(tmp_path: Path) -> None:
    junit = tmp_path / "junit.xml"
    result = run_pytest(tmp_path, f"--junitxml={junit}", "--faultplane-report", "reports")
    out = result.stdout + result.stderr
    assert result.returncode == 1, out
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    props = [(p.get("name"), p.get("value")) for p in cases["test_good"].iter("property")]
    assert props == [("faultplane_requirement", "SAF-1"), ("faultplane_requirement", "SAF-2")]
    where = "@pytest.mark.faultplane_requirement on "
    for name, message in (
            ("test_no_ids", 'name at least one requirement ID, e.g. ("SAF-12")'),
            ("test_keywords", "it takes requirement IDs only, got keywords level"),
            ("test_spaces", "a requirement ID is a non-empty string without surrounding "
                            "spaces, got ' SAF-4'")):
        (error,) = cases[name].iter("error")
        assert f"{where}{name}: {message}" in (error.get("message") or ""), out
        assert not list(cases[name].iter("property")), name
    assert not (tmp_path / "reports").exists()  # no test recorded a capture: no report


def test_a_report_dir_that_is_a_file_is_a_usage_error(tmp_path: Path) -> None:
    (tmp_path / "reports").write_text("a file")
    result = run_pytest(tmp_path, "--faultplane-report", "reports")
    assert result.returncode == 4, result.stdout + result.stderr
    assert f"--faultplane-report reports: {tmp_path / 'reports'} exists and is not a " \
        "directory" in result.stderr


def test_without_matplotlib_the_report_says_what_to_install(
        capture: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib fails
    with pytest.raises(ReportError, match=r"pip install 'faultplane\[report\]'"):
        render_report(capture, tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()


def test_a_capture_the_plugin_cannot_report_on_is_a_problem_not_an_error(
        capture: Path, tmp_path: Path) -> None:
    from faultplane.report.for_pytest import report_path, write_test_reports

    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(capture.read_bytes()[:4000])
    test = TestOutcome("tests/x.py::test_y[a/b]", "passed", ["SAF-1"])
    written, problems = write_test_reports([capture, damaged], tmp_path / "out", test)
    assert written == [tmp_path / "out" / "tests_x.py__test_y_a_b.html"]
    assert report_path(tmp_path, test.nodeid, 2).name == "tests_x.py__test_y_a_b-2.html"
    (problem,) = problems
    assert problem.startswith(f"no report of {damaged}: {damaged} is not finished")
