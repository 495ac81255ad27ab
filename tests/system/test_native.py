"""rmw_faultplane with real processes: C nodes on rcl and rclpy nodes, on the shim and off it."""

from __future__ import annotations

from pathlib import Path

import psutil
import pytest

from faultplane import Coordinator, NodeProcess, drop_messages, launch
from faultplane_agent import native
from faultplane_agent.seeded import SeededChoice
from tests.helpers import PYTHON, node_script, received, wait_until
from tests.native import c_node, require_native_layer

pytestmark = [pytest.mark.system, pytest.mark.native]


@pytest.fixture(scope="module")
def build_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    require_native_layer()
    return tmp_path_factory.mktemp("c_nodes")


def consecutive(values: list[str], at_least: int) -> bool:
    """At least ``at_least`` values, each one more than the one before (nothing lost)."""
    numbers = [int(v) for v in values]
    return len(numbers) >= at_least and numbers == list(range(numbers[0], numbers[-1] + 1))


def maps_the_shim(pid: int) -> bool:
    library = str(native.library_path())
    return any(m.path == library for m in psutil.Process(pid).memory_maps())


def test_a_c_talker_on_the_shim_reaches_an_rclpy_listener(faultplane: Coordinator,
                                                          build_dir: Path,
                                                          tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
    talker = faultplane.spawn([c_node("talker", build_dir), "c_talker", "/chatter", "0", "20",
                               "1"], native=True)
    wait_until(lambda: len(received(out)) >= 20, 30, "20 messages of the C talker")
    assert consecutive(received(out), 20), received(out)
    assert maps_the_shim(talker.pid)


def test_an_rclpy_talker_on_the_shim_reaches_a_c_listener(faultplane: Coordinator,
                                                         build_dir: Path,
                                                         tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    listener = faultplane.spawn([c_node("listener", build_dir), "c_listener", "/chatter",
                                 str(out)], native=True)
    talker = faultplane.spawn([PYTHON, node_script("talker.py"), "--wait-subscribers", "1"],
                              native=True)
    wait_until(lambda: len(received(out)) >= 20, 30, "20 messages of the rclpy talker")
    assert consecutive(received(out), 20), received(out)
    assert maps_the_shim(listener.pid) and maps_the_shim(talker.pid)


def test_c_to_c_through_the_shim_with_a_declared_graph(faultplane: Coordinator,
                                                      build_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    launch(faultplane, [
        NodeProcess([c_node("listener", build_dir), "c_listener", "/chatter", str(out)],
                    nodes=["/c_listener"], native=True),
        NodeProcess([c_node("talker", build_dir), "c_talker", "/chatter", "0", "20", "1"],
                    nodes=["/c_talker"], native=True),
    ])
    wait_until(lambda: len(received(out)) >= 20, 30, "20 messages from C to C")
    assert consecutive(received(out), 20), received(out)


@pytest.mark.parametrize(("delegate", "says"), [
    ("rmw_nowhere", "cannot load the rmw delegate librmw_nowhere.so"),
    ("../evil", "is not an rmw implementation's name"),
    ("rmw_faultplane", "names rmw_faultplane itself"),
])
def test_a_delegate_that_cannot_be_used_is_one_clear_error_at_init(
        faultplane: Coordinator, build_dir: Path, delegate: str, says: str) -> None:
    for argv in ([c_node("talker", build_dir), "c_talker", "/chatter", "1", "10"],
                 [PYTHON, "-c", "import rclpy; rclpy.init()"]):
        child = faultplane.spawn(argv, native=True,
                                 env={native.ENV_DELEGATE: delegate})
        code = child.wait(30)
        log = child.log_tail(50)
        assert code is not None and code > 0, f"exit {code}: {log}"  # an error, not a signal
        assert log.count("rmw_faultplane: ") == 1, log
        assert says in log, log


def heard_past(path: Path, last: int, timeout: float = 30.0) -> list[int]:
    """The sequence numbers a listener recorded up to ``last``, once it heard one past it."""
    wait_until(lambda: any(int(h) > last for h in received(path)), timeout,
               f"a message past {last} in {path.name} (have {len(received(path))})")
    return [int(h) for h in received(path) if int(h) <= last]


@pytest.mark.parametrize("publisher", ["c", "rclpy"])
def test_a_native_drop_takes_the_sequence_numbers_the_python_one_does(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str) -> None:
    count, seed = 200, 7
    expected = [seq for seq in range(1, count + 1)
                if not SeededChoice(0.5, seed, "/chatter").chooses_published("/talker#0", seq)]
    out = tmp_path / "heard.txt"
    talker = ([c_node("talker", build_dir), "talker", "/chatter", "0", "5", "1"]
              if publisher == "c" else
              [PYTHON, node_script("talker.py"), "--rate", "200", "--wait-subscribers", "1"])
    # The talker publishes once the listener, started inside the block, is matched.
    child = faultplane.spawn(talker, native=True)
    faultplane.wait_for(["/talker"])
    with drop_messages("/chatter", 0.5, seed=seed) as fault:
        assert fault.placement == "publisher"
        faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
        heard = heard_past(out, count)
        counters = fault.read_counters()
        (agent,) = [a for a in faultplane.agents() if "/talker" in a.nodes]
        installed = {f["fault_id"] for f in agent.faults}
    assert heard == expected
    assert counters.seen > count and counters.dropped >= count - len(expected)
    assert agent.pid == child.pid and fault.fault_id in installed
    assert agent.faults == []  # removed at exit
    faulted = {pid for pid, c in fault.counters.per_process.items() if c["seen"]}
    assert faulted == {child.pid}, fault.counters.per_process
