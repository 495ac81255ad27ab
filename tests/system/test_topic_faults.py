"""drop_messages, delay_messages, corrupt_topic across real multi-process graphs."""

from __future__ import annotations

import json
import math
import signal
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest

from faultplane import (
    Coordinator,
    FaultInstallError,
    FaultLimitError,
    RemoteMutatorError,
    corrupt_topic,
    delay_messages,
    drop_messages,
)
from faultplane_agent import protocol
from tests.detached import detached_processes
from tests.helpers import PYTHON, node_script, received, wait_until
from tests.system.test_reliability import session_env

pytestmark = pytest.mark.system

COUNT = 1500


def binomial_ok(observed: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    return abs(observed - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


class Graph:
    """A talker that publishes COUNT numbered messages once told to, and listeners.

    ``bare_listeners``: as many more listeners in processes without an agent
    (``bare_outs``); the talker waits for all of them too.
    """

    def __init__(self, coord: Coordinator, tmp: Path, *, listeners: int = 2,
                 talker_agent: bool = True, rate: float = 500.0, count: int = COUNT,
                 topic: str = "/chatter", stamp: bool = False, prefix: str = "",
                 name: str = "talker", bare_listeners: int = 0, native: bool = False) -> None:
        self.coord, self.tmp = coord, tmp
        self.start_file = tmp / f"{name}.go"
        self.done_file = tmp / f"{name}.done"
        self.outs = [tmp / f"{name}_listener{i}.txt" for i in range(listeners)]
        self.listener_names = [f"/{name}_listener{i}" for i in range(listeners)]
        self.bare_outs = [tmp / f"{name}_bare_listener{i}.txt" for i in range(bare_listeners)]
        bare_names = [f"/{name}_bare_listener{i}" for i in range(bare_listeners)]
        for out, node in zip(self.outs, self.listener_names, strict=True):
            coord.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--topic",
                         topic, "--name", node[1:]])
        for out, node in zip(self.bare_outs, bare_names, strict=True):
            coord.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--topic",
                         topic, "--name", node[1:]], agent=False)
        subscribers = listeners + bare_listeners
        argv = [PYTHON, node_script("talker.py"), "--rate", str(rate), "--count", str(count),
                "--topic", topic, "--name", name, "--start-file", str(self.start_file),
                "--done-file", str(self.done_file), "--wait-subscribers", str(subscribers)]
        if stamp:
            argv.append("--stamp")
        if prefix:
            argv += ["--prefix", prefix]
        # native: the talker on rmw_faultplane, its agent the relay (no Python agent)
        self.talker = coord.spawn(argv, agent=talker_agent, native=native)
        coord.wait_for(self.listener_names + ([f"/{name}"] if talker_agent else []), 60)
        coord.wait_for_graph(([] if talker_agent else [f"/{name}"]) + bare_names, 60)
        self.count = count
        # Every listener must be matched with the talker before the run starts.
        wait_until(lambda: len(coord.graph.subscriptions(topic)) >= subscribers
                   and coord.graph.publishers(topic), 30, "discovery of the chatter graph")

    def run(self, timeout: float = 60.0) -> None:
        """Let the talker publish its messages and wait until it is done."""
        self.start_file.touch()
        wait_until(self.done_file.exists, timeout, "the talker to publish all messages")

    def settle(self, expected: int | None = None, timeout: float = 30.0) -> list[list[str]]:
        """Wait until every listener has ``expected`` messages (or its count is stable)."""
        if expected is not None:
            for out in self.outs:
                wait_until(lambda out=out: len(received(out)) >= expected, timeout,
                           f"{expected} messages in {out.name} (have {len(received(out))})")
        else:
            last: list[int] = []

            def stable() -> bool:
                nonlocal last
                now = [len(received(o)) for o in self.outs]
                same = now == last
                last = now
                return same
            wait_until(stable, timeout, "listener counts to settle", interval=0.5)
        return [received(o) for o in self.outs]


