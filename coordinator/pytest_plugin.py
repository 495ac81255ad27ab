"""pytest plugin (entry point ``pytest11``): the ``faultplane`` fixtures and marker.

- ``faultplane``: a started :class:`Coordinator` for one test, torn down after it (every
  child ended, every fault removed), logs under the test's ``tmp_path``.
- ``faultplane_module``: the same, shared by a module's tests.
- ``@pytest.mark.faultplane_graph(NodeProcess(...), ..., timeout=30)`` (or
  ``pytestmark = ...`` for a module): the processes either fixture launches, waiting
  until their nodes are up. A marker that could not take effect fails the test at setup,
  saying why: bad arguments, a function or class marker on a test that uses
  ``faultplane_module`` (which launches the module's graph once), a marker on a test
  that uses neither fixture. A module marker none of the module's tests uses is a
  warning.
- ``mcap_capture`` files: each test's capture paths become ``faultplane_capture``
  properties of its JUnit XML testcase, and the terminal summary lists those of failed
  tests (collected from the test reports, so also under pytest-xdist);
  ``--faultplane-delete-passed-captures`` deletes the captures of passed tests. A test
  interrupted (Ctrl-C) while it has captures is reported as failed with them, and the
  session stops after its teardown.
- ``@pytest.mark.faultplane_requirement("SAF-12", ...)``: the requirement IDs a test
  checks, as ``faultplane_requirement`` properties of its JUnit XML testcase and in its
  reports.
- ``--faultplane-report DIR``: after each test that used ``mcap_capture``, one HTML
  report per capture (``faultplane.report``) with the test's outcome and requirements,
  as ``faultplane_report`` properties of its JUnit testcase and, for failed tests, in
  the terminal summary.
"""

from __future__ import annotations

import contextlib
from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

import pytest

from .coordinator import Coordinator
from .launch import NodeProcess, launch

MARKER = "faultplane_graph"
MARKER_KWARGS = ("timeout",)
FIXTURES = ("faultplane", "faultplane_module")
DELETE_PASSED_OPTION = "--faultplane-delete-passed-captures"
REQUIREMENT_MARKER = "faultplane_requirement"
REQUIREMENT_PROPERTY = "faultplane_requirement"
REPORT_OPTION = "--faultplane-report"
REPORT_PROPERTY = "faultplane_report"

_CAPTURES = pytest.StashKey[list[Path]]()
_FAILED = pytest.StashKey[bool]()
_OUTCOME = pytest.StashKey[tuple[str, str]]()  # the test's outcome so far, and why
_REPORT_DIR = pytest.StashKey[Path]()


class InterruptedWithCaptures(Exception):
    """A test with captures was interrupted (KeyboardInterrupt): reported as failed, with
    its captures; the session stops after its teardown."""


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("faultplane")
    group.addoption(DELETE_PASSED_OPTION, action="store_true", default=False,
                    help="delete the mcap_capture files of tests that passed")
    group.addoption(REPORT_OPTION, metavar="DIR", default=None,
                    help="write an HTML report of each mcap_capture of a test into DIR "
                         "(needs matplotlib: the `report` extra)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{MARKER}(*processes, timeout=30): NodeProcess specs the faultplane "
        "fixtures launch before the test")
    config.addinivalue_line(
        "markers", f"{REQUIREMENT_MARKER}(*ids): the requirement IDs the test checks "
        "(JUnit XML properties, faultplane reports)")
    directory = config.getoption(REPORT_OPTION, None)
    if directory is not None:
        if not str(directory).strip():
            raise pytest.UsageError(f"{REPORT_OPTION} needs a directory, got ''")
        path = config.invocation_params.dir / directory
        if path.exists() and not path.is_dir():
            raise pytest.UsageError(f"{REPORT_OPTION} {directory}: {path} exists and is not "
                                    "a directory")
        config.stash[_REPORT_DIR] = path
    config.pluginmanager.register(CaptureReports(), "faultplane-capture-reports")


# ---------------------------------------------------------------------- captures


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item,
                              call: pytest.CallInfo[None]) -> Generator[None, Any, Any]:
    """Attach the test's capture paths to its reports; delete those of passed tests."""
    from .capture import JUNIT_PROPERTY, take_captures

    paths = item.stash.setdefault(_CAPTURES, [])
    for capture in take_captures(item.nodeid):
        paths.append(capture.path)
        # Before the report exists: reports copy the item's properties when created.
        item.user_properties.append((JUNIT_PROPERTY, str(capture.path)))
    if call.when == "setup" and _requirement_problem(item) is None:  # else: setup failed
        item.user_properties.extend((REQUIREMENT_PROPERTY, r) for r in requirements(item))
    if call.when == "teardown" and paths and _REPORT_DIR in item.config.stash:
        _write_reports(item, paths, item.config.stash[_REPORT_DIR])
    report = yield
    if report.failed:
        item.stash[_FAILED] = True
    _note_outcome(item, report)
    if call.when == "teardown" and paths and not item.stash.get(_FAILED, False) and \
            item.config.getoption(DELETE_PASSED_OPTION):
        for path in paths:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        deleted = {str(p) for p in paths}
        report.user_properties = [(k, v) for k, v in report.user_properties
                                  if not (k == JUNIT_PROPERTY and v in deleted)]
    return report


