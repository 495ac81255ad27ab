"""Helpers for faultplane's tests: bounded waits on conditions, the example nodes."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

ROOT = Path(__file__).resolve().parent.parent
NODES = ROOT / "examples" / "nodes"
PYTHON = sys.executable
# The console script pip installed next to this interpreter.
FAULTPLANE = str(Path(PYTHON).parent / "faultplane")

T = TypeVar("T")


def node_script(name: str) -> str:
    return str(NODES / name)


def wait_until(condition: Callable[[], T], timeout: float, what: str,
               interval: float = 0.02) -> T:
    """Poll ``condition`` until it returns something truthy; fail naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            pytest.fail(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)


def received(path: Path) -> list[str]:
    """The ``data`` fields a listener.py recorded, in arrival order."""
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    return [line.split(" ", 1)[0] for line in lines if line.strip()]


def shell_env() -> dict[str, str]:
    """The environment of a fresh shell: none of what a coordinator exports to its process."""
    return {k: v for k, v in os.environ.items()
            if not k.startswith(("FAULTPLANE_", "ROS_", "FASTDDS_"))
            and k not in ("AMENT_PREFIX_PATH", "_ROS_WHEELS_BOOTSTRAP_COMPLETE",
                          "LD_LIBRARY_PATH")}
