"""reject_parameters across real processes: an rclpy node with parameters
(examples/nodes/param_node.py) and parameter clients in processes of their own
(examples/nodes/param_client.py: SetParameters as ``ros2 param set`` sends it,
SetParametersAtomically, rclpy's AsyncParameterClient), and the node's own sets.
"""

from __future__ import annotations

import json
import signal
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

from faultplane import Coordinator, FaultLimitError, reject_parameters
from tests.detached import detached_processes
from tests.helpers import PYTHON, node_script, wait_until
from tests.system.test_reliability import assert_nothing_installed, session_env

pytestmark = pytest.mark.system

REASON = "frozen by the test"


def start_param_node(coord: Coordinator, tmp: Path, name: str = "param_node") -> Path:
    out = tmp / f"{name}.txt"
    coord.spawn([PYTHON, node_script("param_node.py"), "--name", name, "--out", str(out)])
    coord.wait_for([f"/{name}"], 60)
    return out


def set_once(coord: Coordinator, tmp: Path, via: str, *assignments: str,
             node: str = "/param_node") -> list[dict[str, Any]]:
    """One call of a parameter client process; the results it got."""
    out = tmp / f"client_{via}_{time.monotonic_ns()}.txt"
    argv = [PYTHON, node_script("param_client.py"), "--node", node, "--via", via,
            "--out", str(out)]
    for assignment in assignments:
        argv += ["--set", assignment]
    coord.spawn(argv, agent=False)
    line = wait_until(lambda: out.exists() and out.read_text().strip(), 60,
                      f"the {via} client's answer")
    results = json.loads(line.splitlines()[0])["results"]
    assert results is not None, f"the {via} call was not answered"
    return list(results)


def lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def self_set(coord: Coordinator, out: Path, assignment: str) -> str:
    """Make the node set its own parameter (through its topic); the line it wrote."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import String

    name = assignment.split("=", 1)[0]
    context = Context()
    rclpy.init(context=context, domain_id=coord.domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("self_set_sender", context=context)
    try:
        pub = node.create_publisher(String, "/param_node/self_set", 10)
        wait_until(lambda: pub.get_subscription_count() > 0, 30, "the node's self_set topic")
        pub.publish(String(data=assignment))  # once: each message is one set
        return wait_until(lambda: next((line for line in lines(out)
                                        if line.startswith(f"self {name} ")), None),
                          30, "the node's own set_parameters")
    finally:
        node.destroy_node()
        context.try_shutdown()


def test_rejects_the_named_parameters_whoever_sets_them(faultplane: Coordinator,
                                                        tmp_path: Path) -> None:
    out = start_param_node(faultplane, tmp_path)
    with reject_parameters("/param_node", ["max_speed"], reason=REASON) as fault:
        # SetParameters (ros2 param set): one result per parameter, only max_speed refused.
        assert set_once(faultplane, tmp_path, "set", "max_speed=2.0", "mode=manual") == [
            {"successful": False, "reason": REASON}, {"successful": True, "reason": ""}]
        # SetParametersAtomically: one rejected name refuses the whole set.
        assert set_once(faultplane, tmp_path, "atomic", "max_speed=3.0", "mode=dock") == [
            {"successful": False, "reason": REASON}]
        # rclpy's AsyncParameterClient (another node's client).
        assert set_once(faultplane, tmp_path, "client", "max_speed=4.0") == [
            {"successful": False, "reason": REASON}]
        # The node's own call.
        assert self_set(faultplane, out, "max_speed=5.0") == f"self max_speed False {REASON}"
        counters = fault.read_counters().total
        assert fault.placement == "node" and fault.nodes == ["/param_node"]
    # Only the set that went through reached the node's own callback.
    assert [line for line in lines(out) if line.startswith("accepted")] == [
        "accepted mode manual"]
    final = fault.counters.total
    assert counters["rejected"] == final["rejected"] == 5  # 1 + 2 (atomic) + 1 + 1
    assert final["passed"] == 1 and final["seen"] == 6
    # After the block every set goes through again.
    assert set_once(faultplane, tmp_path, "set", "max_speed=2.0") == [
        {"successful": True, "reason": ""}]
    assert "accepted max_speed 2.0" in lines(out)
    assert_nothing_installed(faultplane)


def test_names_none_rejects_every_parameter_of_that_node_only(
        faultplane: Coordinator, tmp_path: Path) -> None:
    start_param_node(faultplane, tmp_path)
    with reject_parameters("/param_node") as fault:
        assert set_once(faultplane, tmp_path, "set", "mode=manual", "max_speed=1.0") == [
            {"successful": False, "reason": fault.params["reason"]}] * 2
        # A node started during the block (it declares its parameters as usual) that the
        # block does not name is not reached.
        late_out = start_param_node(faultplane, tmp_path, "late_node")
        assert set_once(faultplane, tmp_path, "set", "mode=x", node="/late_node") == [
            {"successful": True, "reason": ""}]
        assert "accepted mode x" in lines(late_out)
    assert fault.counters.total["rejected"] == 2


def test_bad_input_is_refused_and_nothing_installed(faultplane: Coordinator,
                                                    tmp_path: Path) -> None:
    start_param_node(faultplane, tmp_path)
    with pytest.raises(LookupError, match=r"node /nope is not on the ROS graph .*"
                                          r"visible nodes: .*/param_node"):
        with reject_parameters("/nope"):
            pytest.fail("the block body must not run")
    with pytest.raises(TypeError, match="names must be a list"):
        reject_parameters("/param_node", "max_speed")
    with pytest.raises(ValueError, match="names is empty"):
        reject_parameters("/param_node", [])
    with pytest.raises(ValueError, match="names must be non-empty strs, got ''"):
        reject_parameters("/param_node", [""])
    with pytest.raises(TypeError, match="reason must be a str"):
        reject_parameters("/param_node", reason=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="reason must be a str of at most 1000"):
        reject_parameters("/param_node", reason="x" * 1001)
    with pytest.raises(ValueError, match="node name"):
        reject_parameters("param_node")
    # A node on the graph whose process has no agent: nothing could act on it.
    faultplane.spawn([PYTHON, node_script("param_node.py"), "--name", "bare_node"],
                     agent=False)
    faultplane.wait_for_graph(["/bare_node"], 60)
    with pytest.raises(LookupError, match=r"node /bare_node is on the ROS graph but no agent "
                                          r"hosts it .* Nodes with an agent: .*/param_node"):
        with reject_parameters("/bare_node"):
            pytest.fail("the block body must not run")
    blocks = [reject_parameters("/param_node", [f"p{i}"]) for i in range(9)]
    for block in blocks[:8]:
        block.__enter__()
    try:
        with pytest.raises(FaultLimitError, match="9 concurrent reject_parameters"):
            blocks[8].__enter__()
    finally:
        for block in reversed(blocks[:8]):
            block.__exit__(None, None, None)
    assert_nothing_installed(faultplane)


# A coordinator in its own process, SIGKILLed by the test while max_speed is rejected.
COORDINATOR_PROCESS = textwrap.dedent("""
    import pathlib, sys, threading, time
    from faultplane import Coordinator, reject_parameters
    run = pathlib.Path(sys.argv[1])
    coord = Coordinator(run_dir=run, in_process_agent=False).start()
    (run / "ready").write_text("1")
    coord.wait_for(["/fs_param_node"], timeout=60)
    reject_parameters("/fs_param_node", ["max_speed"], reason="fs").__enter__()
    # Written whole, then renamed: the test reads it as soon as it exists.
    (run / "installed.part").write_text(str(time.time_ns()))
    (run / "installed.part").replace(run / "installed")
    threading.Event().wait()
