"""rmw_faultplane with real processes: C nodes on rcl and rclpy nodes, on the shim and off it."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest

from faultplane import (
    Coordinator,
    FaultInstallError,
    NodeProcess,
    delay_messages,
    drop_messages,
    kill_node,
    launch,
    pause_node,
    skew_clock,
)
from faultplane_agent import native, protocol
from faultplane_agent.seeded import SeededChoice
from tests.detached import detached_processes
from tests.fake_relay import FakeRelay, shim_on
from tests.helpers import FAULTPLANE, PYTHON, node_script, received, shell_env, wait_until
from tests.native import c_node, require_native_layer, wait_for_publisher
from tests.system.test_topic_faults import (
    check_a_fault_entered_as_the_graph_lists_a_new_publisher,
    check_a_moved_fault_keeps_its_counts,
)

pytestmark = [pytest.mark.system, pytest.mark.native]


@pytest.fixture(scope="module")
def build_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    require_native_layer()
    return tmp_path_factory.mktemp("c_nodes")


def consecutive(values: list[str], at_least: int) -> bool:
    """At least ``at_least`` values, each one more than the one before (nothing lost)."""
    numbers = [int(v) for v in values]
    return len(numbers) >= at_least and numbers == list(range(numbers[0], numbers[-1] + 1))


def maps_the_shim(pid: int) -> bool:
    library = str(native.library_path())
    return any(m.path == library for m in psutil.Process(pid).memory_maps())


def test_a_c_talker_on_the_shim_reaches_an_rclpy_listener(faultplane: Coordinator,
                                                          build_dir: Path,
                                                          tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
    talker = faultplane.spawn([c_node("talker", build_dir), "c_talker", "/chatter", "0", "20",
                               "1"], native=True)
    wait_until(lambda: len(received(out)) >= 20, 30, "20 messages of the C talker")
    assert consecutive(received(out), 20), received(out)
    assert maps_the_shim(talker.pid)


def test_an_rclpy_talker_on_the_shim_reaches_a_c_listener(faultplane: Coordinator,
                                                         build_dir: Path,
                                                         tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    listener = faultplane.spawn([c_node("listener", build_dir), "c_listener", "/chatter",
                                 str(out)], native=True)
    talker = faultplane.spawn([PYTHON, node_script("talker.py"), "--wait-subscribers", "1"],
                              native=True)
    wait_until(lambda: len(received(out)) >= 20, 30, "20 messages of the rclpy talker")
    assert consecutive(received(out), 20), received(out)
    assert maps_the_shim(listener.pid) and maps_the_shim(talker.pid)


def test_c_to_c_through_the_shim_with_a_declared_graph(faultplane: Coordinator,
                                                      build_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    launch(faultplane, [
        NodeProcess([c_node("listener", build_dir), "c_listener", "/chatter", str(out)],
                    nodes=["/c_listener"], native=True),
        NodeProcess([c_node("talker", build_dir), "c_talker", "/chatter", "0", "20", "1"],
                    nodes=["/c_talker"], native=True),
    ])
    wait_until(lambda: len(received(out)) >= 20, 30, "20 messages from C to C")
    assert consecutive(received(out), 20), received(out)


@pytest.mark.parametrize(("delegate", "says"), [
    ("rmw_nowhere", "cannot load the rmw delegate librmw_nowhere.so"),
    ("../evil", "is not an rmw implementation's name"),
    ("rmw_faultplane", "names rmw_faultplane itself"),
])
def test_a_delegate_that_cannot_be_used_is_one_clear_error_at_init(
        faultplane: Coordinator, build_dir: Path, delegate: str, says: str) -> None:
    for argv in ([c_node("talker", build_dir), "c_talker", "/chatter", "1", "10"],
                 [PYTHON, "-c", "import rclpy; rclpy.init()"]):
        child = faultplane.spawn(argv, native=True,
                                 env={native.ENV_DELEGATE: delegate})
        code = child.wait(30)
        log = child.log_tail(50)
        assert code is not None and code > 0, f"exit {code}: {log}"  # an error, not a signal
        assert log.count("rmw_faultplane: ") == 1, log
        assert says in log, log


def heard_past(path: Path, last: int, timeout: float = 30.0) -> list[int]:
    """The sequence numbers a listener recorded up to ``last``, once it heard one past it."""
    wait_until(lambda: any(int(h) > last for h in received(path)), timeout,
               f"a message past {last} in {path.name} (have {len(received(path))})")
    return [int(h) for h in received(path) if int(h) <= last]


@pytest.mark.parametrize("publisher", ["c", "rclpy"])
def test_a_native_drop_takes_the_sequence_numbers_the_python_one_does(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str) -> None:
    count, seed = 200, 7
    expected = [seq for seq in range(1, count + 1)
                if not SeededChoice(0.5, seed, "/chatter").chooses_published("/talker#0", seq)]
    out = tmp_path / "heard.txt"
    talker = ([c_node("talker", build_dir), "talker", "/chatter", "0", "5", "1"]
              if publisher == "c" else
              [PYTHON, node_script("talker.py"), "--rate", "200", "--wait-subscribers", "1"])
    # The talker publishes once the listener, started inside the block, is matched.
    child = faultplane.spawn(talker, native=True)
    wait_for_publisher(faultplane, "/talker", "/chatter")
    with drop_messages("/chatter", 0.5, seed=seed) as fault:
        assert fault.placement == "publisher"
        faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
        heard = heard_past(out, count)
        counters = fault.read_counters()
        (agent,) = [a for a in faultplane.agents() if "/talker" in a.nodes]
        installed = {f["fault_id"] for f in agent.faults}
    assert heard == expected
    assert counters.seen > count and counters.dropped >= count - len(expected)
    assert agent.pid == child.pid and fault.fault_id in installed
    assert agent.faults == []  # removed at exit
    faulted = {pid for pid, c in fault.counters.per_process.items() if c["seen"]}
    assert faulted == {child.pid}, fault.counters.per_process


def test_concurrent_publishes_on_one_native_publisher_are_each_numbered_once(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # The shim numbers publishes without the registry's lock: threads publishing on one
    # publisher at once must still give each number exactly once, so a seeded drop takes
    # exactly the numbers the Python agent's choice takes.
    threads, count, seed = 4, 5000, 11
    total = threads * count
    choice = SeededChoice(0.5, seed, "/chatter")
    expected = sum(choice.chooses_published("/talker#0", seq) for seq in range(1, total + 1))
    go, done = tmp_path / "go", tmp_path / "done"
    faultplane.spawn([c_node("threaded_talker", build_dir), "talker", "/chatter",
                      str(threads), str(count), str(go), str(done)], native=True)
    wait_for_publisher(faultplane, "/talker", "/chatter")
    with drop_messages("/chatter", 0.5, seed=seed) as fault:
        go.touch()
        wait_until(done.exists, 60, f"the threaded talker's {total} publishes ({done.name})")
        counters = fault.read_counters()
    assert (counters.seen, counters.dropped) == (total, expected)


@pytest.fixture
def shim_on_fake_relay(faultplane: Coordinator, build_dir: Path,
                       tmp_path: Path) -> Iterator[tuple[FakeRelay, Path, Any]]:
    """A C talker (and a C listener, off the control path) whose relay is the test."""
    relay = FakeRelay(tmp_path / "relay.sock")
    out = tmp_path / "heard.txt"
    faultplane.spawn([c_node("listener", build_dir), "listener", "/chatter", str(out)],
                     native=True, agent=False)
    with shim_on(relay, [c_node("talker", build_dir), "talker", "/chatter", "0", "5", "1"],
                 faultplane.env(native=True, agent=False)) as talker:
        yield relay, out, talker


MALFORMED = [
    ("install r1 f1 drop /chatter 2.0 1 0 *", "err rate must be a number in [0, 1]"),
    ("install r2 f1 drop /chatter nan 1 0 *", "err rate must be a number in [0, 1]"),
    ("install r3 f1 drop /chatter 0.5x 1 0 *", "err rate must be a number in [0, 1]"),
    ("install r4 f1 drop chatter 0.5 1 0 *", "err bad topic name"),
    ("install r5 f1 drop /chat;ter 0.5 1 0 *", "err bad topic name"),
    ("install r6 f1 corrupt /chatter 0.5 1 0 *", "err rmw_faultplane has no fault kind"),
    ("install r7 f1 drop /chatter 0.5 1x 0 *", "err seed and salt must be integers"),
    ("install r8 f1 drop /chatter 0.5 1 99999999999999999999 *",
     "err seed and salt must be integers"),
    ("install r9 f$ drop /chatter 0.5 1 0 *", "err bad fault id"),
    ("install r10 f1 drop /chatter 0.5 1 0 /a,,/b", "err bad node list"),
    ("install r11 f1 drop /chatter 0.5 1 0 /a,", "err bad node list"),
    ("install r12 f1 drop /chatter 0.5 1 0", "err install drop takes 8 arguments"),
    ("install r13 f1 drop /chatter 0.5 1 0 * extra", "err install drop takes 8 arguments"),
    ("install r23 f2 delay /chatter 10 30 *", "err ms and jitter_ms must be numbers in "
     "[0, 60000], jitter_ms at most 2 * ms"),
    ("install r24 f2 delay /chatter -1 0 *", "err ms and jitter_ms must be numbers in "
     "[0, 60000], jitter_ms at most 2 * ms"),
    ("install r25 f2 delay /chatter 60001 0 *", "err ms and jitter_ms must be numbers in "
     "[0, 60000], jitter_ms at most 2 * ms"),
    ("install r26 f2 delay /chatter 10 0", "err install delay takes 7 arguments"),
    ("install r14 " + "f" * 64 + " drop /chatter 0.5 1 0 *", "err bad fault id"),
    ("install r15 f1 drop /" + "t" * 300 + " 0.5 1 0 *", "err bad topic name"),
    ("remove r16", "err unknown command remove (2 words)"),
    ("bogus r17", "err unknown command bogus (2 words)"),
]

# corrupt_fields (fields.c): the edits' grammar, then the type of the process's publisher
# (asked once it publishes).
MALFORMED_FIELDS = [
    ("install r27 f3 fields /chatter 1 * data=nan",
     "err field data (type id 16): the edit does not fit its type"),
    ("install r28 f3 fields /chatter 1 * nodata=nan",
     "err field path nodata: std_msgs__msg/String has no field nodata"),
    ("install r29 f3 fields /chatter 1 * data.x=nan", "err field path data.x: data is not "
     "a message"),
    ("install r30 f3 fields /chatter 1 * data=s:zz", "err bad field edits"),
    ("install r31 f3 fields /chatter 1 * data=s:7a,data=s:7a", "err bad field edits"),
    ("install r32 f3 fields /chatter x * data=nan", "err seed must be an integer"),
    ("install r33 f3 fields /chatter 1 *", "err install fields takes 7 arguments"),
    ("install r34 f3 fields /chatter 1 * Data=nan", "err bad field edits"),
    ("install r35 f3 fields /chatter 1 * data=noise:-1:0", "err bad field edits"),
    ("install r36 f3 fields /chatter 1 * data=s:00", "err bad field edits"),
    ("install r37 f3 fields /chatter 1 * data=", "err bad field edits"),
    ("install r38 f3 fields /chatter 1 * data=s:7a,", "err bad field edits"),
    ("install r39 f3 fields /chatter 1 * a..b=nan", "err bad field edits"),
    ("install r40 f3 fields /chatter 1 * data=i:1x", "err bad field edits"),
    ("install r41 f3 fields /chatter 1 * data=b:2", "err bad field edits"),
    ("install r42 f3 fields /chatter 1 * data=f:inf", "err bad field edits"),
    ("install r43 f3 fields /chatter 1 * " + ",".join(f"f{i}=nan" for i in range(17)),
     "err bad field edits"),
    ("install r44 f3 fields /chatter 1 * " + "a" * 300 + "=nan", "err bad field edits"),
]


def test_the_shim_refuses_malformed_control_lines_and_installs_nothing(
        shim_on_fake_relay: tuple[FakeRelay, Path, Any]) -> None:
    relay, out, talker = shim_on_fake_relay
    for line, answer in MALFORMED:
        assert relay.ask(line) == answer, line
    # Unanswerable (no request id, oversized, binary, too many words): refused, said once.
    relay.send(b"install\n" + b"x" * 5000 + b"\n\xff\x00\xfe garbage\n" + b"a " * 40 + b"\n")
    rng = random.Random(18)
    for _ in range(300):  # random lines: nothing of them may install a fault
        relay.send(bytes(rng.randrange(1, 256) for _ in range(rng.randrange(0, 200)))
                   .replace(b"\n", b" ") + b"\n")
    for n in range(300):  # random edit lists: none may install
        edits = bytes(rng.randrange(33, 127) for _ in range(rng.randrange(0, 120))).decode()
        assert relay.ask(f"install q{n} f9 fields /chatter 1 * {edits}").startswith("err"), \
            edits
    assert relay.ask("counters r18") == "ok "
    wait_until(lambda: len(received(out)) >= 20, 30, "the talker to publish unfaulted")
    for line, answer in MALFORMED_FIELDS:
        assert relay.ask(line) == answer, line
    assert relay.ask("counters r47") == "ok "
    # Field edits C -> C: the String's data replaced, counted as mutated.
    assert relay.ask(f"install r45 f4 fields /chatter 5 * data=s:{b'wrong'.hex()}") \
        == "ok"
    wait_until(lambda: "wrong" in received(out), 10, "an edited message at the C listener")
    assert int(relay.ask("remove r46 f4").split(" ", 1)[1].split(":")[7]) > 0  # mutated
    # A well-formed one is installed, counted, and removed with its final counters.
    assert relay.ask("install r19 f1 drop /chatter 1.0 3 0 *") == "ok"
    wait_until(lambda: relay.ask("counters r20").split(":")[1] > "0", 10, "counted publishes")
    seen, dropped = map(int, relay.ask("remove r21 f1").split(" ", 1)[1].split(":")[1:3])
    assert seen == dropped > 0
    assert relay.ask("counters r22") == "ok "
    assert talker.poll() is None


def test_a_full_fault_table_and_partitions_answer_counters_the_relay_reads(
        shim_on_fake_relay: tuple[FakeRelay, Path, Any]) -> None:
    from faultplane_agent.relay import shim_counters

    relay, out, talker = shim_on_fake_relay
    drops = [f"{n:040x}" for n in range(48)]  # 40-character ids: past one line
    for n, fault_id in enumerate(drops):
        assert relay.ask(f"install d{n} {fault_id} drop /chatter 0.0 3 0 *") == "ok"
    for side in ("a", "b"):
        assert relay.ask(f"install p{side} part{side} partition both /{side} /x") == "ok"
    wait_until(lambda: len(received(out)) >= 5, 30, "the talker to publish through them")
    # More counters than a control line holds: the words that fit, each of the one form
    # (fp_append_counters: faults and partitions alike), never a dangling separator.
    answer = relay.ask("counters c1")
    assert answer.startswith("ok ") and not answer.endswith(" "), answer[-40:]
    read = shim_counters(answer[3:].split(" "), {"parta", "partb"})
    assert 20 <= len(read) < len(drops) and set(read) <= set(drops), sorted(read)
    assert all(c["seen"] > 0 for c in read.values())
    # Those the line left out, one by one (what the relay's counters() asks next).
    for fault_id in [*sorted(set(drops) - set(read)), "parta"]:
        answer = relay.ask(f"counters c3 {fault_id}")
        (word,) = answer[3:].split(" ")
        (counted,) = shim_counters([word], {"parta", "partb"}).values()
        assert word.startswith(f"{fault_id}:") and (fault_id == "parta" or counted["seen"] > 0)
    assert relay.ask("counters c4 nosuchfault").strip() == "ok"  # no word: no such fault
    for n, fault_id in enumerate(drops):
        assert relay.ask(f"remove r{n} {fault_id}").startswith(f"ok {fault_id}:")
    answer = relay.ask("counters c2")
    assert shim_counters(answer[3:].split(" "), {"parta", "partb"}) == {
        f"part{side}": {"seen": 0, "cut": 0, "delayed": 0, "overflowed": 0, "duplicated": 0,
                        "reordered": 0, "mutated": 0} for side in ("a", "b")}
    assert relay.ask("remove r1 parta") == "ok parta:0:0:0:0:0:0:0"
    assert talker.poll() is None


def test_the_shim_reverts_its_faults_when_the_relay_goes(
        shim_on_fake_relay: tuple[FakeRelay, Path, Any]) -> None:
    relay, out, talker = shim_on_fake_relay
    assert relay.ask("install r1 f1 drop /chatter 1.0 3 0 *") == "ok"
    wait_until(lambda: relay.ask("counters r2").split(":")[1] > "0", 10, "counted publishes")
    dropped_from = len(received(out))
    relay.close()  # the relay's end: the shim's fail-safe
    wait_until(lambda: len(received(out)) > dropped_from + 10, 10,
               "messages through after the relay's end")
    talker.kill()
    _, err = talker.communicate(timeout=10)
    assert err.decode().count("the relay is gone: removed 1 fault(s) (fail-safe)") == 1, err


def test_the_shim_reverts_its_faults_when_the_relay_hangs_past_its_lease(
        shim_on_fake_relay: tuple[FakeRelay, Path, Any]) -> None:
    relay, out, talker = shim_on_fake_relay
    assert relay.ask("install r1 f1 drop /chatter 1.0 3 0 *") == "ok"
    wait_until(lambda: relay.ask("counters r2").split(":")[1] > "0", 10, "counted publishes")
    dropped_from = len(received(out))
    relay.pinging.clear()  # silent from now on, the connection open: a hung relay
    assert relay.next_line(timeout=10) == "cleared lease"
    wait_until(lambda: len(received(out)) > dropped_from + 10, 10,
               "messages through after the lease ran out")
    talker.kill()
    _, err = talker.communicate(timeout=10)
    assert err.decode().count("the relay is silent past its lease: removed 1 fault(s)") == 1


# A coordinator in its own process (so the test can SIGKILL it), with a drop open on
# the native talker's topic; it hands the native processes' environment to the test and
# says when the drop has held 50 messages back.
COORDINATOR_PROCESS = textwrap.dedent("""
    import json, pathlib, sys, threading, time
    from faultplane import Coordinator, drop_messages
    run = pathlib.Path(sys.argv[1])
    coord = Coordinator(run_dir=run, in_process_agent=False).start()
    (run / "native_env.json").write_text(json.dumps(coord.env(native=True)))
    coord.wait_for(["/talker"], timeout=60)
    fault = drop_messages("/chatter", 1.0).__enter__()
    while fault.read_counters().dropped < 50:
        time.sleep(0.02)
    (run / "dropping").write_text("1")
    threading.Event().wait()
