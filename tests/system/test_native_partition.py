"""partition() with real processes: C and Python nodes on rmw_faultplane on both sides."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from faultplane import (
    Coordinator,
    FaultInstallError,
    drop_messages,
    kill_node,
    partition,
)
from faultplane_agent.seeded import SeededChoice
from tests.fake_relay import FakeRelay, shim_on
from tests.helpers import PYTHON, node_script, received, wait_until
from tests.native import c_node, require_native_layer

pytestmark = [pytest.mark.system, pytest.mark.native]

# A message taken just before the entry's barrier returned may be written by its listener
# a little later (a loaded machine preempts it between its take and its clock read).
WRITE_SLACK_S = 0.1


@pytest.fixture(scope="module")
def build_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    require_native_layer()
    return tmp_path_factory.mktemp("c_nodes")


def arrivals(path: Path) -> list[tuple[str, float]]:
    """(data, arrival time in s) of every message a listener (C or Python) recorded."""
    if not path.exists():
        return []
    rows = [line.split(" ") for line in path.read_text().splitlines() if line.strip()]
    return [(row[0], int(row[1]) / 1e9) for row in rows if len(row) == 2]


def source(data: str) -> str:
    """The talker of a message: the C talker's data is its number, the Python one's
    ``b:<number>``."""
    return "/tb" if data.startswith("b:") else "/ta"


def heard_from(path: Path, talker: str, after: float, before: float = float("inf")) -> int:
    return sum(1 for data, at in arrivals(path) if source(data) == talker and after < at < before)


SIDE_A = ["/ta", "/la", "/pa"]
SIDE_B = ["/tb", "/lb", "/pb"]


def is_cut(direction: str, talker: str, listener: str) -> bool:
    a_to_b = direction in ("both", "a_to_b") and talker in SIDE_A and listener in SIDE_B
    b_to_a = direction in ("both", "b_to_a") and talker in SIDE_B and listener in SIDE_A
    return a_to_b or b_to_a


@pytest.mark.parametrize("direction", ["both", "a_to_b", "b_to_a"])
def test_a_partition_cuts_the_edges_between_its_sides_and_no_other(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, direction: str) -> None:
    # Side a: a C talker, a C listener, a Python listener on the shim; side b: a Python
    # talker on the Python agent (a sender needs no shim), a C listener, a Python listener
    # on the shim; /x (on neither side) is a plain Python listener. One topic for all.
    outs = {name: tmp_path / f"{name[1:]}.txt" for name in ("/la", "/pa", "/lb", "/pb", "/x")}
    for name in ("/la", "/lb"):
        faultplane.spawn([c_node("listener", build_dir), name[1:], "/chatter",
                          str(outs[name])], native=True)
    for name in ("/pa", "/pb"):
        faultplane.spawn([PYTHON, node_script("listener.py"), "--name", name[1:],
                          "--out", str(outs[name])], native=True)
    faultplane.spawn([PYTHON, node_script("listener.py"), "--name", "x", "--out",
                      str(outs["/x"])])
    faultplane.spawn([c_node("talker", build_dir), "ta", "/chatter", "0", "20"], native=True)
    faultplane.spawn([PYTHON, node_script("talker.py"), "--name", "tb", "--prefix", "b",
                      "--rate", "50"])
    talkers = ("/ta", "/tb")
    for listener, out in outs.items():
        for talker in talkers:
            wait_until(lambda out=out, talker=talker: heard_from(out, talker, 0) >= 5, 60,
                       f"{listener} hearing {talker} before the partition")

    with partition(SIDE_A, SIDE_B, direction=direction) as cut:
        entered = cut.entered_at
        assert entered is not None
        for listener, out in outs.items():
            for talker in talkers:
                if not is_cut(direction, talker, listener):
                    wait_until(lambda out=out, talker=talker:
                               heard_from(out, talker, entered) >= 20, 60,
                               f"{listener} hearing 20 of {talker} inside the partition")
        counters = cut.read_counters()
        edges = [e for e in cut.edges() if e[0] == "/chatter"]
        closing = time.time()  # in force until here (the exit removes it before left_at)
    left = cut.left_at
    assert left is not None
    for listener, out in outs.items():
        for talker in talkers:
            wait_until(lambda out=out, talker=talker: heard_from(out, talker, left) >= 5, 60,
                       f"{listener} hearing {talker} again after the partition")

    cut_pairs = {(t, s) for t in talkers for s in outs if is_cut(direction, t, s)}
    for listener, out in outs.items():
        for talker in talkers:
            inside = heard_from(out, talker, entered + WRITE_SLACK_S, closing)
            if (talker, listener) in cut_pairs:
                assert inside == 0, f"{listener} heard {inside} of {talker} across the cut"
    assert sorted(edges) == sorted(("/chatter", t, s) for t, s in cut_pairs)
    assert counters.cut > 0 and counters.seen >= counters.cut
    final = cut.counters
    assert final.cut >= counters.cut
    cutting = {pid for pid, row in final.per_process.items() if row["cut"] > 0}
    receivers = {a.pid for a in faultplane.agents()
                 if set(a.nodes) & {s for _, s in cut_pairs}}
    assert cutting == receivers, (final.per_process, receivers)


def test_a_node_respawned_on_a_side_during_the_partition_is_cut(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    same_side, other_side = tmp_path / "la.txt", tmp_path / "lb.txt"
    faultplane.spawn([c_node("listener", build_dir), "la", "/chatter", str(same_side)],
                     native=True)
    receiver = faultplane.spawn([c_node("listener", build_dir), "lb", "/chatter",
                                 str(other_side)], native=True)
    faultplane.spawn([c_node("talker", build_dir), "ta", "/chatter", "0", "20"], native=True,
                     respawn=True, respawn_delay=0.2)
    wait_until(lambda: len(arrivals(other_side)) >= 5, 60, "/lb hearing /ta before the cut")

    with partition(["/ta", "/la"], ["/lb"], direction="a_to_b") as cut:
        entered = cut.entered_at
        assert entered is not None
        with kill_node("/ta", signal=signal.SIGKILL, expect_respawn=True) as killed:
            pass
        respawned_at = killed.exited_at
        assert respawned_at is not None
        # The new process numbers from 1 again: its messages are those after the exit.
        wait_until(lambda: sum(1 for _, at in arrivals(same_side) if at > respawned_at) >= 20,
                   60, "/la hearing 20 of the respawned /ta")
        # /lb may match the new /ta later than /la did: the cut is shown to act (not
        # vacuous) once /lb's shim has cut some of it.
        wait_until(lambda: cut.read_counters().cut > 0, 60,
                   "/lb's shim cutting messages of the respawned /ta")
        closing = time.time()
    left = cut.left_at
    assert left is not None
    wait_until(lambda: sum(1 for _, at in arrivals(other_side) if at > left) >= 5, 60,
               "/lb hearing /ta again after the partition")
    crossed = [d for d, at in arrivals(other_side) if entered + WRITE_SLACK_S < at < closing]
    assert crossed == [], (f"/lb heard the (respawned) /ta inside the partition: {crossed}; "
                           f"its log: {receiver.log_tail(20)}")


def number(data: str) -> int:
    return int(data.split(":")[-1])


def test_a_partition_composes_with_drop_messages(faultplane: Coordinator, build_dir: Path,
                                                tmp_path: Path) -> None:
    count, seed = 300, 11
    outs = {name: tmp_path / f"{name[1:]}.txt" for name in ("/la", "/lb", "/x")}
    # Both talkers wait for the three listeners; the last one joins inside the blocks, so
    # every message is published under both faults (the drop sits at the publishers).
    # They go on past ``count`` (an exited talker's counters could not be read).
    faultplane.spawn([c_node("talker", build_dir), "ta", "/chatter", "0", "5", "3"],
                     native=True)
    faultplane.spawn([PYTHON, node_script("talker.py"), "--name", "tb", "--prefix", "b",
                      "--rate", "200", "--wait-subscribers", "3"])
    for name in ("/la", "/lb"):
        faultplane.spawn([c_node("listener", build_dir), name[1:], "/chatter",
                          str(outs[name])], native=True)
    faultplane.wait_for(["/ta", "/tb", "/la", "/lb"])
    wait_until(lambda: sum(1 for a in faultplane.agents() for p in a.publishers
                           if p["topic"] == "/chatter") == 2, 30, "both talkers' publishers")
    choice = SeededChoice(0.5, seed, "/chatter")
    kept_a = [str(n) for n in range(1, count + 1) if not choice.chooses_published("/ta#0", n)]
    kept_b = [f"b:{n}" for n in range(1, count + 1)
              if not choice.chooses_published("/tb#0", n)]

    def first(name: str, talker: str) -> list[str]:
        """What ``name`` heard of ``talker``'s first ``count`` messages."""
        return [d for d in received(outs[name]) if source(d) == talker and number(d) <= count]

    def past(name: str, talker: str) -> bool:
        return any(source(d) == talker and number(d) > count for d in received(outs[name]))

    with partition(["/ta", "/la"], ["/lb", "/tb"], direction="a_to_b") as cut, \
            drop_messages("/chatter", 0.5, seed=seed) as drop:
        assert drop.placement == "publisher"
        faultplane.spawn([PYTHON, node_script("listener.py"), "--name", "x", "--out",
                          str(outs["/x"])])
        for name in outs:
            for talker in ("/ta", "/tb") if name != "/lb" else ("/tb",):
                wait_until(lambda name=name, talker=talker: past(name, talker), 60,
                           f"{name} hearing {talker} past its message {count}")
        cut_counters, drop_counters = cut.read_counters(), drop.read_counters()
        closing = time.time()
    for name in ("/la", "/x"):
        assert first(name, "/ta") == kept_a, name
        assert first(name, "/tb") == kept_b, name
    assert first("/lb", "/tb") == kept_b
    # /ta's survivors of the drop are cut (it published nothing before the blocks).
    assert not any(source(d) == "/ta" for d, at in arrivals(outs["/lb"]) if at < closing)
    assert cut_counters.cut >= len(kept_a)
    assert drop_counters.dropped >= 2 * count - len(kept_a) - len(kept_b)


