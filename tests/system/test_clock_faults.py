"""skew_clock and jump_clock across real processes: rclpy nodes reading their ROS clock
(examples/nodes/clock_node.py, one with a jump callback), a use_sim_time node fed by a
simulator's /clock (sim_clock.py), and the fail-safe after a coordinator's SIGKILL.
"""

from __future__ import annotations

import signal
import statistics
import textwrap
import time
from pathlib import Path

import pytest

from faultplane import Coordinator, FaultLimitError, corrupt_topic, jump_clock, skew_clock
from tests.detached import detached_processes
from tests.helpers import PYTHON, node_script, wait_until
from tests.system.test_reliability import assert_nothing_installed, session_env

pytestmark = pytest.mark.system

# A node writes time.time_ns() and then reads its clock: a preemption between the two (tens
# of ms on a loaded machine) shows as a deviation. Checks on every reading allow this
# much; checks to the millisecond take the median of the readings.
PREEMPTED_S = 0.5


def near(deviations: list[float], expected: float, within: float = 0.02) -> bool:
    """The readings' deviations sit at ``expected``: their median within ``within``, each
    within PREEMPTED_S."""
    return (abs(statistics.median(deviations) - expected) <= within
            and all(abs(d - expected) < PREEMPTED_S for d in deviations))


class ClockLog:
    """What a clock_node.py wrote: readings (wall ns, ROS ns) per node, jump callbacks."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def _lines(self) -> list[list[str]]:
        if not self.path.exists():
            return []
        text = self.path.read_text()
        complete = text[:text.rfind("\n") + 1]  # not a line still being written
        return [line.split(" ") for line in complete.splitlines()]

    def readings(self, node: str, after_ns: int = 0) -> list[tuple[int, int]]:
        return [(int(p[2]), int(p[3])) for p in self._lines()
                if p[0] == "now" and p[1] == node and len(p) == 4 and int(p[2]) > after_ns]

    def deviations_s(self, node: str, after_ns: int = 0) -> list[float]:
        """The node's ROS clock minus wall time, per reading, in seconds."""
        return [(ros - wall) / 1e9 for wall, ros in self.readings(node, after_ns)]

    def jumps(self, after_ns: int = 0) -> list[tuple[str, int, int]]:
        """(pre|post, wall ns, delta ns: 0 for pre) of each jump callback."""
        return [(p[0], int(p[2]), int(p[3]) if p[0] == "post" else 0) for p in self._lines()
                if p[0] in ("pre", "post") and int(p[2]) > after_ns]

    def post_kinds(self) -> list[str]:
        return [p[4] for p in self._lines() if p[0] == "post" and len(p) == 5]

    def wait_readings(self, node: str, after_ns: int, count: int) -> list[tuple[int, int]]:
        return wait_until(lambda: len(r := self.readings(node, after_ns)) >= count and r, 30,
                          f"{count} clock readings of {node}")


def start_clock_node(coord: Coordinator, tmp: Path, name: str = "clock_a",
                     second: str | None = None, *extra: str) -> ClockLog:
    log = ClockLog(tmp / f"{name}.txt")
    argv = [PYTHON, node_script("clock_node.py"), "--name", name, "--out", str(log.path)]
    if second:
        argv += ["--second", second]
    coord.spawn([*argv, *extra])
    coord.wait_for([f"/{name}"] + ([f"/{second}"] if second else []), 60)
    log.wait_readings(f"/{name}", 0, 2)
    return log


