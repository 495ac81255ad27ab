"""Coordinator-side scenarios of the multi-host tests, run *inside* a rig host.

The rig's hosts have private addresses inside their own network namespaces only: the test
process (in the machine's namespace) cannot reach them, so the coordinator runs on the
rig's host "base" as this script, started by the test with ``Host.popen``:

    python -m tests.multihost_scenarios SCENARIO --dir DIR --listen ENDPOINT [...]

It starts a ``Coordinator`` (``run_dir=DIR/run``, ``discovery_range="SUBNET"``, no
in-process agent), runs the scenario, and writes ``DIR/result.json``; a failed check is an
AssertionError with its traceback in the output and a non-zero exit, which the test
reports. The test starts the other hosts' processes once ``DIR/run/session.json`` exists.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import faultplane
from faultplane.processes import AmbiguousNodeError
from tests.helpers import NODES, received

Scenario = Callable[[faultplane.Coordinator, argparse.Namespace], dict[str, Any]]


def wait(condition: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(0.02)


def lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def topic_faults(coord: faultplane.Coordinator, args: argparse.Namespace) -> dict[str, Any]:
    """drop, delay and corrupt of /chatter, from a talker on one host to a listener on
    another, each checked at the listener (its record, on the shared file system)."""
    out = Path(args.listener_file)
    agents = coord.wait_for(["/talker", "/listener"], timeout=60)
    wait(lambda: len(received(out)) >= 20, 30, "20 messages at the listener before any fault")
    result: dict[str, Any] = {"hosts": {a.nodes[0]: a.host for a in agents if a.nodes}}

    with faultplane.drop_messages("/chatter", 1.0) as dropped:
        wait(lambda: dropped.read_counters().dropped >= 5, 10, "5 drops")
        before = len(received(out))  # what was in flight at the entry has arrived now
        wait(lambda: dropped.read_counters().dropped >= 25, 10, "25 more drops")
        result["drop_arrived"] = len(received(out)) - before
    after_drop = len(received(out))
    wait(lambda: len(received(out)) >= after_drop + 10, 10, "messages again after the drop")

    with faultplane.delay_messages("/chatter", 300) as delayed:
        entered_ns = time.time_ns()
        def late() -> list[float]:
            # data is "<n>:<publish ns>", the line "<data> <receive ns>"
            latencies = []
            for line in lines(out):
                data, _, arrival = line.partition(" ")
                published = int(data.split(":")[1])
                if published > entered_ns:
                    latencies.append((int(arrival) - published) / 1e9)
            return latencies if len(latencies) >= 10 else []
        latencies = wait(late, 15, "10 delayed messages published inside the delay block")
        result["delay_min_s"] = min(latencies)
        result["delayed"] = delayed.read_counters().delayed

    with faultplane.corrupt_topic("/chatter", lambda msg: setattr(msg, "data", "X:0") or msg):
        start = len(lines(out))
        wait(lambda: sum(line.startswith("X:0 ") for line in lines(out)[start:]) >= 10, 15,
             "10 corrupted messages at the listener")
    result["ok"] = True
    return result


def remote_processes(coord: faultplane.Coordinator, args: argparse.Namespace) -> dict[str, Any]:
    """spawn on robot1 through its host agent, kill_node there, respawn seen through the
    new process's agent on that host."""
    wait(lambda: "robot1" in coord.hosts.names(), 60, "the host agent of robot1")
    child = coord.spawn([sys.executable, str(NODES / "talker.py")], host="robot1",
                        respawn=True, respawn_delay=0.5)
    agents = coord.wait_for(["/talker"], timeout=60)
    talker = next(a for a in agents if "/talker" in a.nodes)
    status = coord.status()["agents"]
    status_hosts = {a["host"] for a in status}
    remote_clock = next((a["clock_offset"], a["clock_uncertainty"]) for a in status
                        if a["host"] == "robot1")
    with faultplane.kill_node("/talker", signal.SIGKILL, expect_respawn=True,
                              respawn_timeout=30) as killed:
        pass
    clock = coord.hosts.clock("robot1")
    return {"child_pid": child.pid, "agent_pid": talker.pid, "agent_host": talker.host,
            "status_hosts": sorted(status_hosts), "killed_pid": killed.pid,
            "returncode": killed.returncode, "respawned": killed.respawned,
            "respawned_pid": killed.respawned_pid, "evidence": killed.respawn_evidence,
            "latency": killed.respawn_latency, "exited_at": killed.exited_at,
            "started_at": killed.started_at, "clock_offset": clock.offset,
            "clock_uncertainty": clock.uncertainty, "agent_clock": remote_clock,
            "ok": True}


