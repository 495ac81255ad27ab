"""Pure logic of kill_node: command-line remaps, wrappers, argument checks (no ROS)."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace
from typing import Any, cast

import psutil
import pytest

from faultplane import kill_node
from faultplane.faults.kill import signal_name
from faultplane.processes import (
    ExitInfo,
    HostProcess,
    Respawn,
    RespawnWatch,
    drop_ancestors,
    executable_name,
    node_names_from_cmdline,
    ros_remaps,
    scan_processes,
    wait_for_exit,
)
from faultplane.processes import respawn as respawn_module

PY = "/usr/bin/python3"


@pytest.mark.parametrize("argv, explicit", [
    ([PY, "talker.py", "--ros-args", "-r", "__node:=driver"], {"/driver"}),
    ([PY, "talker.py", "--ros-args", "--remap", "__node:=driver"], {"/driver"}),
    ([PY, "talker.py", "--ros-args", "-r", "__node:=driver", "-r", "__ns:=/robot"],
     {"/robot/driver"}),
    (["planner_server", "--ros-args", "-r", "__ns:=robot/", "-r", "__node:=planner"],
     {"/robot/planner"}),
    (["exe", "--ros-args", "-r", "__name:=legacy"], {"/legacy"}),
    (["exe", "__node:=bare", "__ns:=/ns"], {"/ns/bare"}),  # the pre---ros-args syntax
    (["exe", "--ros-args", "-r", "__node:=first", "-r", "__node:=second"], {"/first"}),
    (["container", "--ros-args", "-r", "talker:__node:=t2", "-r", "talker:__ns:=/a",
      "-r", "__node:=all"], {"/a/t2", "/all"}),
    (["exe", "--ros-args", "-p", "__node:=not_a_remap", "-r", "__node:=real"], {"/real"}),
    (["exe", "--ros-args", "-r", "chatter:=/other", "-r", "__node:=n"], {"/n"}),
    (["exe", "--ros-args", "-r", "__node:=1bad"], set()),  # not a valid name
    (["exe", "--ros-args", "--", "-r", "__node:=after_ros_args"], set()),
    (["exe", "--ros-args", "-r", "__ns:=/n", "--", "__node:=user_arg"], set()),
])
def test_explicit_names_from_remaps(argv: list[str], explicit: set[str]) -> None:
    names = node_names_from_cmdline(argv)
    assert set(names.explicit) == explicit
    if explicit:
        assert not names.implicit, "the executable name counts only without __node"


@pytest.mark.parametrize("argv, implicit", [
    (["/opt/ros/jazzy/lib/nav2_planner/planner_server"], {"/planner_server"}),
    (["/opt/ros/jazzy/lib/demo/talker", "--ros-args", "-r", "__ns:=/robot"],
     {"/robot/talker"}),
    ([PY, "-u", "/x/listener.py", "--topic", "/t"], {"/listener"}),
    (["python3.11", "-W", "ignore", "-m", "pkg.nodes.driver"], {"/driver"}),
    ([PY, "-c", "import rclpy"], set()),
    (["./my-node"], set()),  # not a valid node name
])
def test_implicit_names_from_the_executable(argv: list[str], implicit: set[str]) -> None:
    names = node_names_from_cmdline(argv)
    assert set(names.implicit) == implicit and not names.explicit


def test_executable_name() -> None:
    assert executable_name([]) is None
    assert executable_name(["/usr/bin/python3", "-"]) is None
    assert executable_name(["/usr/bin/python3", "-mpkg.mod"]) == "mod"
    assert executable_name(["./talker.py", "--x"]) == "talker"


def test_remap_rules_keep_their_node_prefix_and_order() -> None:
    rules = ros_remaps(["exe", "--ros-args", "-r", "a:__node:=b", "-r", "rostopic://x:=y",
                        "-r", "__ns:=/n"])
    assert [(r.node, r.key, r.value) for r in rules] == [
        ("a", "__node", "b"), (None, "rostopic://x", "y"), (None, "__ns", "/n")]


def test_drop_ancestors_removes_wrappers() -> None:
    parents = {10: 1, 11: 10, 12: 11, 20: 1, 30: 12}
    assert drop_ancestors([10, 12, 20], parents.get) == [12, 20]
    assert drop_ancestors([30, 10], parents.get) == [30]
    assert drop_ancestors([10, 10], parents.get) == [10]
    loop = {1: 2, 2: 1}
    assert drop_ancestors([1, 2], loop.get) == []  # a cycle cannot hang it


def test_exit_info_signal() -> None:
    assert ExitInfo(0.0, -9).exit_signal == 9
    assert ExitInfo(0.0, 0).exit_signal is None
    assert ExitInfo(0.0, None).exit_signal is None
    assert signal_name(15) == "SIGTERM"
    assert signal_name(signal.SIGRTMIN + 1).startswith("SIG")


@pytest.mark.parametrize("kwargs, error, match", [
    ({"name": "relative"}, ValueError, "relative"),
    ({"name": "/bad//name"}, ValueError, "//"),
    ({"name": 3}, TypeError, "must be a str"),
    ({"signal": 0}, ValueError, "valid signal"),
    ({"signal": 999}, ValueError, "valid signal"),
    ({"signal": -15}, ValueError, "valid signal"),
    ({"signal": True}, TypeError, "signal number"),
    ({"signal": "SIGTERM"}, TypeError, "signal number"),
    ({"wait_for_exit": 0}, ValueError, "> 0"),
    ({"wait_for_exit": -1.0}, ValueError, "> 0"),
    ({"wait_for_exit": math.inf}, ValueError, "finite"),
    ({"wait_for_exit": math.nan}, ValueError, "finite"),
    ({"wait_for_exit": "5"}, TypeError, "number"),
    ({"respawn_timeout": 0}, ValueError, "> 0"),
    ({"discovery_timeout": -1}, ValueError, ">= 0"),
    ({"expect_respawn": "yes"}, TypeError, "bool"),
    ({"escalate": 1}, TypeError, "bool"),
    ({"coordinator": "run"}, TypeError, "Coordinator"),
])
def test_bad_arguments_fail_before_anything_is_signalled(kwargs: dict[str, Any],
                                                         error: type[Exception],
                                                         match: str) -> None:
    args = {"name": "/node", **kwargs}
    with pytest.raises(error, match=match):
        kill_node(**args)


def test_kill_node_outside_a_run_is_an_error() -> None:
    with pytest.raises(RuntimeError, match="no faultplane Coordinator"), kill_node("/x"):
        pass  # pragma: no cover


def _sleeper(node: str, domain: int, *wrapper: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    code = "import sys, time; sys.stdout.write('up\\n'); sys.stdout.flush(); time.sleep(60)"
    proc = subprocess.Popen([*wrapper, sys.executable, "-c", code, "--ros-args", "-r",
                             f"__node:={node}"], env=env, stdout=subprocess.PIPE,
                            start_new_session=True)
    assert proc.stdout is not None and proc.stdout.readline() == b"up\n"
    return proc


def test_scan_finds_the_process_in_our_domain_not_its_wrapper() -> None:
    domain = 200 + os.getpid() % 30
    plain = _sleeper("scan_probe", domain)
    wrapped = _sleeper("scan_wrapped", domain, "timeout", "60")
    other = _sleeper("scan_probe", domain + 1)  # another ROS domain: another graph
    try:
        hits = scan_processes("/scan_probe", domain)
        assert [h.process.pid for h in hits] == [plain.pid]
        assert scan_processes("/scan_probe", domain, exclude={plain.pid}) == []
        # `timeout` repeats the command line: only its child hosts the node.
        hits = scan_processes("/scan_wrapped", domain)
        assert len(hits) == 1 and hits[0].process.ppid() == wrapped.pid

        proc = psutil.Process(plain.pid)
        host = HostProcess(pid=plain.pid, create_time=proc.create_time(), source="cmdline",
                           cmdline=proc.cmdline(), nodes=["/scan_probe"], process=proc)
        assert wait_for_exit(host, 0.2) is None
        plain.terminate()
        info = wait_for_exit(host, 10)
        assert info is not None and info.returncode == -signal.SIGTERM
    finally:
        for proc_ in (plain, wrapped, other):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc_.pid, signal.SIGKILL)  # the wrapper's child too
            proc_.wait(10)
            if proc_.stdout is not None:
                proc_.stdout.close()


class _FakeGraphNode:
    def __init__(self) -> None:
        self.names: list[tuple[str, str]] = []

    def get_node_names_and_namespaces(self) -> list[tuple[str, str]]:
        return list(self.names)


class _FakeCoordinator:
    """Just what RespawnWatch asks of a coordinator: no agents, no children, a graph."""

    started = True
    domain_id = 232

    def __init__(self) -> None:
        self.node = _FakeGraphNode()
        self.graph = self

    def agents(self) -> list[Any]:
        return []

    def children(self) -> list[Any]:
        return []


def _watch(coord: _FakeCoordinator, seen: list[Respawn]) -> RespawnWatch:
    me = psutil.Process()
    killed = HostProcess(pid=2**22 + 1, create_time=0.0, source="cmdline",
                         cmdline=["no-such-program-kill-test"], nodes=["/ghost"], process=me)
    return RespawnWatch(cast(Any, coord), "/ghost", killed, time.time(),
                        on_respawn=seen.append, on_visible=seen.append)


@pytest.mark.parametrize("before, after, back", [
    ([[("ghost", "/")]] * 3, [("ghost", "/")] * 2, True),    # stale entry, then a new one
    ([[("ghost", "/")], []], [("ghost", "/")], True),        # clean exit, then back
    ([[("ghost", "/")]] * 3, [("ghost", "/")], False),       # only the stale entry
    ([[], []], [("ghost", "/ns")], False),                   # another node: /ns/ghost
])
def test_the_graph_counts_instances_not_presence(before: list[list[tuple[str, str]]],
                                                 after: list[tuple[str, str]],
                                                 back: bool) -> None:
    coord, seen = _FakeCoordinator(), []
    watch = _watch(coord, seen)
    for names in before:
        coord.node.names = names
        assert watch.poll_once(scan=True) is None
    coord.node.names = after
    respawn = watch.poll_once(scan=True)
    if not back:
        assert respawn is None and seen == [] and not watch.visible.is_set()
        return
    assert respawn is not None and respawn.pid is None and respawn.evidence == "graph"
    assert respawn.visibility == "graph" and respawn.visible_at is not None
    assert seen == [respawn, respawn] and watch.visible.is_set()


class _CoordinatorWithAgents(_FakeCoordinator):
    def __init__(self) -> None:
        super().__init__()
        self.agent_list: list[Any] = []

    def agents(self) -> list[Any]:
        return list(self.agent_list)


def _remote_watch(coord: _FakeCoordinator, seen: list[Respawn]) -> RespawnWatch:
    """The kill of another host's node that had an agent (its respawn should have one)."""
    killed = HostProcess(pid=4242, create_time=0.0, source="agent", cmdline=["talker"],
                         nodes=["/ghost"], process=cast(Any, None), host="robot1",
                         agent_id="a-old")
    return RespawnWatch(cast(Any, coord), "/ghost", killed, time.time(),
                        on_respawn=seen.append, on_visible=seen.append)


