"""The startup gate's bound from the environment, and its wait (pure logic, no processes)."""

from __future__ import annotations

import threading
import time

import pytest

from faultplane_agent import protocol, runtime
from faultplane_agent.publish_hook import StartupGate


@pytest.mark.parametrize(("value", "expected"), [
    (None, 2.0), ("0", 0.0), ("5.5", 5.5), ("60", 60.0),
    ("-1", 2.0), ("61", 2.0), ("nan", 2.0), ("soon", 2.0), ("", 2.0)])
def test_the_bound_comes_from_the_environment_within_range(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
        value: str | None, expected: float) -> None:
    if value is None:
        monkeypatch.delenv(protocol.ENV_STARTUP_GATE, raising=False)
    else:
        monkeypatch.setenv(protocol.ENV_STARTUP_GATE, value)
    assert runtime.startup_gate_s() == expected
    out_of_range = value is not None and expected == 2.0
    assert (protocol.ENV_STARTUP_GATE in caplog.text) == out_of_range


def test_the_gate_waits_until_synced_and_never_past_its_deadline() -> None:
    synced = threading.Event()
    gate = StartupGate(synced, time.monotonic() + 30)
    assert not gate.is_open
    threading.Timer(0.05, synced.set).start()
    gate.wait()  # returns at the sync, long before the deadline
    assert gate.is_open
    expired = StartupGate(threading.Event(), time.monotonic() - 1)
    assert expired.is_open
    expired.wait()  # past its deadline: no wait at all
