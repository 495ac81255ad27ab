"""Reports of real runs: a pytest run with `--faultplane-report` (real node processes, a
capture around real faults, requirement markers, one test that passes and one that
fails): its JUnit properties, its summary and its pages; then each page read as a
person would, rendered in a real headless Chromium and screenshotted:
every captured topic has a plot, every fault block a labelled band at its time (from
the page's own data) in the pixels too, the verdict table matches each test's outcome,
and the page asks for nothing but itself."""

from __future__ import annotations

import os
import platform
import re
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from faultplane.report.plots import BAND_ALPHA, kind_colour
from tests.browser import Browser, chromium_or_skip
from tests.helpers import PYTHON, ROOT
from tests.report_page import MEASURE_JS, assert_self_contained, read_report

pytestmark = pytest.mark.system

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)

PX = 1.5  # how far (CSS pixels) a band's edge may be from where its time puts it

# The inner test run. `Reaction` stands for what faultplane.reaction records on the
# timeline (the contract: fault_id, kind, topic, predicate, seconds, within, ok,
# requirement, detail), emitted on the run's bus like any event.
INNER_TESTS = textwrap.dedent("""
    import sys
    import time
    from dataclasses import dataclass

    import pytest

    from faultplane import NodeProcess, drop_messages, mcap_capture
    from faultplane.events import Event

    TALKER = sys.argv[0] and %(talker)r
    pytestmark = pytest.mark.faultplane_graph(
        NodeProcess([sys.executable, TALKER, "--rate", "50"], name="talker",
                    nodes=["/talker"]))


    @dataclass(frozen=True, kw_only=True)
    class Reaction(Event):
        NAME = "reaction"
        fault_id: str
        kind: str
        topic: str
        predicate: str
        seconds: float | None
        within: float
        ok: bool
        requirement: str | None
        detail: str


    def wait(condition, timeout, what):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, f"no {what} within {timeout} s"
            time.sleep(0.02)


    def run_faults(coord, cap, rate, seed=None):
        assert cap.wait_for("/chatter", 25, 30), "no /chatter"
        with drop_messages("/chatter", rate, seed=seed) as drop:
            wait(lambda: drop.read_counters().seen >= 25, 30, "25 messages in the block")
        coord.events.emit(Reaction(
            fault_id=drop.fault_id, kind="drop", topic="/chatter", predicate="silent",
            seconds=0.02, within=0.5, ok=True, requirement="SAF-12", detail="measured"))
        assert cap.wait_for("/chatter", cap.count("/chatter") + 25, 30), "no recovery"


    @pytest.mark.faultplane_requirement("SAF-12")
    def test_passes(faultplane):
        with mcap_capture(topics=["/chatter"]) as cap:
            run_faults(faultplane, cap, 1.0)
        print("PASSED_CAPTURE", cap.path)


    @pytest.mark.faultplane_requirement("SAF-13", "SAF-14")
    def test_fails(faultplane):
        with mcap_capture(topics=["/chatter"]) as cap:
            run_faults(faultplane, cap, 0.5, seed=3)
            print("FAILED_CAPTURE", cap.path)
            assert False, "the robot hit the wall"


    @pytest.mark.faultplane_requirement(12)
    def test_bad_marker():
        pass
""")


def run_inner(tmp_path: Path) -> tuple[subprocess.CompletedProcess[str], Path, Path]:
    inner = tmp_path / "test_inner.py"
    junit, reports = tmp_path / "junit.xml", tmp_path / "reports"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("FAULTPLANE", "PYTEST_"))}
    result = subprocess.run(
        [PYTHON, "-m", "pytest", "-s", "-p", "no:cacheprovider", f"--junitxml={junit}",
         "--faultplane-report", "reports", "--rootdir", str(tmp_path), str(inner)],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=240)
    return result, junit, reports


def blend(colour: str) -> tuple[float, float, float]:
    """A band's colour over the white page, 0..1."""
    rgb = [int(colour[i:i + 2], 16) / 255 for i in (1, 3, 5)]
    return tuple(1 - BAND_ALPHA + BAND_ALPHA * c for c in rgb)  # type: ignore[return-value]


