"""pytest configuration of faultplane's own tests (the opt-in suites and the shim switch).

``FAULTPLANE_TEST_ON_SHIM=1`` puts every child a coordinator starts on rmw_faultplane as
well, forwarding only (the Python agents keep their work): the transparency run,
``FAULTPLANE_TEST_ON_SHIM=1 pytest --run-adversarial tests/system``, passes as the system
tests do without it; it is .ci/run's step 7.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest

from faultplane.local_commands import LocalCommands

ENV_TEST_ON_SHIM = "FAULTPLANE_TEST_ON_SHIM"


@pytest.fixture
def local(tmp_path: Path) -> Iterator[LocalCommands]:
    """A coordinator's local command socket (session "sid") in a private directory of
    ``tmp_path``, listening, without a coordinator around it."""
    directory = tmp_path / "run"
    directory.mkdir(mode=0o700)
    commands = LocalCommands(directory, "sid")
    commands.start()
    try:
        yield commands
    finally:
        commands.close()


@pytest.fixture(autouse=True)
def children_on_the_shim(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    if os.environ.get(ENV_TEST_ON_SHIM) != "1":
        yield
        return
    from faultplane import Coordinator
    from faultplane_agent import native

    plain_env = Coordinator.env

    def env_on_the_shim(self: Coordinator, base: Mapping[str, str] | None = None, *,
                        agent: bool = True, **kwargs: Any) -> dict[str, str]:
        if kwargs.get("native"):
            return plain_env(self, base, agent=agent, native=True)
        env = plain_env(self, base, agent=agent)
        env.update(native.runtime_environment(env))  # no relay socket: forwarding only
        return env

    monkeypatch.setattr(Coordinator, "env", env_on_the_shim)
    yield


def pytest_configure(config: pytest.Config) -> None:
    # The suite tests Ctrl-C: a run started with SIGINT ignored (a background job of a
    # non-interactive shell) would pass that on to every process it starts, which then
    # ignores the SIGINTs those tests send. Take Ctrl-C back for this process and them.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-soak", action="store_true", help="also run the long soak tests")
    parser.addoption("--run-native", action="store_true",
                     help="also run the native layer's tests (rmw_faultplane, C nodes)")
    parser.addoption("--run-multihost", action="store_true",
                     help="also run the multi-host rig tests (root: network namespaces)")
    parser.addoption("--run-docs", action="store_true",
                     help="also run every python block of the README and docs/")
    parser.addoption("--run-adversarial", action="store_true",
                     help="also run the tests that try hardest to break a promise "
                          "(tests/system/test_reliability.py, test_security.py)")


# Suites with a .ci/run step of their own: marker -> (option, what they are).
OPT_IN_SUITES = {"multihost": ("--run-multihost", "multihost rig test"),
                 "soak": ("--run-soak", "soak test"),
                 "native": ("--run-native", "native layer test"),
                 # 64 blocks, each in a fresh interpreter with its own run: 4 minutes.
                 "docs": ("--run-docs", "docs example"),
                 # 165 tests of interrupts, freezes, kills and strangers: about 2 minutes,
                 # one at a time (their bounds are timed; the default run has two workers).
                 "adversarial": ("--run-adversarial", "adversarial test")}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # A test in several opt-in suites runs only when each of them is asked for.
    for marker, (option, what) in OPT_IN_SUITES.items():
        if config.getoption(option):
            continue
        skip = pytest.mark.skip(reason=f"{what}: run with {option}")
        for item in items:
            if item.get_closest_marker(marker) is not None:
                item.add_marker(skip)

