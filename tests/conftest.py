"""pytest configuration of faultplane's own tests (the soak and multihost switches)."""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-soak", action="store_true", help="also run the long soak tests")
    parser.addoption("--run-multihost", action="store_true",
                     help="also run the multi-host rig tests (root: network namespaces)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not config.getoption("--run-multihost"):
        multihost = pytest.mark.skip(reason="multihost rig test: run with --run-multihost")
        for item in items:
            if item.get_closest_marker("multihost") is not None:
                item.add_marker(multihost)
    if config.getoption("--run-soak"):
        return
    skip = pytest.mark.skip(reason="soak test: run with --run-soak")
    for item in items:
        if "soak" in item.keywords:
            item.add_marker(skip)

