"""Burst loss, duplicates and reordering across real multi-process graphs.

Every decision is a pure function of the seed and the sequence number, so with a fixed
seed each test's outcome is the same on every run: the statistical bounds below state
what the model promises (4 standard deviations of the Gilbert chain, whose draws are
correlated), the exact assertions compare with the choices the seed gives.
"""

from __future__ import annotations

import json
import math
from collections import Counter, deque
from pathlib import Path

import pytest

from faultplane import Coordinator, drop_messages, duplicate_messages, reorder_messages
from faultplane_agent.seeded import BurstChoice, SeededChoice
from tests.helpers import multithreaded_talker_graph, received, wait_until
from tests.system.test_topic_faults import Graph

pytestmark = pytest.mark.system

# At 1 kHz a count of 4000 takes about 4 s.
COUNT = 4000
RATE_HZ = 1000.0


def numbers(path: Path) -> list[int]:
    return [int(d.split(":")[0]) for d in received(path)]


def publisher_placement_graph(coord: Coordinator, tmp: Path,
                              count: int) -> tuple[Graph, Path]:
    """A talker with an agent, a listener with one and a listener without (its file)."""
    graph = Graph(coord, tmp, listeners=1, rate=RATE_HZ, count=count, bare_listeners=1)
    return graph, graph.bare_outs[0]


def subscriber_placement_graph(coord: Coordinator, tmp: Path, count: int) -> Graph:
    """A talker without an agent (the faults sit at the subscribers) and two listeners."""
    return Graph(coord, tmp, listeners=2, rate=RATE_HZ, count=count, talker_agent=False)


def runs(chosen: set[int], count: int) -> list[int]:
    """The lengths of the runs of consecutive numbers of ``chosen`` within 1..count."""
    lengths, current = [], 0
    for n in range(1, count + 1):
        if n in chosen:
            current += 1
        elif current:
            lengths.append(current)
            current = 0
    return [*lengths, current] if current else lengths


def assert_gilbert_statistics(dropped: set[int], count: int, rate: float,
                              burst: float) -> None:
    """Loss and mean run within 4 standard deviations of the Gilbert chain's."""
    loss = len(dropped) / count
    # The chain's draws are correlated: the variance of the loss is that of independent
    # draws times (1 + l) / (1 - l), l = 1 - 1/burst its second eigenvalue.
    correlation = 1.0 - 1.0 / burst
    loss_sd = math.sqrt(rate * (1 - rate) / count * (1 + correlation) / (1 - correlation))
    assert abs(loss - rate) <= 4 * loss_sd, f"loss {loss:.4f}, expected {rate} ± {4 * loss_sd:.4f}"
    lengths = runs(dropped, count)
    leave = (1 - rate) / burst  # a run's length is geometric: it ends with this chance
    mean_run = 1 / leave
    run_sd = math.sqrt(1 - leave) / leave / math.sqrt(len(lengths))
    measured = sum(lengths) / len(lengths)
    assert abs(measured - mean_run) <= 4 * run_sd, (
        f"mean run {measured:.2f} over {len(lengths)} runs, expected {mean_run:.2f} ± "
        f"{4 * run_sd:.2f}")


def published_choices(choice: SeededChoice, identity: str, count: int) -> set[int]:
    return {n for n in range(1, count + 1) if choice.chooses_published(identity, n)}


def test_burst_loss_has_the_rate_and_mean_run_at_every_subscriber(
        faultplane: Coordinator, tmp_path: Path) -> None:
    graph, bare = publisher_placement_graph(faultplane, tmp_path, COUNT)
    rate, burst, seed = 0.2, 4.0, 2026
    with drop_messages("/chatter", rate, seed=seed, burst=burst) as handle:
        assert handle.placement == "publisher" and handle.params["burst"] == burst
        graph.run()
        counters = handle.read_counters()
    (equipped,) = graph.settle()
    wait_until(lambda: len(received(bare)) >= len(equipped), 30, "the agent-less subscriber")
    assert numbers(bare) == numbers(graph.outs[0]), "the agent-less subscriber saw another stream"
    dropped = set(range(1, COUNT + 1)) - set(numbers(graph.outs[0]))
    assert counters.seen == COUNT and handle.counters.dropped == len(dropped)
    # Exactly the seed's choices (so the same on every rerun)...
    expected = published_choices(BurstChoice(rate, burst, seed, "/chatter"), "/talker#0", COUNT)
    assert dropped == expected
    # ... and they are bursts: the mean run is burst / (1 - rate) = 5, not 1.25.
    assert_gilbert_statistics(dropped, COUNT, rate, burst)


