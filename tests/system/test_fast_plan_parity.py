"""The C plan of the common stages against the Python one, with real processes.

In each test one publisher's agent runs its plans in C (``faultplane_agent._fastpath``)
and another's in Python (``FAULTPLANE_FASTPATH=0``), under the same faults: both must
give exactly the choices their seeds give (the Python path's, ``faultplane_agent.seeded``)
and count them exactly, single- and multi-threaded, at subscribers with and without an
agent. (tests/test_fast_plan.py compares the two plans in-process, message by message.)
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from faultplane import (
    Coordinator,
    drop_messages,
    duplicate_messages,
    limit_bandwidth,
    limit_rate,
    reorder_messages,
)
from faultplane_agent import fast_plan
from faultplane_agent.seeded import BurstChoice, SeededChoice
from tests.helpers import PYTHON, node_script, received, reordered, wait_until

pytestmark = [pytest.mark.system,
              pytest.mark.skipif(fast_plan.PATH != "c",
                                 reason=f"no C path here: {fast_plan.DESCRIPTION}")]

# The environment of each path's publisher process.
PATHS = {"c": {}, "python": {fast_plan.ENV_FASTPATH: "0"}}
COUNT = 2000


def _fastpath_of(coord: Coordinator, node: str) -> str:
    found = [a.fastpath for a in coord.agents() if node in a.nodes]
    assert len(found) == 1, f"one agent hosts {node}: {found}"
    return found[0]


def test_both_paths_drop_limit_and_duplicate_as_the_seeds_choose(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """Burst loss, a rate limit and duplicates on two single-threaded talkers, one per path."""
    topic = "/parity"
    outs = {"agent": tmp_path / "listener.txt", "bare": tmp_path / "bare.txt"}
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(outs["agent"]),
                      "--topic", topic, "--name", "parity_listener"])
    faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(outs["bare"]),
                      "--topic", topic, "--name", "parity_bare_listener"], agent=False)
    starts, dones = {}, {}
    for path, env in PATHS.items():
        starts[path], dones[path] = tmp_path / f"{path}.go", tmp_path / f"{path}.done"
        faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "500", "--count",
                          str(COUNT), "--topic", topic, "--name", f"{path}_talker",
                          "--prefix", path, "--start-file", str(starts[path]),
                          "--done-file", str(dones[path]), "--wait-subscribers", "2"], env=env)
    faultplane.wait_for(["/parity_listener", "/c_talker", "/python_talker"], 60)
    faultplane.wait_for_graph(["/parity_bare_listener"], 60)
    wait_until(lambda: len(faultplane.graph.subscriptions(topic)) >= 2
               and len(faultplane.graph.publishers(topic)) >= 2, 30, "discovery of /parity")
    wait_until(lambda: all(_fastpath_of(faultplane, f"/{p}_talker") for p in PATHS), 30,
               "both talkers' agents to report their path")
    assert {p: _fastpath_of(faultplane, f"/{p}_talker") for p in PATHS} == \
        {"c": "c", "python": "python"}
    with drop_messages(topic, 0.3, seed=21, burst=3.0) as drop, \
            limit_rate(topic, 300) as rate, \
            duplicate_messages(topic, 0.2, seed=22) as duplicate:
        for start in starts.values():
            start.touch()
        for done in dones.values():
            wait_until(done.exists, 60, f"{done.name}: the talker to publish {COUNT}")
        expected_total = duplicate.read_counters().seen + duplicate.read_counters().duplicated
        for out in outs.values():
            wait_until(lambda out=out: len(received(out)) >= expected_total, 30,
                       f"{expected_total} messages in {out.name}")
    drops = BurstChoice(0.3, 3.0, 21, topic)
    copies = SeededChoice(0.2, 22, topic, stream="duplicate")
    kept = {path: {n for n in range(1, COUNT + 1)
                   if not drops.chooses_published(f"/{path}_talker#0", n)} for path in PATHS}
    for out in outs.values():
        got = Counter(received(out))
        for path in PATHS:
            identity = f"/{path}_talker#0"
            mine = {int(d.split(":")[1]): n for d, n in got.items() if d.startswith(f"{path}:")}
            # What the rate limit passed depends on time; every one of those is a message
            # the seed keeps, delivered twice exactly when the seed duplicates it.
            assert set(mine) <= kept[path], f"{path}: a message the seed drops arrived"
            wrong = {n: times for n, times in mine.items()
                     if times != (2 if copies.chooses_published(identity, n) else 1)}
            assert not wrong, f"{path}: duplicated otherwise than the seed chooses: {wrong}"
            assert len(mine) < len(kept[path]), f"{path}: the rate limit dropped nothing"
    kept_total = sum(map(len, kept.values()))
    assert drop.counters.seen == 2 * COUNT
    assert drop.counters.dropped == 2 * COUNT - kept_total
    assert rate.counters.seen == kept_total
    assert duplicate.counters.seen == rate.counters.seen - rate.counters.dropped
    for out in outs.values():
        assert len(received(out)) == duplicate.counters.seen + duplicate.counters.duplicated


def _multithreaded_talker(coord: Coordinator, tmp_path: Path, topic: str, name: str,
                          path: str) -> tuple[Path, Path, Path, Path]:
    """A listener and a talker ``name`` publishing from 5 threads on ``path``, discovered
    and waiting for its start file; (the listener's output, start, stop, done files)."""
    out, go, stop, done = (tmp_path / n for n in ("mt.txt", "mt.go", "mt.stop", "mt.done"))
    coord.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--topic", topic,
                 "--name", f"{name}_listener"])
    coord.spawn([PYTHON, node_script("mt_talker.py"), "--topic", topic, "--name", name,
                 "--threads", "3", "--timers", "2", "--rate", "200", "--start-file",
                 str(go), "--stop-file", str(stop), "--done-file", str(done),
                 "--wait-subscribers", "1"], env=PATHS[path])
    coord.wait_for([f"/{name}_listener", f"/{name}"], 60)
    wait_until(lambda: coord.graph.subscriptions(topic) and coord.graph.publishers(topic),
               30, f"discovery of {topic}")
    wait_until(lambda: _fastpath_of(coord, f"/{name}"), 30, "the talker's path")
    assert _fastpath_of(coord, f"/{name}") == path
    return out, go, stop, done


