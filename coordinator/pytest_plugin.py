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

_CAPTURES = pytest.StashKey[list[Path]]()
_FAILED = pytest.StashKey[bool]()


class InterruptedWithCaptures(Exception):
    """A test with captures was interrupted (KeyboardInterrupt): reported as failed, with
    its captures; the session stops after its teardown."""


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("faultplane")
    group.addoption(DELETE_PASSED_OPTION, action="store_true", default=False,
                    help="delete the mcap_capture files of tests that passed")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{MARKER}(*processes, timeout=30): NodeProcess specs the faultplane "
        "fixtures launch before the test")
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
    report = yield
    if report.failed:
        item.stash[_FAILED] = True
    if call.when == "teardown" and paths and not item.stash.get(_FAILED, False) and \
            item.config.getoption(DELETE_PASSED_OPTION):
        for path in paths:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        deleted = {str(p) for p in paths}
        report.user_properties = [(k, v) for k, v in report.user_properties
                                  if not (k == JUNIT_PROPERTY and v in deleted)]
    return report


class CaptureReports:
    """Collects the captures of failed tests from their reports (a plugin object): it
    runs where the summary is printed, also in pytest-xdist's controller, to which the
    workers send their reports."""

    def __init__(self) -> None:
        self._failed: set[str] = set()
        self.failed_captures: list[tuple[str, list[str]]] = []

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

    def pytest_terminal_summary(self, terminalreporter: Any) -> None:
        from .capture import take_all_captures

        # Captures no report carried (the session was interrupted outside a test call).
        unreported = [(f"{c.test_id} (not reported)", [str(c.path)])
                      for c in take_all_captures()]
        if not self.failed_captures and not unreported:
            return
        terminalreporter.write_sep("-", "faultplane captures of failed tests")
        for nodeid, paths in self.failed_captures + unreported:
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


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    problem = _marker_problem(item)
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