def test_skew_offsets_and_scales_the_targeted_clock_only(faultplane: Coordinator,
                                                         tmp_path: Path) -> None:
    log = start_clock_node(faultplane, tmp_path, "clock_a", "clock_b")
    before = time.time_ns()
    with skew_clock("/clock_a", offset_s=5.0, rate=2.0) as fault:
        entered = time.time_ns()
        # The entry's step of +5 s ran the jump callbacks before the barrier returned.
        assert [(k, d) for k, _, d in log.jumps(before)] == [("pre", 0), ("post", 5_000_000_000)]
        readings = log.wait_readings("/clock_a", entered, 40)  # ~2 s at 20 Hz
        other = log.deviations_s("/clock_b", entered)
        counters = fault.read_counters().total
        assert fault.placement == "node" and fault.nodes == ["/clock_a"]
        leaving = time.time_ns()
    left = time.time_ns()
    (wall0, ros0), (wall1, ros1) = readings[0], readings[-1]
    rate = (ros1 - ros0) / (wall1 - wall0)
    assert rate == pytest.approx(2.0, abs=0.05), readings  # preemptions over ~2 s
    # origin + 5 s + 2 * elapsed: the deviation at a reading is 5 s plus the time since
    # the fault reached the node (between `before` and `entered`), less the rate's part.
    since_origin = [(ros - wall) / 1e9 - 5.0 - (wall - entered) / 1e9 for wall, ros in readings]
    assert 0.0 <= statistics.median(since_origin) <= (entered - before) / 1e9 + 0.02
    assert other and near(other, 0.0), other  # the second node: real time
    assert counters["skewed"] >= 20 and counters["jumps"] == 2
    # The exit steps back to real time: minus the deviation then (5 s + the drift).
    exit_jumps = log.jumps(leaving)
    assert [k for k, _, _ in exit_jumps] == ["pre", "post"]
    back_s = exit_jumps[1][2] / 1e9
    drift_max = (left - before) / 1e9
    assert -(5.0 + drift_max + 0.01) <= back_s <= -(5.0 + (leaving - entered) / 1e9 - 0.01)
    assert set(log.post_kinds()) == {"ROS_TIME_NO_CHANGE"}
    after = log.wait_readings("/clock_a", left, 5)
    assert near([(ros - wall) / 1e9 for wall, ros in after], 0.0), after
    assert_nothing_installed(faultplane)


def test_jump_back_and_forth_fires_callbacks_past_their_threshold(
        faultplane: Coordinator, tmp_path: Path) -> None:
    log = start_clock_node(faultplane, tmp_path)
    before = time.time_ns()
    with jump_clock(["/clock_a"], -2.0) as fault:
        entered = time.time_ns()
        assert [(k, d) for k, _, d in log.jumps(before)] == [
            ("pre", 0), ("post", -2_000_000_000)]
        during = [(ros - wall) / 1e9
                  for wall, ros in log.wait_readings("/clock_a", entered, 3)]
        assert near(during, -2.0), during
        assert fault.params == {"offset_s": -2.0, "rate": 1.0}
        leaving = time.time_ns()
    assert [(k, d) for k, _, d in log.jumps(leaving)] == [("pre", 0), ("post", 2_000_000_000)]
    # A jump smaller than the callbacks' threshold (0.5 s) moves the clock silently.
    small = time.time_ns()
    with jump_clock("/clock_a", 0.2):
        shifted = log.wait_readings("/clock_a", time.time_ns(), 3)
    assert near([(ros - wall) / 1e9 for wall, ros in shifted], 0.2), shifted
    assert log.jumps(small) == []
    assert_nothing_installed(faultplane)


def test_use_sim_time_node_reads_skewed_sim_time(faultplane: Coordinator,
                                                 tmp_path: Path) -> None:
    faultplane.spawn([PYTHON, node_script("sim_clock.py"), "--start-s", "1000"])
    faultplane.wait_for(["/sim_clock"], 60)
    log = start_clock_node(faultplane, tmp_path, "sim_node", None, "--ros-args", "-p",
                           "use_sim_time:=true")
    # Sim time: ~1000 s plus the simulator's age, far from wall time.
    sim = wait_until(lambda: [r for r in log.readings("/sim_node") if r[1] > 900e9][-5:],
                     30, "sim-time readings")
    base = [(ros - wall) / 1e9 for wall, ros in sim]
    with skew_clock("/sim_node", offset_s=10.0):
        during = [(ros - wall) / 1e9 for wall, ros in
                  log.wait_readings("/sim_node", time.time_ns(), 5)]
    # The readings' lag behind wall time (sim time follows /clock at 100 Hz) varies by ms.
    shift = statistics.median(during) - statistics.median(base)
    assert shift == pytest.approx(10.0, abs=0.1), (base, during)
    after = log.wait_readings("/sim_node", time.time_ns(), 5)
    back = statistics.median((ros - wall) / 1e9 for wall, ros in after)
    assert back == pytest.approx(statistics.median(base), abs=0.1), (base, after)
    # The documented way to shift sim time for every node, timers included: /clock itself.
    before = time.time_ns()
    with corrupt_topic("/clock", ten_seconds_ahead):
        shifted = [(ros - wall) / 1e9 for wall, ros in
                   log.wait_readings("/sim_node", time.time_ns() + 200_000_000, 5)]
        # rcl ran the node's jump callback itself (TimeSource set the new time).
        posts = wait_until(lambda: [d for k, _, d in log.jumps(before) if k == "post"], 10,
                           "rcl's jump callback")
    assert statistics.median(shifted) - back == pytest.approx(10.0, abs=0.1), shifted
    assert posts[0] == pytest.approx(10e9, abs=0.1e9)