def check_rendered(browser: Browser, page_path: Path, png: Path) -> dict[str, Any]:
    """Open the page, screenshot it and check what a person would see; the measures."""
    from matplotlib.image import imread

    browser.open(page_path)
    seen = browser.evaluate(MEASURE_JS)
    browser.screenshot(png)
    pixels = imread(png)  # rows x columns x RGBA, 0..1 (device scale 1: CSS pixels)
    data = seen["data"]
    assert browser.requests == [page_path.resolve().as_uri()], browser.requests
    assert [p["topic"] for p in seen["plots"]] == [t["topic"] for t in data["topics"]]
    kinds = [b["kind"] for b in data["bands"]]
    for plot in seen["plots"]:
        assert plot["svg"] and plot["rate"]["width"] > 300, f"{plot['topic']}: no plot"
        axes = plot["rate"]

        def x_of(t: float, axes: dict[str, float] = axes) -> float:
            return axes["left"] + t / data["duration"] * axes["width"]

        for band, drawn in zip(data["bands"], plot["bands"], strict=True):
            where = f"{plot['topic']}: {band['label']}"
            assert drawn["band"] is not None, f"{where}: no band"
            assert abs(drawn["band"]["left"] - x_of(band["start"])) <= PX, where
            assert abs(drawn["band"]["left"] + drawn["band"]["width"] -
                       x_of(band["end"])) <= PX, where
            label = drawn["label"]
            assert label is not None and label["text"] == band["label"], where
            assert axes["left"] - PX <= label["left"] and \
                label["left"] + label["width"] <= axes["left"] + axes["width"] + PX, \
                f"{where}: label outside the plot"
            assert axes["top"] <= label["top"] <= axes["top"] + axes["height"], where
            # The pixels: a column through the band's middle has the band's colour.
            column = int(x_of((band["start"] + band["end"]) / 2))
            top, bottom = int(axes["top"] + 0.3 * axes["height"]), \
                int(axes["top"] + axes["height"] - 3)
            colours = pixels[top:bottom, column, :3]
            expected = blend(kind_colour(band["kind"], kinds))
            matching = (abs(colours - expected) < 0.06).all(axis=1).mean()
            assert matching > 0.5, f"{where}: {matching:.0%} of the band's pixels have its " \
                                   f"colour {expected}"
        for marker, drawn in zip(data["markers"], plot["markers"], strict=True):
            assert drawn["line"] is not None and drawn["label"]["text"] == marker["label"]
            assert abs(drawn["line"]["left"] - x_of(marker["time"])) <= PX + 1
    return seen


@dataclass
class InnerRun:
    result: subprocess.CompletedProcess[str]
    captures: dict[str, Path]  # PASSED_CAPTURE / FAILED_CAPTURE -> its file
    props: dict[str, list[tuple[str | None, str | None]]]  # testcase -> its properties
    pages: dict[str, Path]  # test_passes / test_fails -> its report
    reports: Path
    commit: str  # of the inner project's git repository


@pytest.fixture(scope="module")
def inner_run(tmp_path_factory: pytest.TempPathFactory) -> InnerRun:
    """The inner test run, once for this module's tests."""
    pytest.importorskip("matplotlib")
    tmp_path = tmp_path_factory.mktemp("inner")
    (tmp_path / "test_inner.py").write_text(
        INNER_TESTS % {"talker": str(ROOT / "examples/nodes/talker.py")})
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@example.com"]
    for argv in (["init", "-q"], ["add", "test_inner.py"], ["commit", "-q", "-m", "inner"]):
        subprocess.run([*git, *argv], check=True, capture_output=True, timeout=30)
    commit = subprocess.run([*git, "rev-parse", "HEAD"], check=True, capture_output=True,
                            text=True, timeout=30).stdout.strip()
    result, junit, reports = run_inner(tmp_path)
    assert result.returncode == 1, result.stdout + result.stderr
    captures = {m.group(1): Path(m.group(2)) for m in
                re.finditer(r"(PASSED_CAPTURE|FAILED_CAPTURE) (\S+)", result.stdout)}
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    props = {name: [(p.get("name"), p.get("value")) for p in case.iter("property")]
             for name, case in cases.items()}
    pages = {name: Path(v) for name in ("test_passes", "test_fails")
             for k, v in props[name] if k == "faultplane_report" and v}
    return InnerRun(result, captures, props, pages, reports, commit)


