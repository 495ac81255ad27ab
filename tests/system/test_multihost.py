"""A graph across hosts: the rig's network namespaces (tests/rig.py), a coordinator on
one host, nodes on the others.

Run with ``pytest -m multihost --run-multihost tests/system/test_multihost.py`` (root).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from examples.robot.graph import RECOVERY_AFTER_RESPAWN_S
from tests.helpers import (
    FAULTPLANE,
    PYTHON,
    make_test_certs,
    node_script,
    shell_env,
    wait_until,
)
from tests.rig import Rig, RigUnavailable

pytestmark = [pytest.mark.system, pytest.mark.multihost]

COORDINATOR_PORT = 7447
START_S = 90.0  # a scenario: nodes on three hosts come up on a loaded 2-core machine


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    """Three hosts, "base" (the coordinator's), "robot1" and "robot2"; torn down at the end."""
    try:
        with Rig(["base", "robot1", "robot2"], tmp_path) as built:
            yield built
    except RigUnavailable as exc:
        pytest.skip(str(exc))


def start_scenario(rig: Rig, tmp_path: Path, scenario: str, *extra: str,
                   router: tuple[str, str] | None = None, protocol: str = "tcp"
                   ) -> tuple[subprocess.Popen[bytes], Path]:
    """The coordinator's scenario on "base" (listening there, or dialing ``router``: a
    (host, endpoint), the router started there); returns it and its session file."""
    log = tmp_path / "scenario.log"
    where = (["--router", router[1]] if router is not None
             else ["--listen", rig["base"].endpoint(COORDINATOR_PORT, protocol)])
    proc = rig["base"].popen([PYTHON, "-m", "tests.multihost_scenarios", scenario,
                              "--dir", str(tmp_path), *where, *extra],
                             env=shell_env(), log=log)
    if router is not None:  # the coordinator waits for its router: start it now
        auth = tmp_path / "run" / "zenoh-auth"
        wait_until(lambda: auth.exists() or proc.poll() is not None, 60,
                   "the run's zenoh-auth (the router's dictionary)")
        rig[router[0]].popen([FAULTPLANE, "router", "--listen", router[1], "--auth-file",
                              str(auth)], env=shell_env(), log=tmp_path / "router.log")
    session_file = tmp_path / "run" / "session.json"
    wait_until(lambda: session_file.exists() or proc.poll() is not None, 60,
               "the coordinator's session.json on base")
    assert proc.poll() is None, log.read_text()
    return proc, session_file


def joined(rig: Rig, host: str, session_file: Path, argv: list[str],
           log: Path) -> subprocess.Popen[bytes]:
    """``argv`` on ``host``, joining the run as the documented flow does."""
    return rig[host].popen([FAULTPLANE, "run", "--session-file", str(session_file), "--",
                            *argv], env=shell_env(), log=log)


def finish(proc: subprocess.Popen[bytes], tmp_path: Path) -> dict[str, object]:
    log = tmp_path / "scenario.log"
    try:
        code = proc.wait(START_S + 60)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the scenario did not end:\n{log.read_text()[-4000:]}")
    assert code == 0, f"the scenario failed ({code}):\n{log.read_text()[-6000:]}"
    result: dict[str, object] = json.loads((tmp_path / "result.json").read_text())
    return result


def test_rig_isolates_hosts_and_is_torn_down(tmp_path: Path) -> None:
    try:
        rig = Rig(["one", "two"], tmp_path)
    except RigUnavailable as exc:
        pytest.skip(str(exc))
    with pytest.raises(ZeroDivisionError), rig:
        names = {h: rig[h].run(["hostname"]).stdout.strip() for h in ("one", "two")}
        assert names == {"one": "one", "two": "two"}
        # PID 1 of each host is its own init; no process of the machine is visible there.
        ps = rig["one"].run(["ps", "-e", "-o", "pid=,comm="]).stdout.split("\n")
        pids = {int(line.split()[0]) for line in ps if line.strip()}
        assert 1 in pids and len(pids) < 10, ps
        # The hosts reach each other over the bridge; the machine's namespace has no
        # address of the rig's subnet.
        ping = rig["one"].run([PYTHON, "-c", (
            "import socket; s = socket.create_connection(('{}', 9), 2)"
        ).format(rig["two"].address)])
        assert "refused" in ping.stderr, ping.stderr  # reached: nothing listens on port 9
        own = subprocess.run(["ip", "-o", "addr"], capture_output=True, text=True).stdout
        assert "10.77.0." not in own
        created = rig.namespaces()
        1 / 0  # noqa: B018  # a failing test: the teardown runs all the same
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not [ns for ns in created if ns in listed], listed
    assert all(p.poll() is not None for h in rig.hosts.values() for p in [h.init])


def test_topic_faults_between_hosts(rig: Rig, tmp_path: Path) -> None:
    """A talker on robot1, a listener on robot2, drop/delay/corrupt from base."""
    out = tmp_path / "listener.txt"
    scenario, session_file = start_scenario(rig, tmp_path, "topic_faults",
                                            "--listener-file", str(out))
    joined(rig, "robot1", session_file, [PYTHON, node_script("talker.py"), "--stamp"],
           tmp_path / "talker.log")
    joined(rig, "robot2", session_file, [PYTHON, node_script("listener.py"), "--out",
                                         str(out)], tmp_path / "listener.log")
    result = finish(scenario, tmp_path)
    assert result["hosts"] == {"/talker": "robot1", "/listener": "robot2"}
    assert result["drop_arrived"] == 0
    assert float(result["delay_min_s"]) >= 0.3 - 0.005  # type: ignore[arg-type]
    assert result["ok"] is True



def host_agent(rig: Rig, host: str, session_file: Path, tmp_path: Path,
               *extra: str) -> subprocess.Popen[bytes]:
    """``faultplane host`` on ``host`` (named by its host name unless ``--name``)."""
    return rig[host].popen([FAULTPLANE, "host", "--session-file", str(session_file), *extra],
                           env=shell_env(), log=tmp_path / f"host-{host}.log")


def test_kill_node_on_another_host_through_its_host_agent(rig: Rig, tmp_path: Path) -> None:
    """spawn(host="robot1") and kill_node of that node, with its respawn, from base."""
    scenario, session_file = start_scenario(rig, tmp_path, "remote_processes")
    agent = host_agent(rig, "robot1", session_file, tmp_path)
    result = finish(scenario, tmp_path)
    assert result["agent_host"] == "robot1"
    assert "robot1" in result["status_hosts"]  # type: ignore[operator]
    assert result["agent_pid"] == result["child_pid"] == result["killed_pid"]
    assert result["returncode"] == -9  # SIGKILL, as the host agent's launcher reaped it
    assert result["respawned"] is True and result["evidence"] == "agent"
    assert result["respawned_pid"] != result["killed_pid"]
    assert float(result["exited_at"]) >= float(result["started_at"])  # type: ignore[arg-type]
    assert abs(float(result["clock_offset"])) <= float(  # type: ignore[arg-type]
        result["clock_uncertainty"]) + 0.005  # type: ignore[arg-type]  # one clock here
    offset, uncertainty = result["agent_clock"]  # type: ignore[misc]
    assert abs(offset) <= uncertainty + 0.005, result["agent_clock"]  # the node's agent's
    # The coordinator's stop ended what it started there; the host agent stays.
    wait_until(lambda: "talker.py" not in rig["robot1"].run(["ps", "-eo", "args"]).stdout,
               20, "no talker left on robot1 after the coordinator's stop")
    assert agent.poll() is None


# A silent partition (carrier loss: nothing closes the TCP link) is noticed by the 1 s
# lease only; docs/reliability.md's bound for that case.
PARTITION_FAIL_SAFE_S = 3.0


def test_link_cut_reverts_the_remote_agents_and_rejoin_takes_the_set_back(
        rig: Rig, tmp_path: Path) -> None:
    out = tmp_path / "listener.txt"
    scenario, session_file = start_scenario(rig, tmp_path, "link_cut",
                                            "--listener-file", str(out))
    host_agent(rig, "robot1", session_file, tmp_path)
    wait_until(lambda: (tmp_path / "cut-now").exists() or scenario.poll() is not None, START_S,
               "the scenario's drop block to be open")
    assert scenario.poll() is None, (tmp_path / "scenario.log").read_text()
    cut_ns = time.time_ns()
    rig["robot1"].cut_link()

    def first_after_cut() -> int:
        arrivals = [int(line.split()[1]) for line in out.read_text().splitlines()
                    if line.strip()]
        return next((t for t in arrivals if t > cut_ns), 0)

    back_ns = wait_until(first_after_cut, 10, "the listener on robot1 to hear the talker "
                         "again after the cut (its agents' fail-safe)")
    rig["robot1"].restore_link()
    (tmp_path / "link-restored").write_text("")
    result = finish(scenario, tmp_path)
    fail_safe_s = (back_ns - cut_ns) / 1e9
    assert fail_safe_s < PARTITION_FAIL_SAFE_S, fail_safe_s
    assert result["arrived_after_rejoin"] == 0
    assert result["ok"] is True


def test_coordinator_and_agents_meet_at_a_router_on_another_host(
        rig: Rig, tmp_path: Path) -> None:
    """`faultplane router` on robot2; the coordinator (base) and robot1's agents dial it."""
    router_endpoint = rig["robot2"].endpoint(COORDINATOR_PORT)
    out = tmp_path / "listener.txt"
    scenario, session_file = start_scenario(rig, tmp_path, "through_router",
                                            "--listener-file", str(out),
                                            router=("robot2", router_endpoint))
    host_agent(rig, "robot1", session_file, tmp_path)
    result = finish(scenario, tmp_path)
    assert result["endpoint"] == router_endpoint  # what agents are given: the router
    assert result["hosts"] == ["robot1"]
    assert result["drop_arrived"] == 0
    # base does not listen: robot1 cannot dial the coordinator itself.
    probe = rig["robot1"].run([PYTHON, "-c", "import socket; socket.create_connection("
                               f"('{rig['base'].address}', {COORDINATOR_PORT}), 2)"])
    assert "refused" in probe.stderr, probe.stderr


def test_mutual_tls_across_the_hosts(rig: Rig, tmp_path: Path) -> None:
    """The coordinator listens with TLS on base; robot1 joins with the run's client
    certificate (session.json's tls.json); robot2, with another CA's, cannot."""
    certs_dir = tmp_path / "certs"
    certs_dir.mkdir()
    certs = make_test_certs(certs_dir, addresses=(rig["base"].address,))
    out = tmp_path / "listener.txt"
    endpoint = rig["base"].endpoint(COORDINATOR_PORT, "tls")
    scenario, session_file = start_scenario(rig, tmp_path, "mutual_tls", "--tls-dir",
                                            str(certs_dir), "--listener-file", str(out),
                                            protocol="tls")
    host_agent(rig, "robot1", session_file, tmp_path)
    rogue = tmp_path / "rogue-tls.json"
    rogue.write_text(json.dumps({"root_ca_certificate": str(certs["ca"]),
                                 "connect_certificate": str(certs["rogue"]),
                                 "connect_private_key": str(certs["rogue_key"]),
                                 "enable_mtls": True}))
    session = json.loads(session_file.read_text())
    rig["robot2"].popen([FAULTPLANE, "host", "--connect", endpoint, "--session",
                         session["session"], "--secret-file", session["secret_file"]],
                        env={**shell_env(), "FAULTPLANE_TLS_CONFIG": str(rogue)},
                        log=tmp_path / "host-robot2.log")
    result = finish(scenario, tmp_path)
    assert result["endpoint"] == endpoint
    assert result["hosts"] == ["robot1"]  # the secret alone does not get robot2 in


def test_a_drop_narrowed_to_one_hosts_nodes_cuts_that_host_only(
        rig: Rig, tmp_path: Path) -> None:
    out = tmp_path / "listener.txt"
    scenario, session_file = start_scenario(rig, tmp_path, "between_hosts",
                                            "--listener-file", str(out))
    host_agent(rig, "robot1", session_file, tmp_path)
    host_agent(rig, "robot2", session_file, tmp_path, "--name", "rover")
    result = finish(scenario, tmp_path)
    assert result["robot1_nodes"] == ["/talker_robot1"]
    assert result["rover_nodes"] == ["/talker_rover"]  # --name: its processes' agents too
    assert result["robot1_during"] == 0
    assert int(result["rover_during"]) >= 10  # type: ignore[call-overload]
    # pids= across hosts would name a process on every host: refused, nothing installed.
    assert "agents are on several hosts (base, robot1, rover)" in str(result["pids_refused"])
    assert all(ids == [] for ids in result["installed_after"].values())  # type: ignore[union-attr]


def test_pause_node_on_another_host_through_its_host_agent(rig: Rig, tmp_path: Path) -> None:
    out = tmp_path / "listener.txt"
    scenario, session_file = start_scenario(rig, tmp_path, "remote_pause",
                                            "--listener-file", str(out))
    host_agent(rig, "robot1", session_file, tmp_path)
    result = finish(scenario, tmp_path)
    assert result["pid"] == result["talker_pid"]
    assert result["status_paused"] == "stopped" and result["threads_stopped"] is True
    assert result["status_after"] != "stopped" and result["resumed"] is True


def test_pause_and_kill_node_of_a_node_without_an_agent_on_another_host(
        rig: Rig, tmp_path: Path) -> None:
    """A talker with agent=False on robot1: found by robot1's host agent's scan, paused
    (silent at base's listener) and killed from base, its respawn seen there; with a
    second one on robot2, the name is ambiguous."""
    out = tmp_path / "listener.txt"
    scenario, session_file = start_scenario(rig, tmp_path, "remote_without_agent",
                                            "--listener-file", str(out))
    host_agent(rig, "robot1", session_file, tmp_path)
    host_agent(rig, "robot2", session_file, tmp_path)
    result = finish(scenario, tmp_path)
    ambiguous = result["ambiguous"]
    assert ambiguous["hosts"] == ["robot1", "robot2"], ambiguous  # type: ignore[index]
    assert "on robot1" in ambiguous["error"] and "on robot2" in ambiguous["error"]  # type: ignore[index]
    assert result["paused_pid"] == result["talker_pid"] == result["killed_pid"]
    assert result["paused_host_source"] == result["source"] == "executable"  # python talker.py
    assert result["status_paused"] == "stopped" and result["during_pause"] == 0, result
    assert result["resumed"] is True
    assert result["returncode"] == -9  # reaped by robot1's host agent's launcher
    assert result["respawned"] is True and result["evidence"] == "psutil", result
    assert result["visibility"] == "graph", result
    assert result["respawned_pid"] not in (None, result["killed_pid"])
    assert float(result["respawn_started_at"]) >= float(  # type: ignore[arg-type]
        result["exited_at"]) - 0.5  # type: ignore[arg-type]  # the watch's create-time slack
    assert result["latency"] is not None and float(result["latency"]) > 0  # type: ignore[arg-type]


@pytest.mark.parametrize("talker_agent", [True, False], ids=["agent", "no_agent"])
def test_a_remote_pause_is_continued_by_its_host_agent_when_the_coordinator_dies(
        rig: Rig, tmp_path: Path, talker_agent: bool) -> None:
    scenario, session_file = start_scenario(
        rig, tmp_path, "pause_and_die", *([] if talker_agent else ["--talker-without-agent"]))
    host_agent(rig, "robot1", session_file, tmp_path)
    paused = tmp_path / "paused"
    wait_until(lambda: paused.exists() or scenario.poll() is not None, START_S,
               "the talker on robot1 paused")
    assert scenario.poll() is None, (tmp_path / "scenario.log").read_text()[-4000:]
    pid = paused.read_text()

    def state() -> str:
        return rig["robot1"].run(["ps", "-o", "stat=", "-p", pid]).stdout.strip()

    assert state().startswith("T"), state()
    # `faultplane status` from a third host shows every agent's host.
    status = rig["robot2"].run([FAULTPLANE, "status", "--json", "--session-file",
                                str(session_file)], timeout=60)
    assert status.returncode == 0, status.stderr
    assert {a["host"] for a in json.loads(status.stdout)["agents"]} == {"robot1"}
    table = rig["robot2"].run([FAULTPLANE, "status", "--session-file", str(session_file)],
                              timeout=60)
    assert "robot1" in table.stdout and "/listener" in table.stdout, table.stdout
    os.killpg(scenario.pid, signal.SIGKILL)  # the coordinator, without its teardown
    wait_until(lambda: state() and not state().startswith("T"), 10,
               "robot1's host agent to continue the talker its dead coordinator paused")


def test_the_example_robot_split_across_two_hosts_meets_its_requirements(
        rig: Rig, tmp_path: Path) -> None:
    """Driver and odometry on robot1, controller and watchdog on base (as
    examples/tests/test_robot_safety.py requires on one host: stop within 0.5 s when the
    scan is lost or the driver killed, moving again within 5 s of its respawn)."""
    scenario, session_file = start_scenario(rig, tmp_path, "split_robot")
    host_agent(rig, "robot1", session_file, tmp_path)
    result = finish(scenario, tmp_path)
    hosts = result["hosts"]
    assert hosts["/lidar_driver"] == hosts["/odometry"] == "robot1"  # type: ignore[index]
    assert hosts["/controller"] == hosts["/safety_watchdog"] == "base"  # type: ignore[index]
    for reaction in ("stop_after_drop", "stop_after_kill"):
        assert result[reaction] is not None and float(result[reaction]) <= 0.5, result
    assert result["recovery"] is not None and \
        float(result["recovery"]) <= RECOVERY_AFTER_RESPAWN_S, result
    assert result["evidence"] == "agent"
