"""The foundation, with real parts: node processes, Fast DDS, Zenoh, child processes."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import psutil
import pytest

import faultplane_agent
from faultplane import Coordinator
from faultplane_agent import protocol
from tests.helpers import PYTHON, node_script, wait_until

pytestmark = pytest.mark.system

# A script that reports, into a JSON file, whether it got an agent and what it imported.
PROBE = textwrap.dedent("""
    import json, sys, time
    import rclpy
    rclpy.init()
    node = rclpy.create_node(sys.argv[2])
    agent_loaded = "faultplane_agent" in sys.modules
    agent = None
    if agent_loaded:
        import faultplane_agent
        agent = faultplane_agent.current()
    json.dump({"agent_loaded": agent_loaded, "agent": agent is not None,
               "modules": sorted(m for m in sys.modules if m.startswith("faultplane")),
               "chained": "chained_marker" in sys.modules}, open(sys.argv[1], "w"))
    deadline = time.monotonic() + float(sys.argv[3]) if len(sys.argv) > 3 else None
    while rclpy.ok() and (deadline is None or time.monotonic() < deadline):
        rclpy.spin_once(node, timeout_sec=0.1)
""")


def _probe(tmp_path: Path, name: str) -> tuple[Path, Path]:
    script = tmp_path / f"probe_{name}.py"
    script.write_text(PROBE)
    return script, tmp_path / f"{name}.json"


def test_plain_rclpy_child_shows_up_with_pid_and_nodes(faultplane: Coordinator) -> None:
    child = faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "chatter",
                              "--ros-args", "-r",
                              "__node:=plain_talker", "-r", "__ns:=/robot"])
    agents = faultplane.wait_for(["/robot/plain_talker"], timeout=30)
    mine = [a for a in agents if a.pid == child.pid]
    assert len(mine) == 1, f"no agent with pid {child.pid} in {agents}"
    assert mine[0].nodes == ["/robot/plain_talker"]
    assert mine[0].host
    assert [p["topic"] for p in mine[0].publishers] == ["/robot/chatter"]


def test_child_without_env_has_no_agent(faultplane: Coordinator, tmp_path: Path) -> None:
    script, out = _probe(tmp_path, "bare")
    child = faultplane.spawn([PYTHON, str(script), str(out), "bare"], agent=False)
    faultplane.wait_for_graph(["/bare"], timeout=30)
    data = json.loads(wait_until(lambda: out.exists() and out.read_text(), 10, "probe file"))
    assert data == {"agent_loaded": False, "agent": False, "modules": [], "chained": False}
    assert all(a.pid != child.pid for a in faultplane.agents())


def test_sitecustomize_chains_and_gates_on_the_environment(tmp_path: Path) -> None:
    other = tmp_path / "other_site"
    other.mkdir()
    (other / "sitecustomize.py").write_text("import sys; sys.modules['chained_marker'] = sys\n")
    with Coordinator() as coord:
        script, out = _probe(tmp_path, "chained")
        env = coord.env()
        env["PYTHONPATH"] = os.pathsep.join([faultplane_agent.bootstrap_dir(), str(other)])
        proc = subprocess.Popen([PYTHON, str(script), str(out), "chained", "30"], env=env)
        try:
            coord.wait_for(["/chained"], timeout=30)
            data = json.loads(wait_until(lambda: out.exists() and out.read_text(), 10, "probe"))
            assert data["chained"] and data["agent"]
        finally:
            proc.terminate()
            proc.wait(10)
    # Same path, no faultplane variables: the chained sitecustomize runs, nothing of ours.
    script, out = _probe(tmp_path, "ungated")
    env = {k: v for k, v in os.environ.items() if not k.startswith("FAULTPLANE")}
    env["PYTHONPATH"] = os.pathsep.join([faultplane_agent.bootstrap_dir(), str(other)])
    subprocess.run([PYTHON, str(script), str(out), "ungated", "0"], env=env, check=True,
                   timeout=60)
    data = json.loads(out.read_text())
    assert data == {"agent_loaded": False, "agent": False, "modules": [], "chained": True}


def test_child_started_before_the_coordinator_joins_once_it_listens(tmp_path: Path) -> None:
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    coord = Coordinator(listen=endpoint, domain_id=_free_domain())
    script, out = _probe(tmp_path, "early")
    env = dict(os.environ)
    env.update({protocol.ENV_ENDPOINT: endpoint, protocol.ENV_SESSION: coord.session_id,
                protocol.ENV_SECRET: coord._secret.hex(),
                "ROS_DOMAIN_ID": str(coord._requested_domain),
                "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                "PYTHONPATH": faultplane_agent.bootstrap_dir()})
    proc = subprocess.Popen([PYTHON, str(script), str(out), "early", "60"], env=env)
    try:
        wait_until(out.exists, 30, "the early child to start its node")
        with coord:
            started = time.monotonic()
            coord.wait_for(["/early"], timeout=10)
            joined_after = time.monotonic() - started
        assert joined_after < 10
    finally:
        proc.kill()
        proc.wait(10)


def test_teardown_leaves_no_process_behind_even_if_signals_are_ignored() -> None:
    with Coordinator() as coord:
        stubborn = coord.spawn([PYTHON, node_script("talker.py"), "--ignore-sigterm",
                                "--ignore-sigint", "--name", "stubborn"])
        polite = coord.spawn([PYTHON, node_script("talker.py"), "--name", "polite"])
        coord.wait_for(["/stubborn", "/polite"], timeout=30)
        pids = [stubborn.pid, polite.pid]
    for pid in pids:
        assert not psutil.pid_exists(pid), f"pid {pid} survived teardown"
    assert stubborn.returncode == -signal.SIGKILL
    assert polite.returncode is not None


def test_teardown_after_a_failing_test_body() -> None:
    pid = -1
    with pytest.raises(AssertionError), Coordinator() as coord:
        pid = coord.spawn([PYTHON, node_script("talker.py"), "--name", "doomed"]).pid
        coord.wait_for(["/doomed"], timeout=30)
        raise AssertionError("the test failed")
    assert not psutil.pid_exists(pid)


def test_two_coordinators_do_not_see_each_other() -> None:
    with Coordinator(in_process_agent=False) as one, Coordinator(in_process_agent=False) as two:
        assert one.domain_id != two.domain_id
        a = one.spawn([PYTHON, node_script("talker.py"), "--name", "iso_one"])
        b = two.spawn([PYTHON, node_script("talker.py"), "--name", "iso_two"])
        one.wait_for(["/iso_one"], timeout=30)
        two.wait_for(["/iso_two"], timeout=30)
        assert {x.pid for x in one.agents()} == {a.pid}
        assert {x.pid for x in two.agents()} == {b.pid}
        assert "/iso_two" not in one.graph.node_names()


def test_node_with_agent_exits_promptly_on_sigint_and_on_return(
        faultplane: Coordinator, tmp_path: Path) -> None:
    child = faultplane.spawn([PYTHON, node_script("talker.py"), "--name", "interrupted"])
    faultplane.wait_for(["/interrupted"], timeout=30)
    os.kill(child.pid, signal.SIGINT)
    assert child.wait(10) is not None, "node with an agent did not exit on SIGINT"
    script, out = _probe(tmp_path, "returns")
    done = faultplane.spawn([PYTHON, str(script), str(out), "returns", "2"])
    assert done.wait(30) == 0, f"did not return promptly: {done.log_tail()}"
    assert json.loads(out.read_text())["agent"]


# A coordinator whose process ignores SIGINT (as a background job of a script would), and
# two children that install no SIGINT handler of their own (rclpy would install one).
SIGINT_IGNORED_COORDINATOR = textwrap.dedent("""
    import logging, signal, sys, time
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, stream=sys.stdout)
    from faultplane import Coordinator
    with Coordinator(in_process_agent=False) as coord:
        sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
        first = coord.spawn(sleeper, name="deaf_one", agent=False)
        coord.spawn(sleeper, name="deaf_two", agent=False)
        ignored = 0
        deadline = time.monotonic() + 30
        while not ignored and time.monotonic() < deadline:
            with open(f"/proc/{first.pid}/status") as status:
                ignored = next(int(line.split()[1], 16) for line in status
                               if line.startswith("SigIgn:")) & (1 << (signal.SIGINT - 1))
            time.sleep(0.01)
        print("child ignores SIGINT:", bool(ignored))