def _publish_from_threads(out: Path, go: Path, stop: Path, done: Path, at_least: int) -> int:
    """Start the multi-threaded talker, stop it once ``out`` has ``at_least`` messages;
    how many it published (without an error)."""
    go.touch()
    wait_until(lambda: len(received(out)) >= at_least, 60, f"{at_least} messages in {out}")
    stop.touch()
    report = json.loads(wait_until(lambda: done.exists() and done.read_text(), 30,
                                   "the multi-threaded talker's report"))
    assert report["errors"] == [], report
    return sum(report["published"].values())


@pytest.mark.parametrize("path", sorted(PATHS))
def test_a_multithreaded_publisher_gets_its_seeds_choices_on_each_path(
        faultplane: Coordinator, tmp_path: Path, path: str) -> None:
    """Burst loss then duplicates on a publisher shared by 5 threads."""
    topic, name = f"/mt_{path}", f"mt_{path}_talker"
    out, go, stop, done = _multithreaded_talker(faultplane, tmp_path, topic, name, path)
    with drop_messages(topic, 0.3, seed=11, burst=3.0) as drop, \
            duplicate_messages(topic, 0.1, seed=12) as duplicate:
        published = _publish_from_threads(out, go, stop, done, 2000)
    identity = f"/{name}#0"
    drops = BurstChoice(0.3, 3.0, 11, topic)
    copies = SeededChoice(0.1, 12, topic, stream="duplicate")
    kept = [n for n in range(1, published + 1) if not drops.chooses_published(identity, n)]
    doubled = {n for n in kept if copies.chooses_published(identity, n)}
    assert drop.counters.seen == published
    assert drop.counters.dropped == published - len(kept)
    assert duplicate.counters.seen == len(kept)
    assert duplicate.counters.duplicated == len(doubled)
    expected = len(kept) + len(doubled)
    wait_until(lambda: len(received(out)) >= expected, 30,
               f"{expected} messages on {topic} (have {len(received(out))}; published "
               f"{published}, kept {len(kept)}, counters {drop.counters}, {duplicate.counters})")
    got = Counter(received(out))
    assert sum(got.values()) == expected and max(got.values()) <= 2


def _two_talkers(coord: Coordinator, tmp_path: Path, topic: str, count: int,
                 rate: float) -> tuple[Path, dict[str, Path], dict[str, Path]]:
    """A listener and one talker per path on ``topic``, discovered, each waiting for its
    start file; (the listener's output, start files, done files)."""
    out = tmp_path / "listener.txt"
    name = topic.strip("/")
    coord.spawn([PYTHON, node_script("listener.py"), "--out", str(out), "--topic", topic,
                 "--name", f"{name}_listener"])
    starts, dones = {}, {}
    for path, env in PATHS.items():
        starts[path], dones[path] = tmp_path / f"{path}.go", tmp_path / f"{path}.done"
        coord.spawn([PYTHON, node_script("talker.py"), "--rate", str(rate), "--count",
                     str(count), "--topic", topic, "--name", f"{name}_{path}_talker",
                     "--prefix", path, "--start-file", str(starts[path]),
                     "--done-file", str(dones[path]), "--wait-subscribers", "1"], env=env)
    coord.wait_for([f"/{name}_listener", *(f"/{name}_{p}_talker" for p in PATHS)], 60)
    wait_until(lambda: coord.graph.subscriptions(topic)
               and len(coord.graph.publishers(topic)) >= 2, 30, f"discovery of {topic}")
    wait_until(lambda: all(_fastpath_of(coord, f"/{name}_{p}_talker") for p in PATHS), 30,
               "both talkers' agents to report their path")
    assert {p: _fastpath_of(coord, f"/{name}_{p}_talker") for p in PATHS} == \
        {"c": "c", "python": "python"}
    return out, starts, dones