def test_burst_loss_at_subscriber_placement_runs_over_the_publication_numbers(
        faultplane: Coordinator, tmp_path: Path) -> None:
    graph = subscriber_placement_graph(faultplane, tmp_path, COUNT)
    rate, burst, seed = 0.3, 3.0, 7
    with drop_messages("/chatter", rate, seed=seed, burst=burst) as handle:
        assert handle.placement == "subscriber"
        graph.run()
        first, second = graph.settle()
    assert first == second, "two subscribers in two processes saw different streams"
    dropped = set(range(1, COUNT + 1)) - set(numbers(graph.outs[0]))
    assert handle.counters.dropped == 2 * len(dropped)  # counted at each subscriber
    choice = BurstChoice(rate, burst, seed, "/chatter")
    assert dropped == {n for n in range(1, COUNT + 1) if choice.chooses_received(0, n)}
    assert_gilbert_statistics(dropped, COUNT, rate, burst)


def test_duplicates_are_the_seeds_choice_twice_at_every_subscriber(
        faultplane: Coordinator, tmp_path: Path) -> None:
    count = 2000
    graph, bare = publisher_placement_graph(faultplane, tmp_path, count)
    rate, seed = 0.1, 31
    with duplicate_messages("/chatter", rate, seed=seed) as handle:
        assert handle.placement == "publisher"
        graph.run()
    expected = published_choices(SeededChoice(rate, seed, "/chatter", stream="duplicate"),
                                 "/talker#0", count)
    assert handle.counters.duplicated == len(expected) and handle.counters.seen == count
    for out in (graph.outs[0], bare):
        wait_until(lambda out=out: len(received(out)) >= count + len(expected), 30,
                   f"{count + len(expected)} messages in {out.name}")
        got = numbers(out)
        twice = {n for n, k in Counter(got).items() if k == 2}
        assert twice == expected and len(got) == count + len(expected), out.name
        # A copy follows its original.
        assert got == sorted(got), f"{out.name}: a copy did not follow its original"
    assert binomial(len(expected), count, rate)


def test_duplicates_at_subscriber_placement_reach_each_callback_twice(
        faultplane: Coordinator, tmp_path: Path) -> None:
    count = 1000
    graph = subscriber_placement_graph(faultplane, tmp_path, count)
    with duplicate_messages("/chatter", 0.2, seed=5) as handle:
        assert handle.placement == "subscriber"
        graph.run()
        first, second = graph.settle()
    assert first == second, "the subscribers disagree on what was duplicated"
    twice = [n for n, k in Counter(numbers(graph.outs[0])).items() if k == 2]
    assert handle.counters.duplicated == 2 * len(twice)
    assert len(first) == count + len(twice)
    assert binomial(len(twice), count, 0.2)


def expected_order(count: int, held: set[int], hold: int) -> tuple[list[int], int]:
    """The order a reorder delivers 1..count in, holding ``held``; and how many stay held."""
    out: list[int] = []
    waiting: deque[tuple[int, int]] = deque()
    passed = 0
    for n in range(1, count + 1):
        if n in held:
            waiting.append((passed + hold, n))
            continue
        out.append(n)
        passed += 1
        while waiting and waiting[0][0] <= passed:
            out.append(waiting.popleft()[1])
    return out + [n for _, n in waiting], len(waiting)


def test_reorder_holds_the_seeds_choice_behind_the_next_messages(
        faultplane: Coordinator, tmp_path: Path) -> None:
    count = 2000
    graph, bare = publisher_placement_graph(faultplane, tmp_path, count)
    rate, seed, hold = 0.1, 97, 2  # its stream ends with a held message (1999)
    with reorder_messages("/chatter", rate, seed=seed, hold=hold) as handle:
        assert handle.placement == "publisher"
        graph.run()
        # The last chosen messages wait for messages that never come: until the exit.
    chosen = published_choices(SeededChoice(rate, seed, "/chatter", stream="reorder"),
                               "/talker#0", count)
    order, held_at_exit = expected_order(count, chosen, hold)
    assert held_at_exit >= 1, "pick a seed whose stream ends with a held message"
    assert handle.counters.reordered == len(chosen)
    assert handle.counters.drained == held_at_exit
    for out in (graph.outs[0], bare):
        wait_until(lambda out=out: len(received(out)) >= count, 30, f"{count} in {out.name}")
        assert numbers(out) == order, f"{out.name}: not the order the seed gives"
    assert binomial(len(chosen), count, rate)