""")


def test_a_coordinator_that_ignores_sigint_warns_once_that_its_children_inherit_it(
        tmp_path: Path) -> None:
    script = tmp_path / "deaf.py"
    script.write_text(SIGINT_IGNORED_COORDINATOR)
    done = subprocess.run([PYTHON, str(script)], text=True, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, timeout=120)
    assert done.returncode == 0, done.stdout[-3000:]
    assert "child ignores SIGINT: True" in done.stdout, done.stdout[-3000:]
    assert done.stdout.count("SIGINT is ignored in this process") == 1, done.stdout[-3000:]


def test_fork_after_agent_start_does_not_hang(faultplane: Coordinator, tmp_path: Path) -> None:
    script = tmp_path / "forker.py"
    out = tmp_path / "fork.json"
    script.write_text(textwrap.dedent(f"""
        import json, os, sys, time
        import rclpy, faultplane_agent
        rclpy.init()
        node = rclpy.create_node("forker")
        agent = faultplane_agent.current()
        agent.session.connected.wait(10)
        pid = os.fork()
        if pid == 0:
            # A forked child: dormant agent, must neither hang nor crash.
            dormant = faultplane_agent.current().session.dormant
            os._exit(0 if dormant else 3)
        _, status = os.waitpid(pid, 0)
        json.dump({{"child_status": status}}, open({str(out)!r}, "w"))
        rclpy.shutdown()
    """))
    child = faultplane.spawn([PYTHON, str(script)])
    assert child.wait(30) == 0, child.log_tail()
    assert json.loads(out.read_text()) == {"child_status": 0}


def test_cli_status_and_run_end_to_end(faultplane: Coordinator, tmp_path: Path) -> None:
    faultplane.spawn([PYTHON, node_script("talker.py"), "--name", "cli_talker"])
    faultplane.wait_for(["/cli_talker"], timeout=30)
    session_file = faultplane.run_dir / "session.json"
    cli = [PYTHON, "-m", "faultplane.cli"]
    table = subprocess.run([*cli, "status", "--session-file", str(session_file)],
                           capture_output=True, text=True, timeout=60)
    assert table.returncode == 0, table.stderr
    assert "/cli_talker" in table.stdout and "/chatter" in table.stdout
    as_json = subprocess.run([*cli, "status", "--json", "--session-file", str(session_file)],
                             capture_output=True, text=True, timeout=60)
    status = json.loads(as_json.stdout)
    assert status["session"] == faultplane.session_id
    assert any("/cli_talker" in a["nodes"] for a in status["agents"])

    # `faultplane run` equips a process the coordinator did not start.
    script, out = _probe(tmp_path, "run_cli")
    env = {k: v for k, v in os.environ.items() if not k.startswith("FAULTPLANE")}
    proc = subprocess.Popen([*cli, "run", "--session-file", str(session_file), "--",
                             PYTHON, str(script), str(out), "run_cli", "60"], env=env)
    try:
        faultplane.wait_for(["/run_cli"], timeout=30)
        assert any(a.pid == proc.pid for a in faultplane.agents())
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.parametrize("argv, message", [
    (["run"], "run needs a command"),
    (["status", "--session", "x", "--connect", "tcp/127.0.0.1:1", "--secret-file", "/nope"],
     "secret file /nope does not exist"),
    (["status", "--session-file", "/nope.json"], "cannot read session file"),
    (["frobnicate"], "invalid choice"),
    ([], "a command is needed"),
])
def test_cli_mistakes_are_one_line_errors(argv: list[str], message: str) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FAULTPLANE")}
    result = subprocess.run([PYTHON, "-m", "faultplane.cli", *argv], capture_output=True,
                            text=True, env=env, timeout=60)
    assert result.returncode == 2
    assert message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "Traceback" not in result.stderr


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _free_domain() -> int:
    import random

    return random.randint(150, 230)


if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)


# ---------------------------------------------------------------------- /dev/shm
# Other runs on this machine create and remove Fast DDS files all the time, so a test
# judges only the files its own processes used: those that stay, with nobody using them.


def _shm_names_used_by(pids: list[int]) -> set[str]:
    """Fast DDS files in /dev/shm that ``pids`` hold open or mapped, with their companions."""
    names: set[str] = set()
    for pid in pids:
        paths = []
        with contextlib.suppress(OSError):
            for fd in os.listdir(f"/proc/{pid}/fd"):
                with contextlib.suppress(OSError):
                    paths.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
        with contextlib.suppress(OSError), open(f"/proc/{pid}/maps") as maps:
            paths.extend(line.split(None, 5)[-1].strip() for line in maps if "/dev/shm/" in line)
        names.update(p.removeprefix("/dev/shm/").split(" ")[0] for p in paths
                     if p.startswith("/dev/shm/fastrtps_"))
    for name in list(names):
        if name.startswith("fastrtps_port"):  # the port's mutex and lock file go with it
            port = name.removesuffix("_el").removesuffix("_sl")
            names.update({port, f"sem.{port}_mutex"})
    return names


def shm_leftovers(used: set[str], before: set[str]) -> set[str]:
    """Files of ``used`` that were not there ``before``, still exist and nobody uses."""
    alive = _shm_names_used_by([p.pid for p in psutil.process_iter()])
    return {n for n in used - before if os.path.exists(f"/dev/shm/{n}") and n not in alive
            and not (n.startswith("sem.") and n[4:].removesuffix("_mutex") in alive)}


def test_sigkilled_children_leave_no_fast_dds_segments() -> None:
    before = set(os.listdir("/dev/shm"))
    with Coordinator() as coord:
        child = coord.spawn([PYTHON, node_script("talker.py"), "--name", "shm_victim"])
        coord.wait_for(["/shm_victim"], timeout=30)
        used = _shm_names_used_by([os.getpid(), child.pid])
        assert any(n.startswith("fastrtps_") and "port" not in n for n in used), used
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(10) == -signal.SIGKILL
    left = shm_leftovers(used, before)
    assert not left, f"the graph left Fast DDS segments in /dev/shm: {sorted(left)}"


def test_sigkilled_node_leaves_no_fast_dds_port_behind() -> None:
    """Ports (``fastrtps_port<n>``, its lock, ``sem.fastrtps_port<n>_mutex``) too."""
    from faultplane import kill_node

    before = set(os.listdir("/dev/shm"))
    with Coordinator() as coord:
        child = coord.spawn([PYTHON, node_script("talker.py"), "--name", "port_victim"])
        coord.wait_for(["/port_victim"], timeout=30)
        used = _shm_names_used_by([os.getpid(), child.pid])
        assert any(n.startswith("fastrtps_port") for n in used), used
        with kill_node("/port_victim", signal.SIGKILL) as killed:
            pass
        assert killed.returncode == -signal.SIGKILL
    left = shm_leftovers(used, before)
    assert not left, f"the SIGKILLed node's Fast DDS files stayed in /dev/shm: {sorted(left)}"


RUN_ENVIRONMENT = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                   "FASTDDS_BUILTIN_TRANSPORTS", "AMENT_PREFIX_PATH")


def _node_in_this_process(name: str) -> tuple[Any, Any]:
    """An rclpy node of the test process, in a context of its own (joins $ROS_DOMAIN_ID)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    return context, rclpy.create_node(name, context=context)


