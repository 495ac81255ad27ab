"""Bad input of the several-hosts API: host names, router options, the host and router
commands (no rig needed: each is refused before anything starts)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from faultplane import Coordinator
from tests.helpers import FAULTPLANE, shell_env, wait_until


def test_router_and_listen_exclude_each_other() -> None:
    with pytest.raises(ValueError, match="router and listen exclude each other"):
        Coordinator(router="tcp/127.0.0.1:7447", listen="tcp/127.0.0.1:7448")


def test_an_invalid_router_endpoint_is_refused_at_the_call() -> None:
    with pytest.raises(ValueError, match="invalid router endpoint 'tcp/nowhere'"):
        Coordinator(router="tcp/nowhere")


@pytest.mark.system
def test_spawn_on_an_invalid_host_name_starts_nothing() -> None:
    with Coordinator(in_process_agent=False) as coord:
        with pytest.raises(ValueError, match="invalid host name 'two words'"):
            coord.spawn(["true"], host="two words")
        assert coord.children() == []


def run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([FAULTPLANE, *argv], capture_output=True, text=True, timeout=60,
                          env=shell_env())


def test_host_command_mistakes_are_one_line(tmp_path: Path) -> None:
    secret = tmp_path / "secret"
    secret.write_text("00" * 32)
    cases = [
        (["host", "--session", "s", "--secret-file", str(secret)], "no coordinator endpoint"),
        (["host", "--connect", "tcp/127.0.0.1:7447", "--session", "s", "--secret-file",
          str(secret), "--name", "a/b"], "--name: invalid host name 'a/b'"),
        (["router", "--listen", "tcp/127.0.0.1:7447", "--auth-file", str(tmp_path / "no")],
         "auth file"),
        (["router", "--listen", "tcp/127.0.0.1:99999", "--auth-file", str(secret)],
         "not within 1..65535"),
        (["router", "--auth-file", str(secret)], "--listen"),
        (["host", "--connect", "tcp/127.0.0.1:7447", "--session", "s", "--secret-file",
          str(secret), "--log-dir", str(secret / "logs")], "--log-dir:"),
    ]
    for argv, message in cases:
        result = run(*argv)
        assert result.returncode == 2, (argv, result.stderr)
        assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1, \
            result.stderr


def test_a_host_agent_executes_its_commands_and_refuses_malformed_ones(tmp_path: Path) -> None:
    import os
    import signal
    import sys

    from faultplane.host_agent import HostAgent
    from faultplane_agent import protocol

    agent = HostAgent(endpoint="tcp/127.0.0.1:9", session_id="s", secret=b"x" * 32,
                      name="here", child_env=dict(os.environ), graph_env={},
                      log_dir=tmp_path)
    try:
        with pytest.raises(TypeError, match="argv must be a non-empty list"):
            agent.execute(protocol.CMD_SPAWN, {"argv": "true"})
        with pytest.raises(TypeError, match="env must be an object of strings"):
            agent.execute(protocol.CMD_SPAWN, {"argv": ["true"], "env": {"A": 1}})
        with pytest.raises(ValueError, match="unknown host command"):
            agent.execute("format_disk", {})
        started = agent.execute(protocol.CMD_SPAWN, {
            "argv": [sys.executable, "-c", "import time; time.sleep(60)"], "agent": False})
        pid = int(started["pid"])
        state = agent.process_state(pid)
        assert state["alive"] is True and state["threads_stopped"] is False
        assert agent.execute(protocol.CMD_SIGNAL, {"pid": pid, "signal": signal.SIGKILL}) == {}

        def ended() -> dict[str, object] | None:
            now = agent.process_state(pid)
            return now if not now["alive"] else None
        final = wait_until(ended, 10, "the spawned process to end")
        assert final["returncode"] == -signal.SIGKILL  # reaped by its launcher: known
        gone = agent.execute(protocol.CMD_SIGNAL, {"pid": pid, "signal": signal.SIGTERM})
        assert gone["gone"] is True
    finally:
        agent.close()
    with pytest.raises(ValueError, match="invalid host name"):
        HostAgent(endpoint="tcp/127.0.0.1:9", session_id="s", secret=b"x" * 32,
                  name="no/slash", child_env={}, graph_env={}, log_dir=tmp_path)


def test_a_host_agent_removes_its_temporary_log_directory_and_keeps_a_given_one(
        tmp_path: Path) -> None:
    """As the coordinator's run directory: a temporary one goes once the children it
    started are gone (its logs with it), one given (``--log-dir``) stays."""
    import os
    import sys

    from faultplane.host_agent import HostAgent
    from faultplane_agent import protocol

    def run_one(log_dir: Path | None) -> tuple[Path, Path]:
        agent = HostAgent(endpoint="tcp/127.0.0.1:9", session_id="s", secret=b"x" * 32,
                          name="here", child_env=dict(os.environ), graph_env={},
                          log_dir=log_dir)
        try:
            started = agent.execute(protocol.CMD_SPAWN, {
                "argv": [sys.executable, "-c", "print('up', flush=True)"], "agent": False})
            log = Path(str(started["log"]))
            assert log.parent == agent.log_dir or agent.log_dir in log.parents
        finally:
            agent.close()
        return agent.log_dir, log

    temporary, _ = run_one(None)
    assert temporary.name.startswith("faultplane-host-here-")
    assert not temporary.exists(), sorted(temporary.rglob("*"))
    kept, log = run_one(tmp_path / "logs")
    assert kept == tmp_path / "logs" and log.exists()


def test_agent_timestamps_are_put_on_the_coordinators_clock(tmp_path: Path) -> None:
    """An agent event's time (the agent's clock) is shifted by that agent's offset."""
    from faultplane.control import AgentInfo, ControlPlane
    from faultplane.events import Event
    from faultplane_agent import protocol

    secret = b"k" * 32
    plane = ControlPlane("sid", secret, "tcp/127.0.0.1:9", auth_file=str(tmp_path / "auth"))
    ahead = AgentInfo("7-ab")
    ahead.note_clock(100.0, 100.002, 102.001)  # its clock is 2 s ahead, within 1 ms
    plane._agents["7-ab"] = ahead
    seen: list[Event] = []
    plane.events.subscribe(seen.append)

    class Sample:
        def __init__(self, body: dict[str, object]) -> None:
            self.payload = self
            self._data = protocol.sign(secret, "sid", protocol.MSG_EVENT, body)

        def to_bytes(self) -> bytes:
            return self._data

    plane._event_sample(Sample({"event": "mutator_error", "agent": "7-ab", "pid": 7,
                                "time": 1000.0}))
    plane._event_sample(Sample({"event": "mutator_error", "agent": "8-cd", "pid": 8,
                                "time": 1000.0}))  # offset unknown: as it came
    assert [round(e.time, 6) for e in seen] == [998.0, 1000.0]
    assert plane.to_coordinator_time("7-ab", 50.0) == pytest.approx(48.0)