def link_cut(coord: faultplane.Coordinator, args: argparse.Namespace) -> dict[str, Any]:
    """A drop open while robot1's link is cut: its agents revert it on their own (the test
    measures that at the listener), and take it again when the link comes back."""
    directory, out = Path(args.dir), Path(args.listener_file)
    wait(lambda: "robot1" in coord.hosts.names(), 60, "the host agent of robot1")
    coord.spawn([sys.executable, str(NODES / "talker.py"), "--rate", "100"], host="robot1")
    coord.spawn([sys.executable, str(NODES / "listener.py"), "--out", str(out)],
                host="robot1")
    coord.wait_for(["/talker", "/listener"], timeout=60)
    wait(lambda: len(received(out)) >= 10, 30, "10 messages at the listener")
    result: dict[str, Any] = {}
    with faultplane.drop_messages("/chatter", 1.0) as dropped:
        wait(lambda: dropped.read_counters().dropped >= 5, 10, "5 drops")
        (directory / "cut-now").write_text("")
        restored = directory / "link-restored"
        wait(restored.exists, 60, "the test to restore the link")
        restored_at = restored.stat().st_mtime

        def reinstalled() -> bool:
            installed = coord.installed_faults(timeout=2.0)
            return len(installed) >= 2 and all(dropped.fault_id in ids
                                               for ids in installed.values())
        wait(reinstalled, 30, "both agents of robot1 to take the drop again")
        result["rejoin_s"] = time.time() - restored_at
        before = len(received(out))
        counted = dropped.read_counters().dropped
        wait(lambda: dropped.read_counters().dropped >= counted + 20, 10,
             "20 drops after the rejoin")
        result["arrived_after_rejoin"] = len(received(out)) - before
    result["ok"] = True
    return result


def through_router(coord: faultplane.Coordinator, args: argparse.Namespace) -> dict[str, Any]:
    """Coordinator and agents meet at a router on another host: spawn, a drop, status."""
    out = Path(args.listener_file)
    wait(lambda: "robot1" in coord.hosts.names(), 60, "the host agent of robot1 (via the "
         "router)")
    coord.spawn([sys.executable, str(NODES / "talker.py")], host="robot1")
    coord.spawn([sys.executable, str(NODES / "listener.py"), "--out", str(out)],
                host="robot1")
    agents = coord.wait_for(["/talker", "/listener"], timeout=60)
    wait(lambda: len(received(out)) >= 10, 30, "10 messages at the listener")
    with faultplane.drop_messages("/chatter", 1.0) as dropped:
        wait(lambda: dropped.read_counters().dropped >= 5, 10, "5 drops")
        before = len(received(out))
        wait(lambda: dropped.read_counters().dropped >= 25, 10, "25 drops")
        arrived = len(received(out)) - before
    return {"endpoint": coord.endpoint, "hosts": sorted({a.host for a in agents}),
            "drop_arrived": arrived, "ok": True}