def test_nested_coordinators_stopped_out_of_order_leave_the_environment_right() -> None:
    before = {k: os.environ.get(k) for k in RUN_ENVIRONMENT}
    outer = Coordinator(in_process_agent=False).start()
    inner = Coordinator(in_process_agent=False, transport="default").start()
    try:
        assert os.environ["ROS_DOMAIN_ID"] == str(inner.domain_id)
        # transport="default": the outer run's UDPv4 choice is not the inner run's
        assert (os.environ.get("FASTDDS_BUILTIN_TRANSPORTS")
                == before["FASTDDS_BUILTIN_TRANSPORTS"])
        outer.stop()  # out of order: the inner run is still the current one
        assert os.environ["ROS_DOMAIN_ID"] == str(inner.domain_id)
        context, node = _node_in_this_process("env_probe")
        try:
            inner.wait_for_graph(["/env_probe"], timeout=30)
        finally:
            node.destroy_node()
            context.try_shutdown()
    finally:
        outer.stop()
        inner.stop()
    assert {k: os.environ.get(k) for k in RUN_ENVIRONMENT} == before


# A coordinator in its own process, interrupted (Ctrl-C) by the test.
INTERRUPTED_COORDINATOR = textwrap.dedent("""
    import json, os, pathlib, sys, threading
    from faultplane import Coordinator
    out, talker = pathlib.Path(sys.argv[1]), sys.argv[2]
    with Coordinator() as coord:
        polite = coord.spawn([sys.executable, talker, "--name", "polite"])
        stubborn = coord.spawn([sys.executable, talker, "--name", "stubborn", "--ignore-sigint"])
        coord.wait_for(["/polite", "/stubborn"], timeout=60)
        out.write_text(json.dumps({"run_dir": str(coord.run_dir), "domain": coord.domain_id,
                                   "pids": [os.getpid(), polite.pid, stubborn.pid]}))
        threading.Event().wait()
""")


