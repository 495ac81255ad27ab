"""pytest plugin (entry point ``pytest11``): the ``faultplane`` fixtures and marker.

- ``faultplane``: a started :class:`Coordinator` for one test, torn down after it (every
  child ended, every fault removed), logs under the test's ``tmp_path``.
- ``faultplane_module``: the same, shared by a module's tests.
- ``@pytest.mark.faultplane_graph(NodeProcess(...), ...)`` (or ``pytestmark = ...`` for a
  module): the processes either fixture launches, waiting until their nodes are up.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from .coordinator import Coordinator
from .launch import NodeProcess, launch

MARKER = "faultplane_graph"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", f"{MARKER}(*processes, timeout=30): NodeProcess specs the faultplane "
        "fixtures launch before the test")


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
