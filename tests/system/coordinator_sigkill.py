"""A coordinator in a process of its own, SIGKILLed while one fault block is open: what
the fail-safe tests of the service and action faults share."""

from __future__ import annotations

import json
import signal
import textwrap
import time
from pathlib import Path

from tests.detached import detached_processes
from tests.helpers import PYTHON, wait_until
from tests.system.test_reliability import session_env

# argv: run directory, the nodes to wait for (JSON), the block (an expression on the
# names of ``faultplane``), entered and never left.
COORDINATOR_PROCESS = textwrap.dedent("""
    import json, pathlib, sys, threading, time
    import faultplane
    run = pathlib.Path(sys.argv[1])
    coord = faultplane.Coordinator(run_dir=run, in_process_agent=False).start()
    (run / "ready").write_text("1")
    coord.wait_for(json.loads(sys.argv[2]), timeout=60)
    eval(sys.argv[3], vars(faultplane)).__enter__()
    # Written whole, then renamed: the test reads it as soon as it exists.
    (run / "installed.part").write_text(str(time.time_ns()))
    (run / "installed.part").replace(run / "installed")
    threading.Event().wait()
""")


def restored_after_sigkill(tmp_path: Path, block: str, nodes: dict[str, list[str]],
                           outcomes: Path, *, faulted: str, settle_s: float) -> float:
    """Run ``nodes`` (name: argv) with agents of a coordinator process holding ``block``;
    once three outcomes after the block's entry (and ``settle_s``) are all ``faulted``,
    SIGKILL the coordinator; the ms from the kill to the first ``ok`` outcome.

    ``outcomes``: the lines ``<time ns> <n> <outcome> ...`` a continuous example client
    appends. Fails if a node died meanwhile.
    """
    run_dir, script = tmp_path / "run", tmp_path / "coordinator_process.py"
    script.write_text(COORDINATOR_PROCESS)

    def lines() -> list[list[str]]:
        return [line.split(" ") for line in outcomes.read_text().splitlines()] \
            if outcomes.exists() else []

    with detached_processes(tmp_path) as detached:
        coordinator = detached.popen([PYTHON, str(script), str(run_dir),
                                      json.dumps([f"/{name}" for name in nodes]), block],
                                     "coordinator")
        wait_until((run_dir / "ready").exists, 60, "the coordinator process to start")
        env = session_env(run_dir)
        procs = [detached.popen(argv, name, env) for name, argv in nodes.items()]
        installed_file = run_dir / "installed"
        wait_until(installed_file.exists, 90, "the coordinator process to open its block")
        since_ns = int(installed_file.read_text()) + int(settle_s * 1e9)
        during = wait_until(lambda: len(in_block := [
            p for p in lines() if int(p[0]) > since_ns]) >= 3 and in_block,
            30, "three outcomes in the block")
        assert all(p[2] == faulted for p in during), during[:3]
        killed_ns = time.time_ns()
        coordinator.send_signal(signal.SIGKILL)
        coordinator.wait(10)
        normal = wait_until(lambda: [p for p in lines() if int(p[0]) > killed_ns
                                     and p[2] == "ok"], 10,
                            "a normal outcome after the coordinator's SIGKILL")
        assert all(p.poll() is None for p in procs), "a node died"
        return (int(normal[0][0]) - killed_ns) / 1e6
