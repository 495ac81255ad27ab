"""The shim's publish numbering: each number given once when a publisher's publishes
come from more than one thread (the owner-thread numbering of
native/src/fp_publish_number.h switches to shared mid-stream). Threads publishing on one
C publisher from the start, in a real process under a seeded drop:
test_native.py::test_concurrent_publishes_on_one_native_publisher_are_each_numbered_once;
an rclpy node's threads on the shim: the last test here."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from faultplane import Coordinator, drop_messages
from faultplane_agent import native
from faultplane_agent.seeded import SeededChoice
from tests.helpers import ROOT, multithreaded_talker_graph, received, wait_until
from tests.native import require_native_layer, wait_for_publisher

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



def test_an_rclpy_node_on_the_shim_publishing_from_five_threads_is_dropped_by_the_seed(
        faultplane: Coordinator, tmp_path: Path) -> None:
    # examples/nodes/mt_talker.py on the shim, without a Python agent: three threads and
    # two timers on one publisher. Every publish is numbered once and seen once, and the
    # seed drops exactly the numbers SeededChoice names, as for a C publisher.
    require_native_layer()
    out, go, stop, done = multithreaded_talker_graph(faultplane, tmp_path, 100, native=True)
    # Its relay announces the publisher a moment after the graph lists it (an install
    # waits for that at most 0.5 s): announced first, the fault sits at it from the start.
    wait_for_publisher(faultplane, "/mt_talker", "/mt")
    with drop_messages("/mt", 0.3, seed=11) as drop:
        assert drop.placement == "publisher"
        go.touch()
        wait_until(lambda: len(received(out)) >= 1000, 60, "1000 messages on /mt")
        stop.touch()
        report = json.loads(wait_until(lambda: done.exists() and done.read_text(), 30,
                                       "the multi-threaded talker's report"))
        counters = drop.read_counters()
    assert report["errors"] == [] and report["in_flight"] == 0, report
    published = sum(report["published"].values())
    choice = SeededChoice(0.3, 11, "/mt")
    dropped = sum(1 for n in range(1, published + 1)
                  if choice.chooses_published("/mt_talker#0", n))
    assert (counters.seen, counters.dropped) == (published, dropped), counters.per_process
    wait_until(lambda: len(received(out)) >= published - dropped, 30,
               f"{published - dropped} messages on /mt")
    got = received(out)
    assert len(got) == len(set(got)) == published - dropped