def test_a_receiving_node_on_the_python_agent_fails_the_entry_and_nothing_stays(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "pb.txt"
    plain = faultplane.spawn([PYTHON, node_script("listener.py"), "--name", "pb", "--out",
                              str(out)])
    faultplane.spawn([c_node("talker", build_dir), "ta", "/chatter", "0", "20"], native=True)
    wait_until(lambda: len(received(out)) >= 5, 60, "/pb hearing /ta")
    block = partition("/ta", "/pb")
    with pytest.raises(FaultInstallError) as refused, block:
        pytest.fail("the partition entered")
    message = str(refused.value)
    assert f"/pb (pid {plain.pid})" in message and "native=True" in message, message
    assert faultplane.active_faults() == []
    assert all(not a.faults for a in faultplane.agents())
    before = len(received(out))
    wait_until(lambda: len(received(out)) >= before + 10, 30, "/pb still hearing /ta")
    # A sending node needs no shim; a node on neither side is left alone: these enter.
    with partition("/pb", "/ta", direction="a_to_b") as one_way:
        assert one_way.nodes == ["/ta"]


@pytest.fixture
def listener_on_fake_relay(faultplane: Coordinator, build_dir: Path,
                           tmp_path: Path) -> Iterator[tuple[FakeRelay, Path, Any]]:
    """A C listener /lb whose relay is the test, and a C talker /ta off the control path."""
    relay = FakeRelay(tmp_path / "relay.sock")
    out = tmp_path / "heard.txt"
    with shim_on(relay, [c_node("listener", build_dir), "lb", "/chatter", str(out)],
                 faultplane.env(native=True, agent=False)) as listener:
        faultplane.spawn([c_node("talker", build_dir), "ta", "/chatter", "0", "10"],
                         native=True, agent=False)
        wait_until(lambda: len(received(out)) >= 5, 60, "/lb hearing /ta")
        yield relay, out, listener


MALFORMED_PARTITIONS = [
    ("install r1 p1 partition sideways /ta /lb", "err direction must be both, a_to_b or "
     "b_to_a"),
    ("install r2 p1 partition both * /lb", "err bad node list"),
    ("install r3 p1 partition both /ta ta", "err bad node list"),
    ("install r4 p1 partition both /ta,,/x /lb", "err bad node list"),
    ("install r5 p1 partition both /ta", "err install partition takes 6 arguments"),
    ("install r6 p1 partition both /ta /lb /x", "err install partition takes 6 arguments"),
    ("install r7 p$ partition both /ta /lb", "err bad fault id"),
    ("install r8 p1 partition both /ta " + ",".join(["/" + "n" * 200] * 6),
     "err bad node list"),
]


def test_the_shim_cuts_a_partition_it_is_handed_and_refuses_malformed_ones(
        listener_on_fake_relay: tuple[FakeRelay, Path, Any]) -> None:
    relay, out, listener = listener_on_fake_relay
    for line, answer in MALFORMED_PARTITIONS:
        assert relay.ask(line) == answer, line
    # The relay's unanswered lines (no request id): malformed ones are refused, said.
    relay.send(b"peer 0 /ta\npeer x /ta\npeer 12 ta\npeer 12\nhost 256 1\nhost 1\n"
               b"peer 99999999999 /ta\nhost -1 2\n")
    assert relay.ask("counters r9") == "ok "
    assert relay.ask("install r10 p1 partition a_to_b /ta /lb") == "ok"
    installed = time.time()
    wait_until(lambda: int(relay.ask("counters r11").split(":")[2]) >= 10, 30,
               "10 messages cut")
    closing = time.time()
    seen, cut = map(int, relay.ask("remove r12 p1").split(" ", 1)[1].split(":")[1:3])
    removed = time.time()
    assert seen >= cut >= 10
    assert [d for d, at in arrivals(out) if installed + WRITE_SLACK_S < at < closing] == []
    wait_until(lambda: any(at > removed for _, at in arrivals(out)), 30,
               "/lb hearing /ta after the removal")
    # The fail-safe: the relay goes, the partition with it (said once on stderr).
    assert relay.ask("install r13 p2 partition both /lb /ta") == "ok"
    wait_until(lambda: int(relay.ask("counters r14").split(":")[2]) >= 1, 30, "a message cut")
    relay.close()
    gone = time.time()
    wait_until(lambda: any(at > gone for _, at in arrivals(out)), 30,
               "/lb hearing /ta after the relay went")
    listener.kill()
    _, err = listener.communicate(timeout=10)
    said = err.decode()
    assert said.count("the relay is gone: removed 1 fault(s) (fail-safe)") == 1, said
    assert said.count("refused a peer line") == 5 and said.count("refused a host line") == 3, said