def test_seeded_drop_is_graph_wide_identical_and_reproducible(faultplane: Coordinator,
                                                              tmp_path: Path) -> None:
    graph = Graph(faultplane, tmp_path)
    with drop_messages("/chatter", 0.5, seed=42) as handle:
        assert handle.placement == "publisher"
        graph.run()
        counters = handle.read_counters()
        assert counters.seen == COUNT
    first, second = graph.settle()
    assert first == second, "two subscribers in two processes saw different streams"
    assert binomial_ok(COUNT - len(first), COUNT, 0.5), f"{len(first)} of {COUNT} survived"
    assert handle.counters.dropped == COUNT - len(first)
    dropped_first_run = set(range(1, COUNT + 1)) - {int(d) for d in first}

    # Rerun: a restarted publisher process, the same seed, the same sequence.
    faultplane.launcher.stop_all()
    rerun_files = tmp_path / "rerun_files"
    rerun_files.mkdir()
    with Coordinator(run_dir=tmp_path / "rerun") as rerun:
        graph2 = Graph(rerun, rerun_files, listeners=1)
        with drop_messages("/chatter", 0.5, seed=42, coordinator=rerun):
            graph2.run()
        (again,) = graph2.settle()
    assert set(range(1, COUNT + 1)) - {int(d) for d in again} == dropped_first_run