""")


@pytest.mark.parametrize("publisher", ["c", "rclpy"])
def test_a_coordinator_sigkill_reverts_the_native_processes_faults(
        build_dir: Path, tmp_path: Path, publisher: str) -> None:
    run_dir, logs, out = tmp_path / "run", tmp_path / "logs", tmp_path / "heard.txt"
    logs.mkdir()
    script = tmp_path / "coordinator_process.py"
    script.write_text(COORDINATOR_PROCESS)
    with detached_processes(logs) as detached:
        coordinator = detached.popen([PYTHON, str(script), str(run_dir)], "coordinator")
        env_file = run_dir / "native_env.json"
        wait_until(env_file.exists, 60, "the coordinator process to start its relay")
        env = json.loads(env_file.read_text())
        listener_env = {k: v for k, v in env.items() if k != native.ENV_SOCKET}
        detached.popen([c_node("listener", build_dir), "listener", "/chatter", str(out)],
                       "listener", listener_env)  # on the shim, outside the run's control
        argv = ([c_node("talker", build_dir), "talker", "/chatter", "0", "5", "1"]
                if publisher == "c" else  # an rclpy node on the shim, without an agent
                [PYTHON, node_script("talker.py"), "--rate", "200", "--wait-subscribers", "1"])
        talker = detached.popen(argv, "talker", env)
        wait_until((run_dir / "dropping").exists, 60, "the drop to hold 50 messages back")
        before = [int(h) for h in received(out)]
        killed_ns = time.time_ns()
        coordinator.send_signal(signal.SIGKILL)
        coordinator.wait(10)

        def after_kill() -> list[tuple[int, int]]:
            lines = [line.split() for line in out.read_text().splitlines()]
            return [(int(seq), int(ns)) for seq, ns in lines if int(ns) > killed_ns]

        first_seq, first_ns = wait_until(after_kill, 10,
                                         "messages through after the coordinator's SIGKILL")[0]
        print(f"native talker restored {(first_ns - killed_ns) / 1e6:.0f} ms after the "
              f"coordinator's SIGKILL")
        assert first_seq - max(before, default=0) > 50, "the drop did not hold before the kill"
        assert talker.poll() is None
    log = (logs / "talker.log").read_text()
    assert log.count("removed 1 fault(s) (fail-safe)") == 1, log


def test_faultplane_run_native_puts_any_executable_under_the_run(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    session_file = str(faultplane.run_dir / "session.json")
    shell = shell_env()
    if native.sanitizing():  # a sanitized shim needs its runtime preloaded (CI's step)
        shell[native.ENV_SANITIZE] = "1"
    refused = subprocess.run([FAULTPLANE, "run", "--native", "--session-file", session_file,
                              "--", c_node("talker", build_dir), "run_talker", "/chatter",
                              "0", "5"], env=shell, capture_output=True, text=True,
                             timeout=60)
    assert refused.returncode == 2 and "no relay for native processes" in refused.stderr
    faultplane.env(native=True)  # starts the relay
    out = tmp_path / "heard.txt"
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
    with (tmp_path / "run.log").open("w") as log:
        proc = subprocess.Popen([FAULTPLANE, "run", "--native", "--session-file", session_file,
                                 "--", c_node("talker", build_dir), "run_talker", "/chatter",
                                 "0", "5"], env=shell, stdout=log, stderr=log)
    try:
        faultplane.wait_for(["/run_talker", "/listener"])
        wait_until(lambda: received(out), 30, "the listener to hear the run talker")
        with drop_messages("/chatter", 1.0) as dropped:
            counts = wait_until(
                lambda: (c := dropped.read_counters().per_process.get(proc.pid)) and
                c["dropped"] >= 20 and c, 30, "the native run talker to drop 20 messages")
            assert counts["dropped"] == counts["seen"], counts
    finally:
        proc.terminate()
        proc.wait(30)


def test_a_kind_the_shim_cannot_apply_fails_the_block_and_installs_nothing(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # A node's ROS clock is rclpy's (skew_clock patches it): a C node's is not the shim's.
    out = tmp_path / "heard.txt"
    faultplane.spawn([c_node("listener", build_dir), "listener", "/chatter", str(out)],
                     native=True)
    wait_until(lambda: any("/listener" in a.nodes for a in faultplane.agents()), 30,
               "the C listener's agent")
    with pytest.raises(FaultInstallError,
                       match="rmw_faultplane cannot apply skew_clock at the node"):
        with skew_clock("/listener", offset_s=5.0):
            pass
    (agent,) = [a for a in faultplane.agents() if "/listener" in a.nodes]
    assert agent.faults == [] and faultplane.active_faults() == []


def test_native_must_be_a_bool(faultplane: Coordinator) -> None:
    for value in (1, "yes", None):
        with pytest.raises(TypeError, match="native must be a bool"):
            faultplane.env(native=value)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="native must be a bool"):
            faultplane.spawn([PYTHON, "-c", "pass"], native=value)  # type: ignore[arg-type]
    assert faultplane.children() == []


@pytest.mark.parametrize("publisher", ["c", "rclpy"])
def test_a_native_delay_holds_with_jitter_in_order_and_loses_nothing(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str) -> None:
    out = tmp_path / "heard.txt"
    talker = ([c_node("talker", build_dir), "talker", "/chatter", "0", "10", "1", "stamp"]
              if publisher == "c" else
              [PYTHON, node_script("talker.py"), "--rate", "100", "--stamp",
               "--wait-subscribers", "1"])
    faultplane.spawn(talker, native=True)
    wait_for_publisher(faultplane, "/talker", "/chatter")
    with delay_messages("/chatter", 200, jitter_ms=100) as fault:
        faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
        wait_until(lambda: len(received(out)) >= 60, 30, "60 delayed messages")
        counters = fault.read_counters()
    lines = [line.split() for line in out.read_text().splitlines()][:60]
    seqs = [int(data.split(":")[0]) for data, _ in lines]
    latencies_ms = [(int(ns) - int(data.split(":")[1])) / 1e6 for data, ns in lines]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "lost or reordered"
    assert min(latencies_ms) >= 150 - 5, latencies_ms  # 200 - 100/2, a clock's slack
    assert counters.delayed >= 60 and counters.seen >= counters.delayed


def test_a_native_delay_left_with_messages_held_lets_none_overtake_them(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # At the exit some 20 messages are still held (200 ms at a 10 ms period); what the
    # talker publishes next, with no fault left, must queue behind them (the idle fast
    # path of the publish, too), or the listener hears it first.
    out = tmp_path / "heard.txt"
    faultplane.spawn([c_node("talker", build_dir), "talker", "/chatter", "0", "10", "1"],
                     native=True)
    wait_for_publisher(faultplane, "/talker", "/chatter")
    faultplane.spawn([c_node("listener", build_dir), "listener", "/chatter", str(out)],
                     native=True)
    wait_until(lambda: len(received(out)) >= 5, 30, "the C listener to hear the talker")
    with delay_messages("/chatter", 200):
        wait_until(lambda: len(received(out)) >= 30, 30, "delayed messages at the listener")
        held_from = len(received(out))
    wait_until(lambda: len(received(out)) >= held_from + 60, 30,
               "60 messages past the exit")
    seqs = [int(h) for h in received(out)]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), \
        f"lost or reordered around the exit: {seqs[held_from - 5:held_from + 30]}"


def test_a_drop_at_the_subscribers_is_the_same_in_c_and_python_subscribers(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    c_out, py_out, shim_py_out = tmp_path / "c.txt", tmp_path / "py.txt", tmp_path / "sp.txt"
    faultplane.spawn([c_node("listener", build_dir), "c_listener", "/chatter", str(c_out)],
                     native=True)
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(py_out)])
    # An rclpy subscriber on the shim, without a Python agent: the shim drops for it.
    faultplane.spawn([PYTHON, node_script("listener.py"), "--name", "shim_listener",
                      "--out", str(shim_py_out)], native=True)
    faultplane.wait_for(["/c_listener", "/listener", "/shim_listener"])
    # A publisher outside faultplane: the drop is placed at every subscriber with an agent.
    faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "100",
                      "--wait-subscribers", "3"], agent=False)
    faultplane.wait_for_graph(["/talker"])
    wait_until(lambda: faultplane.graph.publishers("/chatter"), 30,
               "the outside talker's publisher on the graph")
    outs = (py_out, c_out, shim_py_out)
    with drop_messages("/chatter", 0.5, seed=3) as fault:
        assert fault.placement == "subscriber"
        # Messages published before the installation pass: look well after it.
        first = max((int(h) for out in outs for h in received(out)), default=0) + 20
        last = first + 100
        for out in outs:
            heard_past(out, last)
        counters = fault.read_counters()
    in_c, in_py, in_shim_py = ([h for h in map(int, received(out)) if first <= h <= last]
                               for out in (c_out, py_out, shim_py_out))
    assert in_c == in_py, "the C and the Python subscriber saw different streams"
    assert in_shim_py == in_py, "the rclpy subscriber on the shim saw a different stream"
    assert 20 < len(in_c) < 81, f"{len(in_c)} of 101 survived a drop of 0.5"
    native_counts = [c for pid, c in counters.per_process.items()
                     if pid != faultplane.children()[-1].pid and c["seen"]]
    assert len(native_counts) == 3, counters.per_process  # every subscriber process


@pytest.mark.parametrize("publisher", ["c", "rclpy"])
def test_kill_node_and_pause_node_find_a_native_process_through_its_agent(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, publisher: str) -> None:
    out = tmp_path / "heard.txt"
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
    argv = ([c_node("talker", build_dir), "n_talker", "/chatter", "0", "5", "1", "stamp"]
            if publisher == "c" else
            [PYTHON, node_script("talker.py"), "--name", "n_talker", "--rate", "200",
             "--stamp", "--wait-subscribers", "1"])
    talker = faultplane.spawn(argv, native=True, respawn=True, respawn_delay=0.2)
    wait_for_publisher(faultplane, "/n_talker", "/chatter")
    wait_until(lambda: received(out), 30, "the native talker's messages")
    assert maps_the_shim(talker.pid)
    with pause_node("/n_talker") as paused:
        assert paused.pid == talker.pid and paused.source == "agent"
        assert psutil.Process(talker.pid).status() == psutil.STATUS_STOPPED
        with drop_messages("/chatter", 1.0):  # opened while it is paused: installed after
            pass
        still_paused_at = time.time()  # the exit's SIGCONT comes after this
    assert paused.paused_at is not None
    heard_before_resume = len(received(out))
    wait_until(lambda: len(received(out)) > heard_before_resume + 10, 30,
               "the same talker's messages after the resume")
    stamps_s = [int(data.split(":")[1]) / 1e9 for data in received(out)]
    during = [t for t in stamps_s if paused.paused_at < t < still_paused_at]
    assert during == [], f"{len(during)} message(s) published during the pause"
    first_pid = talker.pid
    with kill_node("/n_talker", expect_respawn=True) as killed:
        assert killed.pid == first_pid and killed.source == "agent"
    # The C talker does not handle SIGTERM. rclpy does: its example exits 0 from spin, or
    # 1 when the signal lands in the 200 Hz timer's publish (the context just shut down).
    assert killed.returncode in ((-signal.SIGTERM,) if publisher == "c" else (0, 1))
    assert killed.respawned
    wait_for_publisher(faultplane, "/n_talker", "/chatter")
    (agent,) = [a for a in faultplane.agents() if "/n_talker" in a.nodes]
    assert agent.pid == killed.respawned_pid != first_pid
    assert maps_the_shim(agent.pid)


# Records each LaserScan as "<header.frame_id> <receive ns> <ranges> <first range>".
SCAN_LISTENER = textwrap.dedent("""
    import sys, time
    import rclpy
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import LaserScan
    rclpy.init()
    node = rclpy.create_node("scan_listener")
    out = open(sys.argv[1], "a", buffering=1)
    node.create_subscription(LaserScan, "/scan", lambda m: out.write(
        f"{m.header.frame_id} {time.time_ns()} {len(m.ranges)} {m.ranges[0]:.4f}\\n"),
        QoSProfile(depth=1000))
    rclpy.spin(node)