def mutual_tls(coord: faultplane.Coordinator, args: argparse.Namespace) -> dict[str, Any]:
    """Over mTLS: robot1's host agent and nodes (the run's client certificate) join and are
    faulted; robot2's host agent, with another CA's certificate, never joins."""
    out = Path(args.listener_file)
    wait(lambda: "robot1" in coord.hosts.names(), 60, "the host agent of robot1 over mTLS")
    coord.spawn([sys.executable, str(NODES / "talker.py")], host="robot1")
    coord.spawn([sys.executable, str(NODES / "listener.py"), "--out", str(out)],
                host="robot1")
    coord.wait_for(["/talker", "/listener"], timeout=60)
    wait(lambda: len(received(out)) >= 10, 30, "10 messages at the listener")
    with faultplane.drop_messages("/chatter", 1.0) as dropped:
        wait(lambda: dropped.read_counters().dropped >= 20, 10, "20 drops over mTLS")
    rogue_log = Path(args.dir) / "host-robot2.log"
    wait(lambda: "dialing" in (rogue_log.read_text() if rogue_log.exists() else ""), 30,
         "robot2's host agent to have tried")
    return {"endpoint": coord.endpoint, "hosts": coord.hosts.names(timeout=2.0), "ok": True}


def tls_settings(directory: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The coordinator's listener and its agents' settings, from make_test_certs' files."""
    listen = {"root_ca_certificate": str(directory / "ca.pem"),
              "listen_certificate": str(directory / "server.pem"),
              "listen_private_key": str(directory / "server.key"), "enable_mtls": True}
    agents = {"root_ca_certificate": str(directory / "ca.pem"),
              "connect_certificate": str(directory / "client.pem"),
              "connect_private_key": str(directory / "client.key"), "enable_mtls": True}
    return listen, agents


def between_hosts(coord: faultplane.Coordinator, args: argparse.Namespace) -> dict[str, Any]:
    """robot1 and robot2 (its host agent named "rover") both publish /chatter to a
    listener on base: a drop narrowed to robot1's nodes cuts robot1's traffic only."""
    out = Path(args.listener_file)
    for host in ("robot1", "rover"):
        wait(lambda h=host: h in coord.hosts.names(), 60, f"the host agent of {host}")
        coord.spawn([sys.executable, str(NODES / "talker.py"), "--prefix", host, "--name",
                     f"talker_{host}"], host=host)
    coord.spawn([sys.executable, str(NODES / "listener.py"), "--out", str(out)])
    coord.wait_for(["/talker_robot1", "/talker_rover", "/listener"], timeout=60)

    def count(prefix: str) -> int:
        return sum(1 for data in received(out) if data.startswith(prefix + ":"))
    wait(lambda: count("robot1") >= 10 and count("rover") >= 10, 30,
         "messages from both hosts at base")
    robot1 = coord.hosts.nodes("robot1")
    pid = next(a.pid for a in coord.agents() if "/talker_robot1" in a.nodes)
    try:
        with faultplane.drop_messages("/chatter", 1.0, pids=[pid]):
            pids_refused = ""
    except ValueError as exc:
        pids_refused = str(exc)
    with faultplane.drop_messages("/chatter", 1.0, nodes=robot1) as cut:
        wait(lambda: cut.read_counters().dropped >= 5, 10, "5 drops")
        before = (count("robot1"), count("rover"))
        wait(lambda: cut.read_counters().dropped >= 25, 10, "25 drops")
        during = (count("robot1") - before[0], count("rover") - before[1])
    return {"robot1_nodes": robot1, "rover_nodes": coord.hosts.nodes("rover"),
            "robot1_during": during[0], "rover_during": during[1],
            "pids_refused": pids_refused, "installed_after": coord.installed_faults(),
            "ok": True}


def remote_pause(coord: faultplane.Coordinator, args: argparse.Namespace) -> dict[str, Any]:
    """pause_node of a node on robot1: stopped there (every thread), continued at exit."""
    out = Path(args.listener_file)
    wait(lambda: "robot1" in coord.hosts.names(), 60, "the host agent of robot1")
    talker = coord.spawn([sys.executable, str(NODES / "talker.py"), "--rate", "100"],
                         host="robot1")
    coord.spawn([sys.executable, str(NODES / "listener.py"), "--out", str(out)])
    coord.wait_for(["/talker", "/listener"], timeout=60)
    wait(lambda: len(received(out)) >= 10, 30, "10 messages at the listener")
    process = coord.hosts.process("robot1", talker.pid)
    with faultplane.pause_node("/talker") as paused:
        status_paused = process.status()
        threads_stopped = process.state()["threads_stopped"]
        before = len(received(out))
    wait(lambda: len(received(out)) >= before + 20, 15, "messages after the resume")
    return {"pid": paused.pid, "talker_pid": talker.pid, "status_paused": status_paused,
            "threads_stopped": threads_stopped,
            "status_after": process.status(), "resumed": paused.resumed_at is not None,
            "ok": True}


def remote_without_agent(coord: faultplane.Coordinator,
                         args: argparse.Namespace) -> dict[str, Any]:
    """A talker without an agent on robot1 (respawned by its host agent), found there by
    the host agent's psutil scan: pause_node silences it at base's listener and resumes it
    at exit; kill_node sees its respawn through that scan and the graph."""
    out = Path(args.listener_file)
    wait(lambda: "robot1" in coord.hosts.names(), 60, "the host agent of robot1")
    talker = coord.spawn([sys.executable, str(NODES / "talker.py"), "--stamp"],
                         host="robot1", agent=False, respawn=True, respawn_delay=0.5)
    coord.spawn([sys.executable, str(NODES / "listener.py"), "--out", str(out)])
    coord.wait_for(["/listener"], timeout=60)
    coord.wait_for_graph(["/talker"], timeout=60)
    wait(lambda: len(received(out)) >= 10, 30, "10 messages at the listener")

    def published_after(ns: int) -> list[str]:  # data is "<n>:<publish ns>"
        return [d for d in received(out) if int(d.split(":")[1]) > ns]

    with faultplane.pause_node("/talker") as paused:
        assert paused.paused_at is not None
        paused_ns = int(paused.paused_at * 1e9)
        quiet_until = time.monotonic() + 1.0  # a window: silence has no event to wait for
        wait(lambda: published_after(paused_ns) or time.monotonic() > quiet_until, 5,
             "the silence window at the listener")
        during_pause = len(published_after(paused_ns))
        status_paused = coord.hosts.process("robot1", talker.pid).status()
    wait(lambda: len(published_after(paused_ns)) >= 10, 15, "messages after the resume")
    with faultplane.kill_node("/talker", signal.SIGKILL, expect_respawn=True,
                              respawn_timeout=30) as killed:
        pass
    # A second one on robot2: two live processes host the name, on two hosts.
    wait(lambda: "robot2" in coord.hosts.names(), 60, "the host agent of robot2")
    coord.spawn([sys.executable, str(NODES / "talker.py")], host="robot2", agent=False)
    wait(lambda: coord.hosts.find_node("robot2", "/talker"), 30, "the talker on robot2")
    try:
        with faultplane.kill_node("/talker"):
            ambiguous: dict[str, Any] = {}
    except AmbiguousNodeError as exc:
        ambiguous = {"error": str(exc), "hosts": sorted(str(c.host) for c in exc.candidates)}
    return {"ambiguous": ambiguous, "talker_pid": talker.pid, "paused_pid": paused.pid,
            "paused_host_source": paused.source, "during_pause": during_pause,
            "status_paused": status_paused,
            "resumed": paused.resumed_at is not None, "killed_pid": killed.pid,
            "source": killed.source, "returncode": killed.returncode,
            "respawned": killed.respawned, "respawned_pid": killed.respawned_pid,
            "evidence": killed.respawn_evidence, "visibility": killed.respawn_visibility,
            "respawn_started_at": killed.respawn_started_at, "exited_at": killed.exited_at,
            "latency": killed.respawn_latency, "ok": True}


def pause_and_die(coord: faultplane.Coordinator, args: argparse.Namespace) -> dict[str, Any]:
    """pause_node of robot1's talker (with an agent, or without: ``--talker-without-agent``),
    then wait for the test to SIGKILL this process."""
    wait(lambda: "robot1" in coord.hosts.names(), 60, "the host agent of robot1")
    talker = coord.spawn([sys.executable, str(NODES / "talker.py")], host="robot1",
                         agent=not args.talker_without_agent)
    # Not paused: its agent stays connected (a stopped process's is lost after its lease).
    coord.spawn([sys.executable, str(NODES / "listener.py"), "--out",
                 str(Path(args.dir) / "heard.txt")], host="robot1")
    coord.wait_for(["/listener"], timeout=60)
    coord.wait_for_graph(["/talker"], timeout=60)
    with faultplane.pause_node("/talker"):
        (Path(args.dir) / "paused").write_text(str(talker.pid))
        wait(lambda: False, 120, "the test to kill this coordinator")
    return {"ok": False}


def split_robot(coord: faultplane.Coordinator, args: argparse.Namespace) -> dict[str, Any]:
    """The example robot across two hosts: the lidar driver (respawned) and odometry on
    robot1, the controller and the watchdog here on base; two of its requirements."""
    from examples.robot.graph import (
        DRIVER,
        RECOVERY_AFTER_RESPAWN_S,
        moving,
        robot_graph,
        stopped,
    )

    wait(lambda: "robot1" in coord.hosts.names(), 60, "the host agent of robot1")
    for process in robot_graph():
        on_robot = process.name in ("lidar_driver", "odometry")
        coord.spawn(process.argv, name=process.name, respawn=process.respawn,
                    respawn_delay=process.respawn_delay,
                    **({"host": "robot1"} if on_robot else {}))
    agents = coord.wait_for(["/lidar_driver", "/odometry", "/controller", "/safety_watchdog"],
                            timeout=90)
    with faultplane.watch("/cmd_vel") as cmd_vel:
        cmd_vel.first(moving, timeout=30)
        with faultplane.drop_messages("/scan", 1.0) as lost:
            stop_after_drop = faultplane.reaction(cmd_vel, stopped, to=lost, within=2.0)
        cmd_vel.first(moving, after=time.time(), timeout=30)
        with faultplane.kill_node(DRIVER, expect_respawn=True) as killed:
            stop_after_kill = faultplane.reaction(cmd_vel, stopped, to=killed, within=2.0)
        assert killed.respawned_at is not None, "the driver never came back"
        recovery = faultplane.recovery(cmd_vel, moving, after=killed,
                                       within=RECOVERY_AFTER_RESPAWN_S)
    return {"hosts": {n: a.host for a in agents for n in a.nodes},
            "stop_after_drop": stop_after_drop, "stop_after_kill": stop_after_kill,
            "recovery": recovery, "evidence": killed.respawn_evidence, "ok": True}


SCENARIOS: dict[str, Scenario] = {"split_robot": split_robot, "pause_and_die": pause_and_die,
    "topic_faults": topic_faults, "remote_processes": remote_processes, "link_cut": link_cut,
    "through_router": through_router, "mutual_tls": mutual_tls,
    "between_hosts": between_hosts, "remote_pause": remote_pause,
    "remote_without_agent": remote_without_agent,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("scenario", choices=sorted(SCENARIOS))
    parser.add_argument("--dir", required=True)
    parser.add_argument("--listen", default=None)
    parser.add_argument("--router", default=None)
    parser.add_argument("--listener-file", default="")
    parser.add_argument("--tls-dir", default=None)
    parser.add_argument("--talker-without-agent", action="store_true")
    args = parser.parse_args(argv)
    directory = Path(args.dir)
    tls, agent_tls = tls_settings(Path(args.tls_dir)) if args.tls_dir else (None, None)
    with faultplane.Coordinator(listen=args.listen, router=args.router,
                                discovery_range="SUBNET", tls=tls, agent_tls=agent_tls,
                                in_process_agent=False, run_dir=directory / "run") as coord:
        result = SCENARIOS[args.scenario](coord, args)
    (directory / "result.json").write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
