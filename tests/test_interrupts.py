"""Clean-up work run to completion (``faultplane.interrupts``): the reused worker thread
keeps what a non-daemon thread per piece of work guaranteed."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

# The main thread leaves run_to_completion by an exception of a signal handler (as a
# test timeout does) while the work still runs; the interpreter then exits. A second
# piece of work handed over meanwhile finds the worker busy and gets a thread of its own.
SCRIPT = textwrap.dedent("""
    import signal, sys, threading, time
    from pathlib import Path
    from faultplane.interrupts import run_to_completion

    out = Path(sys.argv[1])
    started, interrupted = threading.Event(), threading.Event()

    def slow(name, seconds):
        def work():
            started.set()
            time.sleep(seconds)
            out.joinpath(name).write_text("done")
        return work

    def timeout(signum, frame):
        if started.is_set() and not interrupted.is_set():  # not a late one of the last
            interrupted.set()
            raise TimeoutError("the test timed out")

    def interrupt_once_started():
        # Again until handled: a signal that lands just before the main thread blocks
        # is only handled when it wakes (CPython).
        if started.wait(10):
            while not interrupted.is_set():
                signal.pthread_kill(threading.main_thread().ident, signal.SIGALRM)
                interrupted.wait(0.01)

    signal.signal(signal.SIGALRM, timeout)
    run_to_completion(lambda: out.joinpath("first").write_text("done"), "first")
    # The worker's outlasts the other thread's, which the interpreter waits for anyway.
    for name, seconds in (("second", 3.0), ("third", 0.5)):
        started.clear()
        interrupted.clear()
        threading.Thread(target=interrupt_once_started).start()
        try:
            run_to_completion(slow(name, seconds), name)
        except TimeoutError:
            pass
        assert not out.joinpath(name).exists(), "the work ended before the interrupt"
    """)


def test_the_interpreter_exit_waits_for_work_left_running(tmp_path: Path) -> None:
    script = tmp_path / "leave_work_running.py"
    script.write_text(SCRIPT)
    done = subprocess.run([sys.executable, str(script), str(tmp_path)], timeout=60,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    # The third went to a thread of its own: the worker still ran the second.
    assert sorted(p.name for p in tmp_path.glob("*") if p != script) == [
        "first", "second", "third"], done.stderr