def domain_is_reserved(domain: int) -> bool:
    """Whether a coordinator (or what it left running) still holds ``domain``'s lock file."""
    from faultplane.coordinator import DOMAIN_LOCK_DIR
    from faultplane.shm import lock_is_held

    return lock_is_held(DOMAIN_LOCK_DIR / f"{domain}.lock")


def _gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def _kill_leftovers(proc: subprocess.Popen[bytes], run_file: Path) -> None:
    """End a coordinator process and the children it reported (if a test failed)."""
    pids = json.loads(run_file.read_text())["pids"] if run_file.exists() else []
    for pid in [proc.pid, *pids]:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    proc.wait(10)


def test_a_second_ctrl_c_during_teardown_still_ends_cleanly(tmp_path: Path) -> None:
    """The first Ctrl-C ends the test body; a second one lands in ``Coordinator.stop``."""
    script, out, log = tmp_path / "interrupted.py", tmp_path / "run.json", tmp_path / "log"
    script.write_text(INTERRUPTED_COORDINATOR)
    before = set(os.listdir("/dev/shm"))
    with open(log, "wb") as sink:
        proc = subprocess.Popen([PYTHON, str(script), str(out), node_script("talker.py")],
                                stdout=sink, stderr=subprocess.STDOUT)
    try:
        run = json.loads(wait_until(lambda: out.exists() and out.read_text(), 60,
                                    "the coordinator process to start its graph"))
        _, polite, stubborn = run["pids"]
        used = _shm_names_used_by(run["pids"])
        proc.send_signal(signal.SIGINT)
        # The teardown has begun: it ended the polite node, it waits for the stubborn one.
        wait_until(lambda: _gone(polite), 10, "the teardown to end the polite node")
        assert not _gone(stubborn)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(60)
    finally:
        _kill_leftovers(proc, out)
    output = log.read_text(errors="replace")
    assert code == -signal.SIGINT, f"exit status {code}:\n{output[-3000:]}"
    assert "FATAL" not in output and output.count("KeyboardInterrupt") >= 1, output[-3000:]
    assert _gone(stubborn), "the stubborn node survived the interrupted teardown"
    assert not Path(run["run_dir"]).exists(), "the run directory (with its secret) stayed"
    assert not domain_is_reserved(run["domain"])
    left = shm_leftovers(used, before)
    assert not left, f"Fast DDS files stayed in /dev/shm: {sorted(left)}"