""")


def test_a_native_laser_scan_delayed_arrives_whole_and_in_order(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    out, script = tmp_path / "scans.txt", tmp_path / "scan_listener.py"
    script.write_text(SCAN_LISTENER)
    faultplane.spawn([c_node("scan_talker", build_dir), "lidar", "/scan", "10", "1"],
                     native=True)
    wait_for_publisher(faultplane, "/lidar", "/scan")
    with delay_messages("/scan", 100, jitter_ms=40) as fault:
        faultplane.spawn([PYTHON, str(script), str(out)])
        wait_until(lambda: len(received(out)) >= 30, 30, "30 delayed scans")
        assert fault.read_counters().delayed >= 30
    rows = [line.split() for line in out.read_text().splitlines()][:30]
    seqs = [int(r[0]) for r in rows]
    assert seqs == list(range(seqs[0], seqs[0] + 30)), "lost or reordered"
    assert all(r[2] == "360" and float(r[3]) == pytest.approx(0.5 + int(r[0]) / 1000, abs=1e-3)
               for r in rows), rows[:3]


def test_a_relay_that_hung_past_the_lease_gives_the_shim_its_faults_back(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
    talker = faultplane.spawn([c_node("talker", build_dir), "talker", "/chatter", "0", "5",
                               "1"], native=True)
    wait_for_publisher(faultplane, "/talker", "/chatter")
    (relay,) = [c for c in faultplane.children() if c.name == "faultplane-relay"]

    def dropped_by_talker() -> int:
        counters = fault.read_counters().per_process.get(talker.pid)
        return counters["dropped"] if counters else 0

    with drop_messages("/chatter", 1.0) as fault:
        wait_until(lambda: dropped_by_talker() >= 20, 30, "the native talker to drop")
        before = len(received(out))
        os.kill(relay.pid, signal.SIGSTOP)
        try:
            wait_until(lambda: len(received(out)) > before + 10, 10,
                       "messages through once the shim's lease ran out")
        finally:
            os.kill(relay.pid, signal.SIGCONT)
        # Counted afresh by the fault the relay installed again after the shim's clear.
        wait_until(lambda: dropped_by_talker() >= 20, 30,
                   "the native talker to drop again after the relay resumed")
    assert "the relay is silent past its lease" in talker.log_tail(50)


def test_without_a_reachable_relay_a_native_process_runs_unfaulted_and_says_so_once(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
    env = faultplane.env(native=True, agent=False)
    env[native.ENV_SOCKET] = str(tmp_path / "nobody.sock")
    talker = subprocess.Popen([c_node("talker", build_dir), "talker", "/chatter", "0", "5",
                               "1"], env=env, stderr=subprocess.PIPE)
    try:
        wait_until(lambda: len(received(out)) >= 20, 30, "the unfaulted talker's messages")
    finally:
        talker.kill()
        _, err = talker.communicate(timeout=10)
    assert err.decode().count("rmw_faultplane: no relay at") == 1, err
    assert "running unfaulted" in err.decode()


def test_a_delegate_missing_an_rmw_function_is_one_clear_error_at_init(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    fake = tmp_path / "fake.c"
    fake.write_text('const char * rmw_get_implementation_identifier(void) { return "f"; }\n')
    subprocess.run(["cc", "-shared", "-fPIC", "-o", str(tmp_path / "librmw_fake.so"),
                    str(fake)], check=True)
    env = faultplane.env(native=True, agent=False)
    env.update({native.ENV_DELEGATE: "rmw_fake",
                "LD_LIBRARY_PATH": f"{tmp_path}:{env['LD_LIBRARY_PATH']}"})
    done = subprocess.run([c_node("talker", build_dir), "talker", "/chatter", "1", "5"],
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 1, done
    assert done.stderr.count("rmw_faultplane: the rmw delegate librmw_fake.so has no ") == 1
    assert "not an rmw implementation of this ROS version" in done.stderr


CHURNING_PUBLISHERS = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import rclpy
    from std_msgs.msg import String
    go, done = Path(sys.argv[1]), Path(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node("churn")
    first = node.create_publisher(String, "/churn", 10)
    second = node.create_publisher(String, "/churn", 10)
    while not go.exists():
        time.sleep(0.01)
    first.publish(String(data="first"))
    node.destroy_publisher(first)        # with its message still held by the delay
    for i in range(10):
        second.publish(String(data=f"second {i}"))
    done.write_text("published")
    while True:
        time.sleep(1)
""")


