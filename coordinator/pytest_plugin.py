"""pytest plugin (entry point ``pytest11``): the ``faultplane`` fixtures and marker.

- ``faultplane``: a started :class:`Coordinator` for one test, torn down after it (every
  child ended, every fault removed), logs under the test's ``tmp_path``.
- ``faultplane_module``: the same, shared by a module's tests.
- ``@pytest.mark.faultplane_graph(NodeProcess(...), ...)`` (or ``pytestmark = ...`` for a
  module): the processes either fixture launches, waiting until their nodes are up.
- ``mcap_capture`` files: each test's capture paths become ``faultplane_capture``
  properties of its JUnit XML testcase, and the terminal summary lists those of failed
  tests; ``--faultplane-delete-passed-captures`` deletes the captures of passed tests.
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
DELETE_PASSED_OPTION = "--faultplane-delete-passed-captures"

_CAPTURES = pytest.StashKey[list[Path]]()
_FAILED = pytest.StashKey[bool]()
_FAILED_CAPTURES = pytest.StashKey[list[tuple[str, list[Path]]]]()


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("faultplane")
    group.addoption(DELETE_PASSED_OPTION, action="store_true", default=False,
                    help="delete the mcap_capture files of tests that passed")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{MARKER}(*processes, timeout=30): NodeProcess specs the faultplane "
        "fixtures launch before the test")
    config.stash[_FAILED_CAPTURES] = []


# ---------------------------------------------------------------------- captures


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item,
                              call: pytest.CallInfo[None]) -> Generator[None, Any, Any]:
    """Attach the test's capture paths to its reports; forget or list them at teardown."""
    from .capture import JUNIT_PROPERTY, take_captures

    paths = item.stash.setdefault(_CAPTURES, [])
    for capture in take_captures(item.nodeid):
        paths.append(capture.path)
        # Before the report exists: reports copy the item's properties when created.
        item.user_properties.append((JUNIT_PROPERTY, str(capture.path)))
    report = yield
    if report.failed:
        item.stash[_FAILED] = True
    if call.when == "teardown" and paths:
        if item.stash.get(_FAILED, False):
            item.config.stash[_FAILED_CAPTURES].append((item.nodeid, list(paths)))
        elif item.config.getoption(DELETE_PASSED_OPTION):
            for path in paths:
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
            deleted = {str(p) for p in paths}
            report.user_properties = [(k, v) for k, v in report.user_properties
                                      if not (k == JUNIT_PROPERTY and v in deleted)]
    return report


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int,
                            config: pytest.Config) -> None:
    failed = config.stash.get(_FAILED_CAPTURES, [])
    if not failed:
        return
    terminalreporter.write_sep("-", "faultplane captures of failed tests")
    for nodeid, paths in failed:
        for path in paths:
            terminalreporter.write_line(f"{nodeid}: {path}")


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
    """A started Coordinator shared by the tests of a module (and its marked graph)."""
    run_dir = tmp_path_factory.mktemp("faultplane-module")
    yield from _coordinator(run_dir, request.node)