def test_pytest_puts_requirements_and_reports_in_junit_and_the_failed_tests_summary(
        inner_run: InnerRun) -> None:
    result, props, pages = inner_run.result, inner_run.props, inner_run.pages
    out = result.stdout + result.stderr
    assert "@pytest.mark.faultplane_requirement on test_bad_marker: a requirement ID is a " \
        "non-empty string without surrounding spaces, got 12" in out, out
    for name, requirements, capture in (("test_passes", ["SAF-12"], "PASSED_CAPTURE"),
                                        ("test_fails", ["SAF-13", "SAF-14"],
                                         "FAILED_CAPTURE")):
        assert [v for k, v in props[name] if k == "faultplane_requirement"] == requirements
        assert [v for k, v in props[name] if k == "faultplane_capture"] == \
            [str(inner_run.captures[capture])]
        assert [k for k, _ in props[name]].count("faultplane_report") == 1
        assert pages[name].parent == inner_run.reports and pages[name].exists()
    summary = result.stdout.split("faultplane reports of failed tests", 1)
    assert len(summary) == 2, result.stdout
    assert f"test_inner.py::test_fails: {pages['test_fails']}" in summary[1]
    assert str(pages["test_passes"]) not in summary[1]

    passed, failed = read_report(pages["test_passes"]), read_report(pages["test_fails"])
    assert passed.verdicts() == {"SAF-12": "passed"}
    assert failed.verdicts() == {"SAF-13": "failed", "SAF-14": "failed", "SAF-12": "failed"}
    assert failed.data["test"]["message"].startswith("AssertionError: the robot hit the wall")
    for page, label in ((passed, r"drop /chatter rate=1\.0 seed=\d+"),  # a drawn seed
                        (failed, r"drop /chatter rate=0\.5 seed=3")):
        (band,) = page.data["bands"]
        assert re.fullmatch(label, band["label"]) and band["counters"]["seen"] >= 25
        assert [t["topic"] for t in page.data["topics"]] == ["/chatter"]
        assert page.data["topics"][0]["messages"] >= 50
        (measured,) = page.data["measurements"]
        assert measured["fault_id"] == band["fault_id"] and measured["ok"] is True
        assert measured["at"] == pytest.approx(band["start"] + 0.02)
        identity = page.data["identity"]
        assert identity["git commit"] == inner_run.commit  # the project under test's
        assert identity["seeds"] == f"drop /chatter: {band['seed']}"
        assert identity["python"] == platform.python_version()
        assert identity["faultplane"] and identity["rclpy"] != "unknown" and \
            identity["zenoh"] != "unknown"
        assert_self_contained(page.html)


# ~5 s on top of the inner run it shares (~15 s): in the default run.
def test_a_browser_shows_each_report_as_its_tests_outcome(inner_run: InnerRun,
                                                          tmp_path: Path) -> None:
    chromium = chromium_or_skip()
    pages = inner_run.pages
    with Browser(chromium) as browser:
        passed = check_rendered(browser, pages["test_passes"], tmp_path / "passes.png")
        failed = check_rendered(browser, pages["test_fails"], tmp_path / "fails.png")
    assert passed["verdicts"] == [{"requirement": "SAF-12", "shown": "passed"}]
    assert "test_inner.py::test_passes: passed" in passed["outcome"]
    assert failed["verdicts"] == [{"requirement": "SAF-13", "shown": "failed"},
                                  {"requirement": "SAF-14", "shown": "failed"},
                                  {"requirement": "SAF-12", "shown": "failed"}]
    assert "test_inner.py::test_fails: failed" in failed["outcome"]
    assert "the robot hit the wall" in failed["outcome"]