def requirements(item: pytest.Item) -> list[str]:
    """The requirement IDs of ``item``'s ``faultplane_requirement`` markers, in order."""
    ids: list[str] = []
    for mark in item.iter_markers(REQUIREMENT_MARKER):
        ids.extend(str(a) for a in mark.args if str(a) not in ids)
    return ids


def _note_outcome(item: pytest.Item, report: pytest.TestReport) -> None:
    outcome, _ = item.stash.get(_OUTCOME, ("passed", ""))
    if report.failed and outcome != "failed":
        crash = getattr(report.longrepr, "reprcrash", None)
        message = getattr(crash, "message", None) or str(report.longrepr or "")
        item.stash[_OUTCOME] = ("failed", message.strip().splitlines()[0][:500]
                                if message.strip() else f"failed in {report.when}")
    elif report.skipped and outcome == "passed":
        item.stash[_OUTCOME] = ("skipped", "")


def _write_reports(item: pytest.Item, paths: list[Path], directory: Path) -> None:
    """The test's reports, before its teardown report is made (which copies the item's
    properties); a problem is a warning, never the test's failure."""
    from .report import TestOutcome
    from .report.for_pytest import write_test_reports

    outcome, message = item.stash.get(_OUTCOME, ("passed", ""))
    test = TestOutcome(item.nodeid, outcome, requirements(item), message)
    written, problems = write_test_reports([p for p in paths if p.exists()], directory, test)
    item.user_properties.extend((REPORT_PROPERTY, str(p)) for p in written)
    for problem in problems:
        item.warn(pytest.PytestWarning(f"faultplane: {problem}"))


class CaptureReports:
    """Collects the captures of failed tests from their reports (a plugin object): it
    runs where the summary is printed, also in pytest-xdist's controller, to which the
    workers send their reports."""

    def __init__(self) -> None:
        self._failed: set[str] = set()
        self.failed_captures: list[tuple[str, list[str]]] = []
        self.failed_reports: list[tuple[str, list[str]]] = []

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        from .capture import JUNIT_PROPERTY

        if report.failed:
            self._failed.add(report.nodeid)
        if report.when == "teardown" and report.nodeid in self._failed:
            self._failed.discard(report.nodeid)
            # Serialised reports (xdist) carry the properties as lists, not tuples.
            paths = [str(value) for name, value in report.user_properties
                     if name == JUNIT_PROPERTY]
            if paths:
                self.failed_captures.append((report.nodeid, paths))
            pages = [str(value) for name, value in report.user_properties
                     if name == REPORT_PROPERTY]
            if pages:
                self.failed_reports.append((report.nodeid, pages))

    def pytest_terminal_summary(self, terminalreporter: Any) -> None:
        from .capture import take_all_captures

        # Captures no report carried (the session was interrupted outside a test call).
        unreported = [(f"{c.test_id} (not reported)", [str(c.path)])
                      for c in take_all_captures()]
        for title, entries in (("faultplane captures of failed tests",
                                self.failed_captures + unreported),
                               ("faultplane reports of failed tests", self.failed_reports)):
            if not entries:
                continue
            terminalreporter.write_sep("-", title)
            for nodeid, paths in entries:
                for path in paths:
                    terminalreporter.write_line(f"{nodeid}: {path}")


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Generator[None, None, None]:
    """Report a test with captures that Ctrl-C interrupted, instead of losing them."""
    from .capture import has_captures

    __tracebackhide__ = True
    try:
        return (yield)
    except KeyboardInterrupt as exc:
        if not (has_captures(item.nodeid) or item.stash.get(_CAPTURES, [])):
            raise
        item.session.shouldstop = f"KeyboardInterrupt in {item.nodeid}"
        raise InterruptedWithCaptures(
            "KeyboardInterrupt: the test was interrupted (its captures are reported; the "
            "session stops after its teardown)") from exc


# ---------------------------------------------------------------------- the graph marker