def _numbers(lines: list[str], path: str) -> list[int]:
    return [int(d.split(":")[1]) for d in lines if d.startswith(f"{path}:")]


def test_both_paths_reorder_as_the_seed_chooses(faultplane: Coordinator,
                                                tmp_path: Path) -> None:
    """Held messages (in C on one path) arrive right after the ``hold`` next ones, and the
    exit drains the rest: every message once, in the seed's order."""
    topic, count, hold = "/reorder_parity", 1500, 2
    out, starts, dones = _two_talkers(faultplane, tmp_path, topic, count, 500)
    with reorder_messages(topic, 0.15, seed=31, hold=hold) as reorder:
        for start in starts.values():
            start.touch()
        for done in dones.values():
            wait_until(done.exists, 60, f"{done.name}: the talker to publish {count}")
    wait_until(lambda: len(received(out)) >= 2 * count, 30,
               f"{2 * count} messages in {out.name} (have {len(received(out))}, counters "
               f"{reorder.counters})")
    choice = SeededChoice(0.15, 31, topic, stream="reorder")
    chosen = 0
    for path in PATHS:
        identity = f"/reorder_parity_{path}_talker#0"
        expected = reordered(lambda n, i=identity: choice.chooses_published(i, n),
                             range(1, count + 1), hold)
        got = _numbers(received(out), path)
        differs = next((i for i, (a, b) in enumerate(zip(got, expected, strict=False))
                        if a != b), min(len(got), len(expected)))
        assert got == expected, (f"{path}: not the seed's order from position {differs}: "
                                 f"{got[differs:differs + 5]} for {expected[differs:differs + 5]}")
        chosen += sum(choice.chooses_published(identity, n) for n in range(1, count + 1))
    assert reorder.counters.seen == 2 * count and reorder.counters.reordered == chosen


def test_both_paths_limit_bandwidth_in_order_and_count_every_message(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """A link of an eighth of a talker's byte rate: some messages go at once, some wait
    on the link (the FIFO), the rest overflow; what arrives is every message not
    overflowed, in order, and the exit drains the FIFO."""
    topic, count = "/bandwidth_parity", 800
    out, starts, dones = _two_talkers(faultplane, tmp_path, topic, count, 400)
    # A message "c:123" is 4 + 4 + 5 + 1 = 14 bytes: 400 Hz is 5.6 kB/s per talker, and
    # a loaded machine's talker that reaches only a fifth of it still overflows 700 B/s.
    with limit_bandwidth(topic, 700, queue=16) as limit:
        for start in starts.values():
            start.touch()
        for done in dones.values():
            wait_until(done.exists, 60, f"{done.name}: the talker to publish {count}")
    counters = limit.counters
    expected = counters.seen - counters.overflowed
    wait_until(lambda: len(received(out)) >= expected, 30,
               f"{expected} messages in {out.name} (have {len(received(out))}, {counters})")
    assert counters.seen == 2 * count
    assert counters.delayed > 0 and counters.overflowed > 0, counters
    assert len(received(out)) == expected
    for path in PATHS:
        got = _numbers(received(out), path)
        assert got == sorted(set(got)), f"{path}: out of order or twice"
        assert 0 < len(got) < count, f"{path}: {len(got)} of {count} arrived"


@pytest.mark.parametrize("path", sorted(PATHS))
def test_a_multithreaded_publisher_reorders_every_message_once(
        faultplane: Coordinator, tmp_path: Path, path: str) -> None:
    """A reorder on a publisher shared by 5 threads: every message arrives once (the
    held ones included: the exit drains), counted exactly."""
    topic, name = f"/mt_hold_{path}", f"mt_hold_{path}_talker"
    out, go, stop, done = _multithreaded_talker(faultplane, tmp_path, topic, name, path)
    with reorder_messages(topic, 0.2, seed=41, hold=3) as reorder:
        published = _publish_from_threads(out, go, stop, done, 1500)
    identity = f"/{name}#0"
    choice = SeededChoice(0.2, 41, topic, stream="reorder")
    assert reorder.counters.seen == published
    assert reorder.counters.reordered == sum(choice.chooses_published(identity, n)
                                             for n in range(1, published + 1))
    wait_until(lambda: len(received(out)) >= published, 30,
               f"{published} messages on {topic} (have {len(received(out))}, "
               f"{reorder.counters})")
    got = Counter(received(out))
    assert sum(got.values()) == published and max(got.values()) == 1