def test_a_publisher_destroyed_with_held_messages_leaves_its_sibling_delayed(
        faultplane: Coordinator, tmp_path: Path) -> None:
    # The held count and the publish path's idle word must fall together when a destroyed
    # publisher's held messages are discarded: a word left at zero while a delay is open
    # lets every other publish of the process skip the stages.
    script, go, done = tmp_path / "churn.py", tmp_path / "go", tmp_path / "done"
    script.write_text(CHURNING_PUBLISHERS)
    faultplane.spawn([PYTHON, str(script), str(go), str(done)], native=True)
    wait_for_publisher(faultplane, "/churn", "/churn", count=2)
    with delay_messages("/churn", 3000) as fault:
        assert fault.placement == "publisher", fault.placement
        go.write_text("go")
        wait_until(done.exists, 30, "the churning node's publishes")
        deadline = time.monotonic() + 10
        while (counted := fault.read_counters()).delayed < 11 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert counted.delayed == 11, ("the delay did not hold the destroyed publisher's "
                                       f"message and its sibling's 10: {counted.total}")


def test_a_moved_fault_keeps_what_the_shim_counted_before_the_move(
        faultplane: Coordinator, tmp_path: Path) -> None:
    # test_topic_faults.py's with the talker on the shim: its install of the newer
    # generation goes on from the old one's counters (fp_install_fault).
    require_native_layer()
    check_a_moved_fault_keeps_its_counts(faultplane, tmp_path, native=True)