def test_reorder_at_subscriber_placement_agrees_between_subscribers(
        faultplane: Coordinator, tmp_path: Path) -> None:
    count = 1000
    graph = subscriber_placement_graph(faultplane, tmp_path, count)
    with reorder_messages("/chatter", 0.2, seed=3, hold=3) as handle:
        assert handle.placement == "subscriber"
        graph.run()
        # Every message reached the reorder at both subscribers (all delivered but what
        # is still held: that waits for the exit). A count that merely stopped growing
        # can be a late message, which the exit's drain then overtakes.
        wait_until(lambda: handle.read_counters().seen >= 2 * count, 60,
                   f"the reorder to see all {count} messages at both subscribers "
                   f"(seen {handle.counters.seen})")
    first, second = graph.settle(expected=count)
    assert first == second, "the subscribers disagree on the order"
    got = numbers(graph.outs[0])
    assert sorted(got) == list(range(1, count + 1)), "a message was lost or repeated"
    per_subscriber, at_exit = handle.counters.reordered // 2, handle.counters.drained // 2
    # The exit's drain comes last, in held order; a drained message after every other one
    # (the last message held) is not late, but held all the same.
    drained = got[len(got) - at_exit:]
    assert drained == sorted(drained), drained
    late = {n for i, n in enumerate(got) if n < max(got[:i], default=0)}
    assert expected_order(count, late | set(drained), 3)[0] == got
    # Held messages with nothing after them are not late: at most the exit's.
    assert per_subscriber - at_exit <= len(late) <= per_subscriber
    assert binomial(per_subscriber, count, 0.2)


def test_multithreaded_publisher_gets_the_choices_of_its_sequence_numbers(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """Burst loss, duplicates and reorders at once, on a publisher shared by 5 threads."""
    out, go, stop, done = multithreaded_talker_graph(faultplane, tmp_path, rate=200)
    with drop_messages("/mt", 0.3, seed=11, burst=3.0) as drop, \
            duplicate_messages("/mt", 0.1, seed=12) as duplicate, \
            reorder_messages("/mt", 0.1, seed=13, hold=2) as reorder:
        go.touch()
        wait_until(lambda: len(received(out)) >= 2000, 60, "2000 messages on /mt")
        stop.touch()
        report = json.loads(wait_until(lambda: done.exists() and done.read_text(), 30,
                                       "the multi-threaded talker's report"))
    assert report["errors"] == [] and report["in_flight"] == 0, report
    published = sum(report["published"].values())
    # Which message got which sequence number depends on the threads; what each sequence
    # number gets does not: the counts follow from the seeds alone.
    identity = "/mt_talker#0"
    drops = BurstChoice(0.3, 3.0, 11, "/mt")
    copies = SeededChoice(0.1, 12, "/mt", stream="duplicate")
    holds = SeededChoice(0.1, 13, "/mt", stream="reorder")
    kept = [n for n in range(1, published + 1) if not drops.chooses_published(identity, n)]
    doubled = {n for n in kept if copies.chooses_published(identity, n)}
    # Both copies of a duplicate have its sequence number: both are held, or neither.
    held = sum(2 if n in doubled else 1 for n in kept if holds.chooses_published(identity, n))
    assert drop.counters.seen == published
    assert drop.counters.dropped == published - len(kept)
    assert duplicate.counters.duplicated == len(doubled)
    assert reorder.counters.reordered == held
    expected = len(kept) + len(doubled)
    wait_until(lambda: len(received(out)) >= expected, 30, f"{expected} messages on /mt")
    got = Counter(received(out))
    assert sum(got.values()) == expected and max(got.values()) <= 2


def binomial(observed: int, n: int, p: float, sigmas: float = 4.0) -> bool:
    return abs(observed - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1