""")


def test_coordinator_sigkilled_mid_block_restores_parameter_sets(tmp_path: Path) -> None:
    run_dir, script = tmp_path / "run", tmp_path / "coordinator_process.py"
    script.write_text(COORDINATOR_PROCESS)
    calls = tmp_path / "fs_client.txt"

    def answers() -> list[tuple[int, bool]]:
        found = []
        for line in lines(calls):
            record = json.loads(line)
            if record["results"] is not None:
                found.append((int(record["t"]), bool(record["results"][0]["successful"])))
        return found

    with detached_processes(tmp_path) as detached:
        coordinator = detached.popen([PYTHON, str(script), str(run_dir)], "coordinator")
        wait_until((run_dir / "ready").exists, 60, "the coordinator process to start")
        env = session_env(run_dir)
        node = detached.popen([PYTHON, node_script("param_node.py"), "--name",
                               "fs_param_node"], "fs_param_node", env)
        installed = run_dir / "installed"
        wait_until(installed.exists, 90, "the coordinator process to open its block")
        installed_ns = int(installed.read_text())
        detached.popen([PYTHON, node_script("param_client.py"), "--node", "/fs_param_node",
                        "--set", "max_speed=2.0", "--out", str(calls), "--continuous",
                        "--timeout-s", "1.0"], "fs_client", env)
        during = wait_until(lambda: len(a := [x for x in answers() if x[0] > installed_ns])
                            >= 3 and a, 60, "three answered sets in the block")
        assert not any(ok for _, ok in during), during
        killed_ns = time.time_ns()
        coordinator.send_signal(signal.SIGKILL)
        coordinator.wait(10)
        accepted = wait_until(lambda: [t for t, ok in answers() if ok and t > killed_ns], 10,
                              "an accepted set after the coordinator's SIGKILL")
        restored_ms = (accepted[0] - killed_ns) / 1e6
        print(f"parameter sets restored {restored_ms:.0f} ms after the coordinator's SIGKILL")
        assert restored_ms < 2500
        assert node.poll() is None, "the node died"