def test_handle_counters_never_ask_the_agents_read_counters_does(
        faultplane: Coordinator, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``handle.counters`` is the last values received; the network read is explicit."""
    control = faultplane.control
    real_command = control.command
    reads: list[set[str]] = []

    def counting(kind: str, body: dict[str, Any], expected: set[str], timeout: float,
                 **kwargs: Any) -> Any:
        if kind == protocol.CMD_COUNTERS:
            reads.append(set(expected))
        return real_command(kind, body, expected, timeout, **kwargs)

    monkeypatch.setattr(control, "command", counting)
    graph = Graph(faultplane, tmp_path)
    with drop_messages("/chatter", 1.0, seed=1) as handle:
        graph.run()
        for _ in range(3):
            assert handle.counters.seen == 0  # nothing read yet: zeros, and no request
        assert reads == [], "the counters property asked the agents"
        live = handle.read_counters()
        assert live.seen == COUNT and len(reads) == 1
        assert reads[0] == control.agent_ids()
        assert handle.counters is live, "the property is not the last values received"
        assert len(reads) == 1
    assert handle.counters.dropped == COUNT  # the exit's final counters, not asked for
    assert handle.read_counters() is handle.counters and len(reads) == 1


def test_nested_drops_compose_multiplicatively(faultplane: Coordinator, tmp_path: Path) -> None:
    graph = Graph(faultplane, tmp_path, listeners=1)
    with drop_messages("/chatter", 0.5, seed=1), drop_messages("/chatter", 0.5, seed=1):
        graph.run()
    (got,) = graph.settle()
    assert binomial_ok(len(got), COUNT, 0.25), f"{len(got)} of {COUNT} survived"


def test_delay_with_jitter_is_late_ordered_and_loses_nothing(
        faultplane: Coordinator, tmp_path: Path, record_property: pytest.RecordProperty) -> None:
    graph = Graph(faultplane, tmp_path, listeners=1, count=400, rate=200, stamp=True)
    with delay_messages("/chatter", 200, jitter_ms=100) as handle:
        graph.run()
        # Exit while messages are still held: they are released, in order, not lost.
    assert handle.counters.delayed == 400
    wait_until(lambda: len(received(graph.outs[0])) >= 400, 30, "all delayed messages")
    lines = graph.outs[0].read_text().splitlines()
    seqs = [int(line.split(" ")[0].split(":")[0]) for line in lines]
    assert seqs == list(range(1, 401)), "delayed messages lost or reordered"
    latencies = [(int(line.split(" ")[1]) - int(line.split(" ")[0].split(":")[1])) / 1e6
                 for line in lines]
    # Messages released early by the block's exit are the only ones allowed below 150 ms.
    held_to_term = latencies[:300]
    assert min(held_to_term) >= 150.0, f"a message arrived after {min(held_to_term):.1f} ms"
    histogram = _histogram(held_to_term, width_ms=25)
    record_property("delay_latency_histogram_ms", json.dumps(histogram))
    print("latency histogram (ms bucket: count):", histogram)


def test_no_message_overtakes_the_ones_a_subscriber_side_delay_releases_at_its_exit(
        faultplane: Coordinator, tmp_path: Path) -> None:
    # The talker has no agent: the delays sit at the listeners. Each exit drains what they
    # hold through their executors while newer messages keep coming; none may go first.
    count = 1200
    graph = Graph(faultplane, tmp_path, listeners=2, count=count, rate=400,
                  talker_agent=False)
    graph.start_file.touch()
    for cycle in range(3):
        floor = 150 + 350 * cycle
        wait_until(lambda floor=floor: all(len(received(o)) >= floor for o in graph.outs),
                   30, f"{floor} messages at each listener before delay {cycle + 1}")
        with delay_messages("/chatter", 60, jitter_ms=40):
            held_from = max(len(received(o)) for o in graph.outs)
            wait_until(lambda held_from=held_from: all(
                len(received(o)) >= held_from + 40 for o in graph.outs), 30,
                f"40 delayed messages at each listener in delay {cycle + 1}")
    wait_until(graph.done_file.exists, 60, "the talker to publish all messages")
    for out in graph.outs:
        wait_until(lambda out=out: len(received(out)) >= count, 30,
                   f"all {count} messages in {out.name}")
        heard = [int(line.split(":")[0]) for line in received(out)]
        assert heard == list(range(1, count + 1)), (
            f"{out.name}: lost or out of order at "
            f"{next(i for i, n in enumerate(heard, 1) if n != i)}")


def _histogram(values: list[float], width_ms: float) -> dict[str, int]:
    buckets: dict[str, int] = {}
    for v in values:
        low = int(v // width_ms * width_ms)
        key = f"{low}-{low + int(width_ms)}"
        buckets[key] = buckets.get(key, 0) + 1
    return dict(sorted(buckets.items(), key=lambda kv: int(kv[0].split("-")[0])))


def test_corrupt_with_a_lambda_reaches_every_subscriber(faultplane: Coordinator,
                                                        tmp_path: Path) -> None:
    graph = Graph(faultplane, tmp_path, count=200, rate=200)
    suffix = "-corrupted"
    with corrupt_topic("/chatter", lambda m: type(m)(data=m.data + suffix)) as handle:
        graph.run()
        graph.settle(expected=200)
    assert handle.counters.mutated == 200
    for got in graph.settle():
        assert got == [f"{n}{suffix}" for n in range(1, 201)]


def test_a_raising_mutator_fails_the_test_with_the_remote_traceback(
        faultplane: Coordinator, tmp_path: Path) -> None:
    graph = Graph(faultplane, tmp_path, listeners=1, count=50, rate=100)

    def explode(msg):  # type: ignore[no-untyped-def]
        raise ZeroDivisionError("mutator blew up on " + msg.data)

    with pytest.raises(RemoteMutatorError) as info, corrupt_topic("/chatter", explode,
                                                                  on_error="raise_in_node"):
        graph.start_file.touch()
        wait_until(lambda: not graph.talker.is_running(), 30,
                   "the talker to die of its mutator's exception")
    assert "ZeroDivisionError: mutator blew up on 1" in str(info.value)
    assert "in explode" in info.value.remote_traceback
    assert info.value.pid == graph.talker.runs[0].pid


def test_publisher_without_agent_is_faulted_exactly_once(faultplane: Coordinator,
                                                         tmp_path: Path) -> None:
    bare = Graph(faultplane, tmp_path, talker_agent=False, name="bare", prefix="b")
    # A second publisher on the topic, with an agent: it must pass through unfaulted
    # at its own side, and be faulted once, at the subscribers.
    equipped = faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "500",
                                 "--count", str(COUNT), "--name", "equipped", "--prefix", "e",
                                 "--start-file", str(bare.start_file),
                                 "--done-file", str(tmp_path / "equipped.done"),
                                 "--wait-subscribers", "2"])
    faultplane.wait_for(["/equipped"], 60)
    wait_until(lambda: len(faultplane.graph.publishers("/chatter")) >= 2, 30,
               "both publishers on the graph")
    with drop_messages("/chatter", 0.5, seed=9) as handle:
        assert handle.placement == "subscriber"
        bare.run()
        wait_until((tmp_path / "equipped.done").exists, 60, "the equipped talker to finish")
        first, second = bare.settle()
    # Two publishers interleave differently at each subscriber: compare the sets.
    assert set(first) == set(second), (
        f"the subscribers disagree: only first {sorted(set(first) - set(second))[:10]}, "
        f"only second {sorted(set(second) - set(first))[:10]}")
    for prefix in ("b", "e"):
        survived = sum(1 for d in first if d.startswith(prefix + ":"))
        # Faulted twice would leave about a quarter; not at all, everything.
        assert binomial_ok(survived, COUNT, 0.5), f"{prefix}: {survived} of {COUNT} survived"
    assert equipped.is_running()


def test_late_joiner_gets_the_active_fault_before_its_first_publish(
        faultplane: Coordinator, tmp_path: Path) -> None:
    out = tmp_path / "late.txt"
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--name", "lis"])
    faultplane.wait_for(["/lis"], 60)
    done = tmp_path / "late.done"
    with drop_messages("/chatter", 1.0):
        late = faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "200",
                                 "--count", "100", "--name", "late", "--done-file", str(done)])
        wait_until(done.exists, 60, "the late talker to publish")
        installed = faultplane.installed_faults()
        assert any(ids for ids in installed.values())
    assert received(out) == [], "messages published during the block got through"
    assert late.is_running()


def test_bad_input_raises_and_installs_nothing(faultplane: Coordinator, tmp_path: Path) -> None:
    graph = Graph(faultplane, tmp_path, listeners=1, count=100, rate=200)
    cases = [
        (lambda: drop_messages("/chatter", 1.5), ValueError, "within"),
        (lambda: drop_messages("/chatter", -0.1), ValueError, "within"),
        (lambda: drop_messages("/chatter", float("nan")), ValueError, "finite"),
        (lambda: drop_messages("/chatter", float("inf")), ValueError, "finite"),
        (lambda: drop_messages("/chatter", "0.5"), TypeError, "number"),  # type: ignore[arg-type]
        (lambda: drop_messages("/chatter", True), TypeError, "number"),
        (lambda: drop_messages("/chatter", 0.5, seed=1.5), TypeError, "seed"),  # type: ignore[arg-type]
        (lambda: drop_messages("chatter", 0.5), ValueError, "relative"),
        (lambda: drop_messages("/chat//ter", 0.5), ValueError, "//"),
        (lambda: drop_messages("/chatter", 0.5, nodes="/x"), TypeError, "nodes"),
        (lambda: drop_messages("/chatter", 0.5, nodes=["x"]), ValueError, "relative"),
        (lambda: delay_messages("/chatter", -1), ValueError, "ms must be >= 0"),
        (lambda: delay_messages("/chatter", 10, -5), ValueError, "jitter_ms"),
        (lambda: delay_messages("/chatter", 60_001), ValueError, "maximum"),
        (lambda: delay_messages("/chatter", float("nan")), ValueError, "finite"),
        (lambda: delay_messages("/chatter", 100, 201), ValueError, "at most 2 \\* ms"),
        (lambda: delay_messages("/chatter", 0, 1), ValueError, "would go below 0"),
        (lambda: delay_messages("/chatter", 10, max_drain_ms=-1), ValueError, "max_drain_ms"),
        (lambda: delay_messages("/chatter", 10, max_drain_ms=5001), ValueError,
         "max_drain_ms"),
        (lambda: corrupt_topic("/chatter", _mark_mutator, on_error="ignore"), ValueError,
         "on_error"),
        (lambda: corrupt_topic("/chatter", 42), TypeError, "callable"),  # type: ignore[arg-type]
        (lambda: corrupt_topic("/chatter", _unpicklable_mutator()), TypeError, "picklable"),
    ]
    for make, error, text in cases:
        with pytest.raises(error, match=text), make():
            pytest.fail("the block body must not run")
    # Limits: the 9th drop on one topic is refused, the 8 others stay until their exit.
    with pytest.raises(FaultLimitError, match="at most 8"):
        with _nested(8, lambda: drop_messages("/chatter", 0.0)):
            with drop_messages("/chatter", 0.0):
                pytest.fail("the 9th block must not run")
    with pytest.raises(ValueError, match="nested delays add"):
        with delay_messages("/chatter", 40_000), delay_messages("/chatter", 30_000):
            pytest.fail("the body must not run")
    # A drain that could outlast the exit barrier is refused at entry (a run of its own,
    # whose graph knows /parameter_events only).
    with Coordinator(ack_timeout=5.0, in_process_agent=False) as short:
        with pytest.raises(ValueError, match="does not fit the exit barrier"):
            with delay_messages("/parameter_events", 10, max_drain_ms=4_500,
                                coordinator=short):
                pytest.fail("the body must not run")
        assert short.active_faults() == []
    assert all(ids == [] for ids in faultplane.installed_faults().values())
    graph.run()
    (got,) = graph.settle(expected=100)
    assert got == [str(n) for n in range(1, 101)], "the stream is not intact"


def test_agent_refusal_rolls_back_everywhere(faultplane: Coordinator, tmp_path: Path) -> None:
    # A mutator that needs a module only the test process has: the node processes cannot
    # unpickle it and refuse; the install in the test process's own agent is undone.
    module_dir = tmp_path / "only_here"
    module_dir.mkdir()
    (module_dir / "only_here_mod.py").write_text("class Marker:\n    pass\n")
    sys.path.insert(0, str(module_dir))
    try:
        import only_here_mod  # type: ignore[import-not-found]

        marker = only_here_mod.Marker()
        graph = Graph(faultplane, tmp_path, listeners=1, count=10, rate=100)
        with pytest.raises(FaultInstallError, match="refused"):
            with corrupt_topic("/chatter", lambda m: (marker, m)[1]):
                pytest.fail("the body must not run")
        assert all(ids == [] for ids in faultplane.installed_faults().values())
        graph.run()
        (got,) = graph.settle(expected=10)
        assert got == [str(n) for n in range(1, 11)]
    finally:
        sys.path.remove(str(module_dir))


def test_coordinator_sigkill_restores_the_stream(tmp_path: Path) -> None:
    """Fail-safe: a SIGKILLed coordinator leaves no fault behind in the agents."""
    run_dir = tmp_path / "run"
    script = tmp_path / "coordinator_proc.py"
    script.write_text(textwrap.dedent(f"""
        import pathlib, sys, threading
        from faultplane import Coordinator, drop_messages
        run = pathlib.Path({str(run_dir)!r})
        coord = Coordinator(run_dir=run, in_process_agent=False).start()
        (run / "ready").write_text("1")
        coord.wait_for(["/fs_talker", "/fs_listener"], timeout=60)
        block = drop_messages("/chatter", 1.0)
        block.__enter__()
        (run / "installed").write_text("1")
        threading.Event().wait()
    """))
    out = tmp_path / "fs.txt"
    # Ended and reaped however the test ends, their Fast DDS files removed after (no
    # coordinator's teardown does it: it was SIGKILLed).
    with detached_processes(tmp_path) as detached:
        coordinator = detached.popen([PYTHON, str(script)], "coordinator")
        wait_until((run_dir / "ready").exists, 60, "the coordinator process to start")
        env = session_env(run_dir)
        detached.popen([PYTHON, node_script("listener.py"), "--out", str(out), "--name",
                        "fs_listener"], "fs_listener", env)
        detached.popen([PYTHON, node_script("talker.py"), "--rate", "100", "--name",
                        "fs_talker"], "fs_talker", env)
        wait_until((run_dir / "installed").exists, 60, "the drop to be installed")
        before = len(received(out))
        coordinator.send_signal(signal.SIGKILL)
        coordinator.wait(10)
        # The talker's agent sees the coordinator's token vanish and removes the drop.
        wait_until(lambda: len(received(out)) >= before + 20, 10,
                   "the stream to come back after the coordinator's SIGKILL")


def _mark_mutator(msg):  # type: ignore[no-untyped-def]
    return msg


def _unpicklable_mutator():  # type: ignore[no-untyped-def]
    import threading

    lock = threading.Lock()
    return lambda m: (lock, m)[1]


class _nested:
    """Enter ``n`` blocks made by ``make`` (exited in reverse order)."""

    def __init__(self, n: int, make) -> None:  # type: ignore[no-untyped-def]
        self._blocks = [make() for _ in range(n)]

    def __enter__(self) -> None:
        for block in self._blocks:
            block.__enter__()

    def __exit__(self, *exc) -> None:  # type: ignore[no-untyped-def]
        for block in reversed(self._blocks):
            block.__exit__(None, None, None)


def running_graph(coord: Coordinator, tmp: Path, *, native: bool = False) -> Graph:
    """An equipped talker publishing (endlessly, 100 Hz) to one listener."""
    graph = Graph(coord, tmp, listeners=1, count=100000, rate=100, native=native)
    graph.start_file.touch()
    return graph


def spawn_intruder(coord: Coordinator) -> None:
    """A talker without an agent on /chatter (prefix ``x``, stamped)."""
    coord.spawn([PYTHON, node_script("talker.py"), "--rate", "100", "--name", "intruder",
                 "--prefix", "x", "--stamp"], agent=False)


def test_placement_moves_when_a_publisher_without_agent_appears(
        faultplane: Coordinator, tmp_path: Path) -> None:
    graph = running_graph(faultplane, tmp_path)
    with drop_messages("/chatter", 1.0) as handle:
        assert handle.placement == "publisher"
        spawn_intruder(faultplane)
        # fault_moved comes after the subscribers acknowledged the move (placement, before).
        moved = wait_until(
            lambda: next((e for e in handle.events if e.get("event") == "fault_moved"), None),
            30, "the fault to move to the subscribers once a bare publisher appeared")
        assert handle.placement == "subscriber"
        moved_ns = int(float(moved["time"]) * 1e9)
        # From then on the intruder's messages are dropped at the (agent-equipped) listener;
        # one published before the move may still be on its way (the move counts from it).
        wait_until(lambda: handle.read_counters().dropped >= 50, 30, "50 drops at the subscribers")
        after_move = [d for d in received(graph.outs[0])
                      if d.startswith("x:") and int(d.split(":")[2]) > moved_ns]
        assert after_move == [], "intruder messages published after the move got through"
    assert any(e.get("event") == "fault_moved" and e.get("placement") == "subscriber"
               for e in handle.events)


def test_a_moved_fault_keeps_what_it_counted_before_the_move(
        faultplane: Coordinator, tmp_path: Path) -> None:
    check_a_moved_fault_keeps_its_counts(faultplane, tmp_path, native=False)


def check_a_moved_fault_keeps_its_counts(faultplane: Coordinator, tmp_path: Path, *,
                                          native: bool) -> None:
    """A move re-installs the fault (a newer generation) in every process: each one's
    counters go on from what it counted at the old place (the Python agent's table and
    the shim's alike, ``native``: the talker on the shim), so the handle's totals cover
    the whole block."""
    graph = running_graph(faultplane, tmp_path, native=native)
    pid = graph.talker.pid
    wait_until(lambda: any(a.pid == pid and any(p["topic"] == "/chatter" for p in a.publishers)
                           for a in faultplane.agents()), 30,
               "the talker's agent to announce its /chatter publisher")
    with drop_messages("/chatter", 1.0) as handle:
        assert handle.placement == "publisher"
        before = wait_until(lambda: (c := handle.read_counters()).dropped >= 50 and c, 30,
                            "50 drops at the talker")
        spawn_intruder(faultplane)
        wait_until(lambda: any(e.get("event") == "fault_moved" for e in handle.events), 30,
                   "the fault to move to the subscribers once a bare publisher appeared")
        assert handle.placement == "subscriber"
        after = wait_until(
            lambda: (c := handle.read_counters()).dropped > c.per_process[pid]["dropped"] and c,
            30, "drops at the listener after the move")
    final = handle.counters
    at_talker = before.per_process[pid]["dropped"]
    for counters in (after, final):
        assert counters.per_process[pid]["dropped"] >= at_talker, counters.per_process
        assert counters.per_process[pid]["seen"] >= before.per_process[pid]["seen"]
        assert counters.dropped >= before.dropped
    # The listener's drops after the move add to the talker's from before it.
    assert final.dropped == sum(row["dropped"] for row in final.per_process.values())


def test_a_publisher_without_agent_that_appears_between_blocks_is_faulted_at_the_next(
        faultplane: Coordinator, tmp_path: Path) -> None:
    # The placement asks the graph who the topic's publishers are only when their count
    # is not what it saw before (fault_set.py, covered_by_count): the first block reads
    # them, the second must still notice the bare publisher that came between.
    running_graph(faultplane, tmp_path)
    with drop_messages("/chatter", 1.0) as first:
        assert first.placement == "publisher"
    spawn_intruder(faultplane)
    wait_until(lambda: len(faultplane.graph.publishers("/chatter")) >= 2, 30,
               "the bare publisher on the graph")
    with drop_messages("/chatter", 1.0) as second:
        assert second.placement == "subscriber"
        wait_until(lambda: second.read_counters().dropped >= 20, 30,
                   "20 drops at the subscriber")


GROWING_PUBLISHERS = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import rclpy
    from std_msgs.msg import String
    directory, count = Path(sys.argv[1]), int(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node("grower")
    kept = []
    for i in range(count):
        while not (directory / f"go{i}").exists():
            time.sleep(0.005)
        kept.append(node.create_publisher(String, f"/grow{i}", 10))
    while True:
        time.sleep(1)
""")


def test_a_fault_entered_as_the_graph_lists_a_new_publisher_sits_at_the_publisher(
        faultplane: Coordinator, tmp_path: Path) -> None:
    check_a_fault_entered_as_the_graph_lists_a_new_publisher(faultplane, tmp_path,
                                                              native=False)


def check_a_fault_entered_as_the_graph_lists_a_new_publisher(
        faultplane: Coordinator, tmp_path: Path, *, native: bool) -> None:
    """The attacker's timing: each block is entered the moment the coordinator's graph
    lists a node's new publisher, before its agent (``native``: the relay) may have
    announced it. The install waits for that announcement
    (``FaultSet._placement_once_announced``) rather than placing the fault at the
    subscribers (here: none, so nothing would be faulted)."""
    count = 6
    script = tmp_path / "grower.py"
    script.write_text(GROWING_PUBLISHERS)
    faultplane.spawn([PYTHON, str(script), str(tmp_path), str(count)], native=native)
    faultplane.wait_for(["/grower"])
    for i in range(count):
        (tmp_path / f"go{i}").touch()
        wait_until(lambda i=i: faultplane.graph.publisher_count(f"/grow{i}") >= 1, 30,
                   f"the graph to list /grower's publisher on /grow{i}")
        with drop_messages(f"/grow{i}", 1.0) as fault:
            assert fault.placement == "publisher", (i, fault.placement)