def test_a_fault_entered_as_the_graph_lists_a_new_native_publisher_sits_at_it(
        faultplane: Coordinator, tmp_path: Path) -> None:
    # test_topic_faults.py's, the node on the shim: its relay announces each publisher.
    require_native_layer()
    check_a_fault_entered_as_the_graph_lists_a_new_publisher(faultplane, tmp_path,
                                                              native=True)


def test_a_native_process_takes_its_commands_on_the_local_socket_through_the_relay(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # The relay holds one connection per native process on the coordinator's local
    # command socket, in that process's name: the barrier's commands go there, as a
    # Python agent's do; a stranger claiming the same agent and pid is refused.
    out = tmp_path / "heard.txt"
    talker = faultplane.spawn([c_node("talker", build_dir), "talker", "/chatter", "0", "5",
                               "1"], native=True)
    wait_for_publisher(faultplane, "/talker", "/chatter")
    local = faultplane.control.local_commands
    assert local is not None, "the coordinator opened no local command socket"
    (agent,) = [a.agent_id for a in faultplane.agents() if a.pid == talker.pid]
    wait_until(lambda: agent in local.connected_agents(), 30,
               f"the relay's connection for {agent} on the local command socket")
    stranger = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stranger.connect(str(local.path))
    stranger.sendall(protocol.encode_local_frame(
        {"hello": 1, "sid": faultplane.session_id, "agent": agent, "pid": talker.pid}))
    stranger.settimeout(10.0)
    assert stranger.recv(1) == b"", "a stranger's hello in the native agent's name was kept"
    stranger.close()
    sent = [local.commands_sent(agent)]
    with drop_messages("/chatter", 1.0, seed=3) as fault:
        sent.append(local.commands_sent(agent))  # the install
        faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
        deadline = time.monotonic() + 30
        while (counted := fault.read_counters()).dropped < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert counted.dropped >= 20, f"the shim dropped too little: {counted.total}"
        assert received(out) == [], "a message passed the drop of every message"
        sent.append(local.commands_sent(agent))  # and the counters' reads
    sent.append(local.commands_sent(agent))  # the removal (and the exit's counters)
    assert sent[1] == sent[0] + 1 and sent[2] > sent[1] and sent[3] > sent[2], sent
    heard_past(out, 0)  # and after the block, the talker is heard again