def test_a_host_agent_scans_its_host_for_a_node_and_refuses_malformed_scans(
        tmp_path: Path) -> None:
    """CMD_FIND_NODE: the coordinator's psutil scan, run by the host agent (in the run's
    domain, without the pids it is told to leave out)."""
    import sys
    import time

    from faultplane.host_agent import HostAgent
    from faultplane_agent import protocol

    agent = HostAgent(endpoint="tcp/127.0.0.1:9", session_id="s", secret=b"x" * 32,
                      name="here", child_env={}, graph_env={"ROS_DOMAIN_ID": "77"},
                      log_dir=tmp_path)
    argv = [sys.executable, "-c", "import time; time.sleep(60)", "--ros-args", "-r",
            "__node:=scanned"]
    try:
        assert agent.domain_id == 77
        for body, error, message in [
            ({"name": "no slash"}, ValueError, "node"),
            ({"name": "/scanned", "exclude": "7"}, TypeError, "exclude must be a list"),
            ({"name": "/scanned", "created_after": "now"}, TypeError, "created_after"),
            ({"name": "/scanned", "same_cmdline": "x"}, TypeError, "same_cmdline"),
        ]:
            with pytest.raises(error, match=message):
                agent.execute(protocol.CMD_FIND_NODE, body)
        before = time.time() - 1.0
        pid = int(agent.execute(protocol.CMD_SPAWN, {"argv": argv, "agent": False})["pid"])
        # Until the child has exec'd, its command line is still the forking parent's.
        found = wait_until(lambda: agent.execute(protocol.CMD_FIND_NODE,
                                                 {"name": "/scanned"})["processes"], 10,
                           "the spawned process's command line naming /scanned")
        assert [(p["pid"], p["cmdline"], p["explicit"]) for p in found] == [
            (pid, argv, ["/scanned"])]
        assert found[0]["create_time"] >= before
        assert agent.execute(protocol.CMD_FIND_NODE, {"name": "/scanned", "exclude": [pid]}
                             ) == {"processes": []}
        assert agent.execute(protocol.CMD_FIND_NODE, {"name": "/scanned", "created_after":
                                                      time.time() + 60}) == {"processes": []}
        other = HostAgent(endpoint="tcp/127.0.0.1:9", session_id="s", secret=b"x" * 32,
                          name="there", child_env={}, graph_env={"ROS_DOMAIN_ID": "78"},
                          log_dir=tmp_path)  # another run's domain: not its node
        assert other.find_node({"name": "/scanned"}) == {"processes": []}
        other.close()
    finally:
        agent.close()
