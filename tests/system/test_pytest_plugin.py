"""The pytest plugin in real pytest runs (subprocesses): captures under pytest-xdist and
Ctrl-C, and faultplane_graph markers that cannot take effect."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import PYTHON, node_script, wait_until
from tests.system.test_capture import read_mcap

pytestmark = pytest.mark.system

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)

SUMMARY = "faultplane captures of failed tests"


def clean_env() -> dict[str, str]:
    """The environment for an inner pytest run: no run or worker of ours leaks in."""
    return {k: v for k, v in os.environ.items()
            if not k.startswith(("FAULTPLANE", "PYTEST_"))}


def inner_pytest(tmp: Path, junit: Path, *args: str) -> list[str]:
    return [PYTHON, "-m", "pytest", "-p", "no:cacheprovider", f"--junitxml={junit}",
            "--rootdir", str(tmp), "-o", "addopts=", *args]


def junit_testcases(junit: Path) -> dict[str, Any]:
    return {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}


def capture_properties(case: Any) -> list[str]:
    return [p.get("value") for p in case.iter("property")
            if p.get("name") == "faultplane_capture"]


def summary_lines(stdout: str) -> list[str]:
    """The lines of the 'faultplane captures of failed tests' section."""
    parts = stdout.split(SUMMARY, 1)
    assert len(parts) == 2, f"no '{SUMMARY}' section in:\n{stdout}"
    lines = []
    for line in parts[1].splitlines()[1:]:
        if re.match(r"^[=\-]{3,}", line) or not line.strip():
            break
        lines.append(line.strip())
    return lines


# ---------------------------------------------------------------------- pytest-xdist


XDIST_FILE = textwrap.dedent("""
    from faultplane import mcap_capture

    def test_passes_{n}(faultplane):
        with mcap_capture(topics=[]):
            pass

    def test_fails_{n}(faultplane):
        with mcap_capture(topics=[]):
            pass
        assert 1 == 2, "boom {n}"
""")


def test_under_xdist_the_controller_lists_the_captures_of_failed_tests(
        tmp_path: Path) -> None:
    for n in ("one", "two"):
        (tmp_path / f"test_{n}.py").write_text(XDIST_FILE.format(n=n))
    junit = tmp_path / "junit.xml"
    result = subprocess.run(
        inner_pytest(tmp_path, junit, "-n", "2", str(tmp_path / "test_one.py"),
                    str(tmp_path / "test_two.py")),
        capture_output=True, text=True, cwd=tmp_path, env=clean_env(), timeout=300)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "2 failed, 2 passed" in result.stdout, result.stdout
    cases = junit_testcases(junit)
    listed = summary_lines(result.stdout)
    expected = []
    for n in ("one", "two"):
        [failed] = capture_properties(cases[f"test_fails_{n}"])
        assert Path(failed).exists()
        read_mcap(Path(failed))
        expected.append(f"test_{n}.py::test_fails_{n}: {failed}")
        [passed] = capture_properties(cases[f"test_passes_{n}"])
        assert passed not in result.stdout.split(SUMMARY, 1)[1]
    assert sorted(listed) == sorted(expected), result.stdout


# ---------------------------------------------------------------------- Ctrl-C


INTERRUPTED_FILE = textwrap.dedent("""
    import time
    from pathlib import Path
    from faultplane import mcap_capture

    def test_interrupted(faultplane):
        with mcap_capture(topics=[]) as cap:
            Path({ready!r}).write_text(str(cap.path))
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:  # until Ctrl-C
                time.sleep(0.02)

    def test_after():
        pass