# A coordinator in its own process with three children, SIGKILLed by the test.
KILLED_COORDINATOR = textwrap.dedent("""
    import json, os, pathlib, sys, threading
    from faultplane import Coordinator
    out, talker = pathlib.Path(sys.argv[1]), sys.argv[2]
    coord = Coordinator().start()
    polite = coord.spawn([sys.executable, talker, "--name", "k_polite"])
    stubborn = coord.spawn([sys.executable, talker, "--name", "k_stubborn",
                            "--ignore-sigint", "--ignore-sigterm"])
    phoenix = coord.spawn([sys.executable, talker, "--name", "k_phoenix"], respawn=True,
                          respawn_delay=0.1)
    coord.wait_for(["/k_polite", "/k_stubborn", "/k_phoenix"], timeout=60)
    os.kill(phoenix.pid, 9)  # its second run: respawned children are guarded too
    assert phoenix.wait_for_run(2, 30)
    coord.wait_for(["/k_phoenix"], timeout=60)
    out.write_text(json.dumps({"domain": coord.domain_id, "run_dir": str(coord.run_dir),
                               "pids": [polite.pid, stubborn.pid, phoenix.pid]}))
    threading.Event().wait()
""")


def test_children_die_with_a_sigkilled_test_process_and_hold_the_domain_until_then(
        tmp_path: Path) -> None:
    script, out, log = tmp_path / "killed.py", tmp_path / "run.json", tmp_path / "log"
    script.write_text(KILLED_COORDINATOR)
    with open(log, "wb") as sink:
        proc = subprocess.Popen([PYTHON, str(script), str(out), node_script("talker.py")],
                                stdout=sink, stderr=subprocess.STDOUT)
    try:
        run = json.loads(wait_until(lambda: out.exists() and out.read_text(), 90,
                                    "the coordinator process to start its graph"))
        domain, pids = run["domain"], run["pids"]
        proc.kill()
        proc.wait(10)
        # The stubborn node ignores SIGINT and SIGTERM: it lives until the SIGKILL.
        assert not _gone(pids[1]) and domain_is_reserved(domain), (
            "the domain was released while the coordinator's children still ran")
        freed_early: list[list[int]] = []

        def released() -> bool:
            if domain_is_reserved(domain):
                return False
            alive = [pid for pid in pids if not _gone(pid)]
            if alive:
                freed_early.append(alive)
            return True

        wait_until(released, 30, f"domain {domain} to be released")
        assert not freed_early, f"domain {domain} free while {freed_early[0]} still ran"
        assert all(_gone(pid) for pid in pids), "orphans of the SIGKILLed test process"
        # The guardian holds the domain until it exits, after removing the run directory.
        assert not Path(run["run_dir"]).exists(), "the run directory (with its secret) stayed"
    finally:
        _kill_leftovers(proc, out)


