"""The ``faultplane`` command, as a user runs it from a shell, against a real run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from faultplane import Coordinator, drop_messages
from tests.helpers import FAULTPLANE, PYTHON, node_script, received, shell_env, wait_until

pytestmark = pytest.mark.system

def bare_python(directory: Path) -> str:
    """A Python of this version without any package (no zenoh, wrapt, rclpy, faultplane)."""
    base = Path(sys.base_prefix) / "bin" / f"python{sys.version_info[0]}.{sys.version_info[1]}"
    subprocess.run([str(base), "-m", "venv", "--without-pip", str(directory)], check=True,
                   timeout=120)
    return str(directory / "bin" / "python")


def test_run_joins_the_runs_graph_from_a_fresh_shell(faultplane: Coordinator,
                                                      tmp_path: Path) -> None:
    heard = tmp_path / "heard.txt"
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(heard),
                      "--name", "cli_listener"])
    log = (tmp_path / "run.log").open("w")
    proc = subprocess.Popen([FAULTPLANE, "run", "--session-file",
                             str(faultplane.run_dir / "session.json"), "--",
                             PYTHON, node_script("talker.py"), "--name", "run_talker",
                             "--prefix", "run"], env=shell_env(), stdout=log, stderr=log)
    try:
        faultplane.wait_for(["/run_talker", "/cli_listener"], timeout=30)
        wait_until(lambda: any(d.startswith("run:") for d in received(heard)), 30,
                   "the coordinator's listener to hear the talker started by faultplane run")
        with drop_messages("/chatter", 1.0) as dropped:
            counts = wait_until(
                lambda: (c := dropped.read_counters().per_process.get(proc.pid)) and
                c["dropped"] >= 20 and c, 30, "the run talker's agent to drop 20 messages")
            assert counts["dropped"] == counts["seen"], counts
        before = len(received(heard))
        wait_until(lambda: len(received(heard)) >= before + 5, 30,
                   "the listener to hear the run talker again after the drop")
    finally:
        proc.terminate()
        proc.wait(30)
        log.close()


def test_status_shows_public_parameters_and_live_counters(faultplane: Coordinator) -> None:
    faultplane.spawn([PYTHON, node_script("talker.py"), "--name", "status_talker",
                      "--rate", "100"])
    faultplane.wait_for(["/status_talker"], timeout=30)
    session_file = str(faultplane.run_dir / "session.json")
    with drop_messages("/chatter", 0.5, seed=3) as dropped:
        wait_until(lambda: dropped.read_counters().seen >= 50, 30, "the talker's agent to see 50")
        seen_before = dropped.read_counters().seen
        as_json = subprocess.run([FAULTPLANE, "status", "--json", "--session-file",
                                  session_file], capture_output=True, text=True, timeout=60,
                                 env=shell_env())
        table = subprocess.run([FAULTPLANE, "status", "--session-file", session_file],
                               capture_output=True, text=True, timeout=60, env=shell_env(),)
        seen_after = dropped.read_counters().seen
    assert as_json.returncode == 0, as_json.stderr
    assert "salt" not in as_json.stdout and "seed_given" not in as_json.stdout
    status = json.loads(as_json.stdout)
    (fault,) = status["faults"]
    assert fault["params"] == {"rate": 0.5, "seed": 3}
    assert seen_before <= fault["counters"]["seen"] <= seen_after, (fault, seen_before,
                                                                     seen_after)
    assert fault["counters"]["dropped"] > 0
    talker = next(a for a in status["agents"] if "/status_talker" in a["nodes"])
    (installed,) = talker["faults"]
    assert installed["params"] == fault["params"]
    assert installed["counters"]["seen"] > 0  # live, per agent
    assert table.returncode == 0, table.stderr
    assert "salt" not in table.stdout and "seed_given" not in table.stdout
    assert "seed=3" in table.stdout and "dropped" in table.stdout, table.stdout


def _run_with(python: str, session_file: Path,
              env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([FAULTPLANE, "run", "--session-file", str(session_file), "--",
                           python, "-c", "print('the command ran')"],
                          capture_output=True, text=True, timeout=120, env=env)


def test_a_python_without_the_agents_dependencies_warns_in_one_line(tmp_path: Path) -> None:
    python = bare_python(tmp_path / "bare")
    wrapt_only = tmp_path / "wrapt_only"  # an interpreter that has some of them
    wrapt_only.mkdir()
    import wrapt

    (wrapt_only / "wrapt").symlink_to(Path(wrapt.__file__).parent)
    with Coordinator(in_process_agent=False) as coord:
        session_file = coord.run_dir / "session.json"
        for extra_path, missing in ((None, "zenoh, wrapt, orjson"),
                                    (wrapt_only, "zenoh, orjson")):
            env = shell_env()
            if extra_path is not None:
                env["PYTHONPATH"] = str(extra_path)
            result = _run_with(python, session_file, env)
            assert result.returncode == 0, result.stderr
            assert result.stdout == "the command ran\n"
            lines = result.stderr.strip().splitlines()
            assert len(lines) == 1, f"not one line:\n{result.stderr}"
            assert "Traceback" not in result.stderr
            assert lines[0].startswith("faultplane: no agent in this process"), lines[0]
            assert f"cannot import {missing};" in lines[0], lines[0]
            assert python in lines[0], lines[0]
        assert coord.agents() == []


def test_an_agent_handed_an_invalid_endpoint_says_so_in_one_line() -> None:
    import faultplane_agent

    env = shell_env()
    env.update({"FAULTPLANE_ENDPOINT": "tcp/127.0.0.1:99999", "FAULTPLANE_SESSION": "s",
                "FAULTPLANE_SECRET": "00" * 32, "PYTHONPATH": faultplane_agent.bootstrap_dir()})
    result = subprocess.run([PYTHON, "-c", "print('the command ran')"], env=env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stdout == "the command ran\n", result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("faultplane: no agent in this process"), lines[0]
    assert "port 99999 is not within 1..65535" in lines[0], lines[0]