""")


def test_an_interrupted_tests_capture_is_in_the_junit_file_and_the_summary(
        tmp_path: Path) -> None:
    ready = tmp_path / "ready"
    inner = tmp_path / "test_inner.py"
    inner.write_text(INTERRUPTED_FILE.format(ready=str(ready)))
    junit = tmp_path / "junit.xml"
    proc = subprocess.Popen(inner_pytest(tmp_path, junit, str(inner)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path, env=clean_env())
    try:
        wait_until(lambda: ready.exists() or proc.poll() is not None, 120,
                   "the inner test to open its capture")
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == pytest.ExitCode.INTERRUPTED, out + err
    path = Path(ready.read_text())
    data = read_mcap(path)
    assert data.events[-1]["event"] == "capture_stopped"
    assert data.events[-1]["exception"].startswith("KeyboardInterrupt")
    cases = junit_testcases(junit)
    assert "test_after" not in cases, "the session went on after Ctrl-C"
    case = cases["test_interrupted"]
    assert capture_properties(case) == [str(path)]
    assert [c.tag for c in case if c.tag in ("failure", "error")] == ["failure"]
    assert "KeyboardInterrupt" in case.find("failure").get("message", "")  # type: ignore[union-attr]
    assert summary_lines(out) == [f"test_inner.py::test_interrupted: {path}"], out


# ---------------------------------------------------------------------- markers


MARKER_FILE = textwrap.dedent("""
    import sys
    import pytest
    from faultplane import NodeProcess

    TALKER = NodeProcess([sys.executable, {talker!r}, "--name", "m_talker"],
                         nodes=["/m_talker"])

    @pytest.mark.faultplane_graph(TALKER)
    def test_function_marker_with_the_module_fixture(faultplane_module):
        pass

    @pytest.mark.faultplane_graph(TALKER)
    class TestClassMarker:
        def test_class_marker_with_the_module_fixture(self, faultplane_module):
            pass

    @pytest.mark.faultplane_graph(TALKER)
    def test_marker_without_a_fixture():
        pass

    @pytest.mark.faultplane_graph("talker.py")
    def test_not_a_node_process(faultplane):
        pass

    @pytest.mark.faultplane_graph(TALKER, timout=5)
    def test_misspelled_keyword(faultplane):
        pass

    @pytest.mark.faultplane_graph(TALKER)
    def test_function_marker_with_the_test_fixture(faultplane):
        assert "/m_talker" in faultplane.graph.node_names()
""")

MODULE_MARKER_FILE = textwrap.dedent("""
    import sys
    import pytest
    from faultplane import NodeProcess

    pytestmark = pytest.mark.faultplane_graph(
        NodeProcess([sys.executable, {talker!r}, "--name", "u_talker"], nodes=["/u_talker"]))

    def test_uses_no_faultplane_fixture():
        pass
""")


def test_markers_that_cannot_take_effect_fail_and_say_why(tmp_path: Path) -> None:
    talker = node_script("talker.py")
    (tmp_path / "test_markers.py").write_text(MARKER_FILE.format(talker=talker))
    (tmp_path / "test_unused.py").write_text(MODULE_MARKER_FILE.format(talker=talker))
    junit = tmp_path / "junit.xml"
    result = subprocess.run(
        inner_pytest(tmp_path, junit, str(tmp_path / "test_markers.py"),
                    str(tmp_path / "test_unused.py")),
        capture_output=True, text=True, cwd=tmp_path, env=clean_env(), timeout=300)
    output = result.stdout + result.stderr
    cases = junit_testcases(junit)

    def error_of(name: str) -> str:
        case = cases[name]
        errors = [c for c in case if c.tag == "error"]
        assert errors, f"{name} did not fail at setup:\n{output}"
        return f"{errors[0].get('message', '')}\n{errors[0].text or ''}"

    module = error_of("test_function_marker_with_the_module_fixture")
    assert "faultplane_module" in module and "pytestmark" in module, module
    klass = error_of("test_class_marker_with_the_module_fixture")
    assert "faultplane_module" in klass and "TestClassMarker" in klass, klass
    unused = error_of("test_marker_without_a_fixture")
    assert "neither" in unused and "faultplane" in unused, unused
    bad = error_of("test_not_a_node_process")
    assert "NodeProcess" in bad and "'talker.py'" in bad, bad
    misspelled = error_of("test_misspelled_keyword")
    assert "timout" in misspelled and "timeout" in misspelled, misspelled
    good = cases["test_function_marker_with_the_test_fixture"]
    assert not [c for c in good if c.tag in ("error", "failure")], output
    # A module-level marker no test of the module uses: a warning.
    assert "test_unused.py" in output and "none of its tests uses" in output, output