ENV_PROBE = textwrap.dedent("""
    import json, os, sys
    import rclpy
    rclpy.init()  # needs HOME (or ROS_HOME) for its logging directory
    node = rclpy.create_node("env_probe_child")
    json.dump({k: os.environ.get(k) for k in ("HOME", "PATH", "EXTRA", "ROS_DOMAIN_ID")},
              open(sys.argv[1], "w"))
    node.destroy_node()
    rclpy.shutdown()
""")


def test_spawn_env_adds_to_the_environment_unless_told_to_replace_it(
        faultplane: Coordinator, tmp_path: Path) -> None:
    script, out = tmp_path / "env_probe.py", tmp_path / "env.json"
    script.write_text(ENV_PROBE)
    child = faultplane.spawn([PYTHON, str(script), str(out)], env={"EXTRA": "added"})
    assert child.wait(60) == 0, child.log_tail()
    seen = json.loads(out.read_text())
    assert seen == {"HOME": os.environ["HOME"], "PATH": os.environ["PATH"], "EXTRA": "added",
                    "ROS_DOMAIN_ID": str(faultplane.domain_id)}
    # inherit_env=False: env= is the whole base (the run's variables are still added).
    bare = faultplane.spawn([PYTHON, "-c", "import json, os, sys; json.dump(dict(os.environ), "
                             "open(sys.argv[1], 'w'))", str(tmp_path / "bare.json")],
                            env={"ONLY": "this"}, inherit_env=False, agent=False)
    assert bare.wait(60) == 0, bare.log_tail()
    env = json.loads((tmp_path / "bare.json").read_text())
    assert env["ONLY"] == "this" and "HOME" not in env
    assert env["ROS_DOMAIN_ID"] == str(faultplane.domain_id)


# Comes up; told to (a file appears), destroys its node; told again, exits with 3.
QUITTER = textwrap.dedent("""
    import os, sys, time
    import rclpy
    rclpy.init()
    node = rclpy.create_node(sys.argv[2])
    while not os.path.exists(sys.argv[1] + ".destroy"):
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()  # its agent now reports no node
    while not os.path.exists(sys.argv[1] + ".exit"):
        time.sleep(0.05)
    rclpy.shutdown()
    sys.exit(3)
""")