def ten_seconds_ahead(msg):  # type: ignore[no-untyped-def]
    msg.clock.sec += 10
    return msg


def test_clock_faults_refuse_bad_input_with_nothing_installed(faultplane: Coordinator,
                                                              tmp_path: Path) -> None:
    start_clock_node(faultplane, tmp_path)
    for make, error, message in [
        (lambda: skew_clock("/clock_a", offset_s=float("nan")), ValueError,
         "offset_s must be finite"),
        (lambda: skew_clock("/clock_a", offset_s="1"), TypeError, "offset_s must be a number"),
        (lambda: skew_clock("/clock_a", offset_s=4e7), ValueError, "offset_s must be within"),
        (lambda: skew_clock("/clock_a", rate=0.0), ValueError, r"rate must be within \(0, 1000\]"),
        (lambda: skew_clock("/clock_a", rate=-1.0), ValueError, "rate must be within"),
        (lambda: skew_clock("/clock_a", rate=1001), ValueError, "rate must be within"),
        (lambda: skew_clock([], 1.0), ValueError, "nodes is empty"),
        (lambda: skew_clock(["/clock_a", "/clock_a"], 1.0), ValueError, "names a node twice"),
        (lambda: skew_clock(42, 1.0), TypeError, "nodes must be a node name or a list"),
        (lambda: skew_clock("clock_a", 1.0), ValueError, "node name"),
        (lambda: jump_clock("/clock_a", 0.0), ValueError, "offset_s must not be 0"),
    ]:
        with pytest.raises(error, match=message):
            make()
    with pytest.raises(LookupError, match=r"node /nope is not on the ROS graph .*"
                                          r"visible nodes: .*/clock_a"):
        with skew_clock(["/clock_a", "/nope"], 1.0):
            pytest.fail("the block body must not run")
    with skew_clock("/clock_a", 1.0):
        with pytest.raises(FaultLimitError, match="the clock of /clock_a is already skewed"):
            with jump_clock("/clock_a", 2.0):
                pytest.fail("the block body must not run")
    assert_nothing_installed(faultplane)


# A coordinator in its own process, SIGKILLed by the test while /fs_clock is 30 s ahead.
COORDINATOR_PROCESS = textwrap.dedent("""
    import pathlib, sys, threading, time
    from faultplane import Coordinator, skew_clock
    run = pathlib.Path(sys.argv[1])
    coord = Coordinator(run_dir=run, in_process_agent=False).start()
    (run / "ready").write_text("1")
    coord.wait_for(["/fs_clock"], timeout=60)
    skew_clock("/fs_clock", offset_s=30.0).__enter__()
    # Written whole, then renamed: the test reads it as soon as it exists.
    (run / "installed.part").write_text(str(time.time_ns()))
    (run / "installed.part").replace(run / "installed")
    threading.Event().wait()
""")


def test_coordinator_sigkilled_mid_block_restores_the_clock(tmp_path: Path) -> None:
    run_dir, script = tmp_path / "run", tmp_path / "coordinator_process.py"
    script.write_text(COORDINATOR_PROCESS)
    log = ClockLog(tmp_path / "fs_clock.txt")
    with detached_processes(tmp_path) as detached:
        coordinator = detached.popen([PYTHON, str(script), str(run_dir)], "coordinator")
        wait_until((run_dir / "ready").exists, 60, "the coordinator process to start")
        node = detached.popen([PYTHON, node_script("clock_node.py"), "--name", "fs_clock",
                               "--out", str(log.path)], "fs_clock", session_env(run_dir))
        installed = run_dir / "installed"
        wait_until(installed.exists, 90, "the coordinator process to open its block")
        during = log.wait_readings("/fs_clock", int(installed.read_text()), 3)
        assert near([(ros - wall) / 1e9 for wall, ros in during], 30.0), during
        killed_ns = time.time_ns()
        coordinator.send_signal(signal.SIGKILL)
        coordinator.wait(10)
        restored = wait_until(lambda: [wall for wall, ros in log.readings("/fs_clock", killed_ns)
                                       if abs(ros - wall) < 50_000_000], 10,
                              "a real-time reading after the coordinator's SIGKILL")
        restored_ms = (restored[0] - killed_ns) / 1e6
        print(f"clock restored {restored_ms:.0f} ms after the coordinator's SIGKILL")
        assert restored_ms < 2500
        # The way back was a step of -30 s: the node's jump callback saw it.
        assert [(k, round(d / 1e9)) for k, _, d in log.jumps(killed_ns)] == [
            ("pre", 0), ("post", -30)]
        assert node.poll() is None, "the node died"