def test_a_new_graph_entry_waits_for_the_agent_a_killed_agent_process_comes_back_with() -> None:
    """The new participant can reach the graph before its agent's report (CI saw
    ``graph`` where ``agent`` was due): the agent, arriving within the grace, is the
    evidence, with its pid."""
    coord, seen = _CoordinatorWithAgents(), []
    watch = _remote_watch(coord, seen)
    coord.node.names = [("ghost", "/")]
    assert watch.poll_once(scan=True) is None  # the stale entry
    coord.node.names = [("ghost", "/")] * 2
    assert watch.poll_once(scan=True) is None and seen == []  # within the grace
    coord.agent_list = [SimpleNamespace(pid=4343, host="robot1", nodes=["/ghost"],
                                        joined_at=time.time())]
    respawn = watch.poll_once(scan=True)
    assert respawn is not None and respawn.evidence == "agent" and respawn.pid == 4343
    assert respawn.visibility == "agent" and watch.visible.is_set()


def test_without_its_agent_the_new_graph_entry_counts_after_the_grace(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A respawn without the agent (restarted outside faultplane's environment) is still
    seen: by the graph, once the grace is over."""
    monkeypatch.setattr(respawn_module, "AGENT_GRACE_S", 0.0)
    coord, seen = _CoordinatorWithAgents(), []
    watch = _remote_watch(coord, seen)
    coord.node.names = [("ghost", "/")]
    assert watch.poll_once(scan=True) is None
    coord.node.names = [("ghost", "/")] * 2
    respawn = watch.poll_once(scan=True)
    assert respawn is not None and respawn.pid is None and respawn.evidence == "graph"
    assert respawn.visibility == "graph" and seen == [respawn, respawn]


def test_the_guardian_resumes_a_paused_process_only_if_it_is_still_the_same() -> None:
    from faultplane import guardian
    from faultplane.processes import stop_process, threads_stopped

    sleeper = subprocess.Popen(["sleep", "30"])
    try:
        proc = psutil.Process(sleeper.pid)
        assert stop_process(proc, 2.0) and threads_stopped(sleeper.pid)
        stat = guardian.process_stat(sleeper.pid)
        assert stat is not None
        assert guardian.resume_paused({sleeper.pid: stat[2] + 1}) == 0  # another start: reused
        assert threads_stopped(sleeper.pid)
        assert guardian.resume_paused({sleeper.pid: stat[2]}) == 1
        deadline = time.monotonic() + 5
        while threads_stopped(sleeper.pid) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proc.status() != psutil.STATUS_STOPPED
    finally:
        sleeper.kill()
        sleeper.wait()