def test_wait_for_fails_at_once_when_a_child_exits_with_an_error(
        faultplane: Coordinator, tmp_path: Path) -> None:
    from faultplane import ChildExitedError

    # Nodes that were up and then ended (killed, or failing at their end) do not count.
    victim = faultplane.spawn([PYTHON, node_script("talker.py"), "--name", "wf_victim"])
    script, told = tmp_path / "quitter.py", tmp_path / "quit"
    script.write_text(QUITTER)
    quitter = faultplane.spawn([PYTHON, str(script), str(told), "wf_quitter"])
    faultplane.wait_for(["/wf_victim", "/wf_quitter"], timeout=30)
    os.kill(victim.pid, signal.SIGKILL)
    assert victim.wait(10) == -signal.SIGKILL
    Path(f"{told}.destroy").touch()
    wait_until(lambda: any(a.pid == quitter.pid and not a.nodes for a in faultplane.agents()),
               30, "the quitter's agent to report that it hosts no node")
    Path(f"{told}.exit").touch()
    assert quitter.wait(30) == 3, quitter.log_tail()
    faultplane.spawn([PYTHON, node_script("talker.py"), "--name", "wf_fine"])
    broken = faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "fast"],
                              name="wf_broken")
    started = time.monotonic()
    with pytest.raises(ChildExitedError) as info:
        faultplane.wait_for(["/wf_fine", "/wf_broken"], timeout=60)
    assert time.monotonic() - started < 30, "wait_for waited (about) its whole timeout"
    assert info.value.child is broken and info.value.returncode == 2
    message = str(info.value)
    assert "wf_broken" in message and "exited with 2" in message
    assert "invalid float value: 'fast'" in message  # the child's log tail
    assert "wf_victim" not in message.splitlines()[0]
    assert "wf_quitter" not in message.splitlines()[0]
    # One that failed before the wait began is reported at once too.
    with pytest.raises(ChildExitedError):
        faultplane.wait_for_graph(["/wf_broken"], timeout=60)


def _zenoh_threads(pid: int) -> set[str]:
    names = set()
    for task in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError), open(f"/proc/{pid}/task/{task}/comm") as fh:
            names.add(fh.read().strip())
    return {n for n in names if n.split("-")[0] in {"app", "acc", "net", "rx", "tx"}}


def test_agent_runs_zenoh_on_one_worker_and_keeps_a_runtime_the_user_chose(
        faultplane: Coordinator) -> None:
    lean = faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "chatter",
                             "--ros-args", "-r", "__node:=lean_talker"])
    chosen = faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "chatter",
                               "--ros-args", "-r", "__node:=chosen_talker"],
                              env={"ZENOH_RUNTIME": "(app: (worker_threads: 2))"})
    faultplane.wait_for(["/lean_talker", "/chosen_talker"], timeout=30)
    # Only the app pool (its worker, and a blocking thread Zenoh may add to it).
    assert {n.split("-")[0] for n in _zenoh_threads(lean.pid)} == {"app"}, (
        f"the agent's process runs Zenoh threads {_zenoh_threads(lean.pid)}, not one pool")
    # The user's runtime: Zenoh's rx/tx pools stay (only app was resized).
    assert {"rx-0", "tx-0"} <= _zenoh_threads(chosen.pid), _zenoh_threads(chosen.pid)


def _zenoh_shm_mappings(pid: int) -> list[str]:
    with open(f"/proc/{pid}/maps") as maps:
        return sorted({line.split()[-1] for line in maps if line.rstrip().endswith(".zenoh")})


def test_agent_sessions_leave_no_zenoh_shared_memory_file(faultplane: Coordinator) -> None:
    """A Zenoh session with shared memory maps a /dev/shm segment that a SIGKILLed process
    (kill_node, the guardian) never removes: neither the agent nor the coordinator maps one."""
    talker = faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "chatter",
                               "--ros-args", "-r", "__node:=shm_talker"])
    faultplane.wait_for(["/shm_talker"], timeout=30)
    assert _zenoh_shm_mappings(talker.pid) == [], "the agent's Zenoh session maps shared memory"
    assert _zenoh_shm_mappings(os.getpid()) == [], (
        "the coordinator's Zenoh session maps shared memory")


def test_agent_directory_knows_a_fault_as_soon_as_the_barrier_returns(
        faultplane: Coordinator) -> None:
    faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "chatter",
                      "--ros-args", "-r", "__node:=ack_talker"])
    faultplane.wait_for(["/ack_talker"], timeout=30)
    from faultplane import drop_messages

    def talker_faults() -> list[str]:
        agent = next(a for a in faultplane.agents() if a.nodes == ["/ack_talker"])
        return [f["fault_id"] for f in agent.faults]

    # The ack carries the faults (no state publication follows a command): no wait here.
    with drop_messages("/chatter", 0.5, seed=1, coordinator=faultplane) as fault:
        assert talker_faults() == [fault.fault_id]
    assert talker_faults() == []
