"""The shim's publish numbering: each number given once when a publisher's publishes
come from more than one thread (the owner-thread numbering of
native/src/fp_publish_number.h switches to shared mid-stream). Threads publishing on one
C publisher from the start, in a real process under a seeded drop:
test_native.py::test_concurrent_publishes_on_one_native_publisher_are_each_numbered_once."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from faultplane_agent import native
from tests.helpers import ROOT
from tests.native import require_native_layer

pytestmark = [pytest.mark.system, pytest.mark.native]

NATIVE_SRC = ROOT / "native" / "src"


@pytest.mark.parametrize(("rounds", "threads"), [(20000, 2), (5000, 3)])
def test_owner_numbering_switched_mid_stream_gives_each_number_once(
        tmp_path: Path, rounds: int, threads: int) -> None:
    # native/tests/publish_number_stress.c: an owner numbering alone, the others
    # switching the count to shared while it numbers (and all starting at once), every
    # round's numbers 1..total each given once. Without its membarrier it fails in every
    # run (x86 lets the owner's mark and its look at the mode pass each other); without
    # the switch's wait for the owner in most (the window is the owner's nanosecond
    # between its look and its store, hit only while both threads run at once).
    require_native_layer()
    exe = tmp_path / "publish_number_stress"
    sanitize = list(native.SANITIZE_FLAGS) if native.sanitizing() else []
    subprocess.run(["cc", "-O2", "-std=gnu11", "-Wall", "-Wextra", "-Werror", "-pthread",
                    *sanitize, f"-I{NATIVE_SRC}", "-o", str(exe),
                    str(ROOT / "native" / "tests" / "publish_number_stress.c"),
                    str(NATIVE_SRC / "publish_number.c")],
                   check=True, capture_output=True, text=True)
    done = subprocess.run([str(exe), str(rounds), str(threads), "2000"], capture_output=True,
                          text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.startswith(f"ok {rounds} "), done.stdout