def _marker_arguments_problem(mark: pytest.Mark) -> str | None:
    for spec in mark.args:
        if not isinstance(spec, NodeProcess):
            return (f"its arguments must be NodeProcess specs, got {spec!r} "
                    f"({type(spec).__name__})")
    unknown = sorted(set(mark.kwargs) - set(MARKER_KWARGS))
    if unknown:
        return (f"unknown keyword {', '.join(unknown)} (it takes only "
                f"{', '.join(MARKER_KWARGS)})")
    timeout = mark.kwargs.get("timeout", 30.0)
    if isinstance(timeout, bool) or not isinstance(timeout, int | float) or not timeout > 0:
        return f"timeout must be a positive number of seconds, got {timeout!r}"
    return None


def _marker_problem(item: pytest.Item) -> str | None:
    """Why a faultplane_graph marker of ``item`` would not take effect, or None."""
    uses = [name for name in FIXTURES if name in getattr(item, "fixturenames", ())]
    for node, mark in item.iter_markers_with_node(MARKER):
        where = f"@pytest.mark.{MARKER} on {node.name}"
        problem = _marker_arguments_problem(mark)
        if problem is not None:
            return f"{where}: {problem}"
        if isinstance(node, pytest.Module):
            continue  # both fixtures launch a module's graph
        if not uses:
            return (f"{where} does nothing: the test uses neither the `faultplane` nor "
                    "the `faultplane_module` fixture, which launch the graph; add "
                    "`faultplane` to the test's arguments")
        if uses == ["faultplane_module"]:
            kind = "class" if isinstance(node, pytest.Class) else "function"
            return (f"{where} ({kind} marker) is ignored by the module-scoped "
                    "`faultplane_module` fixture: it launches one graph for the whole "
                    "module, from the module's marker; move it to `pytestmark = "
                    f"pytest.mark.{MARKER}(...)` or use the `faultplane` fixture "
                    "(one graph per test)")
    return None


def _requirement_problem(item: pytest.Item) -> str | None:
    """Why a faultplane_requirement marker of ``item`` is wrong, or None."""
    for node, mark in item.iter_markers_with_node(REQUIREMENT_MARKER):
        where = f"@pytest.mark.{REQUIREMENT_MARKER} on {node.name}"
        if mark.kwargs:
            return f"{where}: it takes requirement IDs only, got keywords " \
                   f"{', '.join(sorted(mark.kwargs))}"
        if not mark.args:
            return f'{where}: name at least one requirement ID, e.g. ("SAF-12")'
        for value in mark.args:
            if not isinstance(value, str) or not value.strip() or value != value.strip():
                return (f"{where}: a requirement ID is a non-empty string without "
                        f"surrounding spaces, got {value!r}")
    return None


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    problem = _marker_problem(item) or _requirement_problem(item)
    if problem is not None:
        pytest.fail(problem, pytrace=False)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config,
                                  items: list[pytest.Item]) -> None:
    """Warn about a module marker that none of the module's tests uses (before -k)."""
    modules: dict[pytest.Module, bool] = {}
    for item in items:
        module = item.getparent(pytest.Module)
        if module is None or not any(m.name == MARKER for m in module.own_markers):
            continue
        used = any(name in getattr(item, "fixturenames", ()) for name in FIXTURES)
        modules[module] = modules.get(module, False) or used
    for module, used in modules.items():
        if not used:
            module.warn(pytest.PytestWarning(
                f"{module.nodeid}: its `pytestmark` {MARKER} does nothing: none of its "
                "tests uses the `faultplane` or the `faultplane_module` fixture, which "
                "launch the graph"))


def _graph(node: Any) -> tuple[list[NodeProcess], float]:
    processes: list[NodeProcess] = []
    timeout = 30.0
    for marker in node.iter_markers(MARKER):
        processes.extend(marker.args)
        timeout = float(marker.kwargs.get("timeout", timeout))
    return processes, timeout


def _coordinator(run_dir: Path, node: Any) -> Iterator[Coordinator]:
    with Coordinator(run_dir=run_dir) as coord:
        processes, timeout = _graph(node)
        if processes:
            launch(coord, processes, timeout=timeout)
        yield coord


@pytest.fixture
def faultplane(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Coordinator]:
    """A started Coordinator for this test (and the graph its marker declares)."""
    yield from _coordinator(tmp_path / "faultplane", request.node)


@pytest.fixture(scope="module")
def faultplane_module(request: pytest.FixtureRequest,
                      tmp_path_factory: pytest.TempPathFactory) -> Iterator[Coordinator]:
    """A started Coordinator shared by the tests of a module (and its module marker)."""
    run_dir = tmp_path_factory.mktemp("faultplane-module")
    yield from _coordinator(run_dir, request.node)
