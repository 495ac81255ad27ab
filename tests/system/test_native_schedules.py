"""Schedules (``faultplane.ramp`` / ``faultplane.steps``) in native processes: the shim
follows a fault's scheduled value from the instant the entry barrier returned, the value
a Python agent has in force at the same instant, and its control lines for schedules
refuse what is malformed, installing nothing.

The talker is a C node on rmw_faultplane stamping each message with its publish time;
the listener is unmodified (C, or rclpy under no fault), so what it hears is what the
shim passed.
"""

from __future__ import annotations

import random
import time
from pathlib import Path
from typing import Any

import pytest

from faultplane import Coordinator, drop_messages, limit_rate, ramp, steps
from faultplane_agent.seeded import SeededChoice
from tests.fake_relay import FakeRelay
from tests.helpers import PYTHON, node_script, received, wait_until
from tests.native import c_node
from tests.system.test_native import build_dir, shim_on_fake_relay
from tests.system.test_native_kinds import IDENTITY, start_listener, start_talker

pytestmark = [pytest.mark.system, pytest.mark.native]

__all__ = ["build_dir", "shim_on_fake_relay"]  # the fixtures, shared with test_native

# A message published this close to a step's instant may fall either side of it (the
# talker's stamp is read just before the shim's clock; a loaded machine widens the gap).
EDGE_S = 0.05


def stamped(out: Path) -> list[tuple[int, float]]:
    """(sequence number, publish time s) of each message the listener heard."""
    return [(int(seq), int(ns) / 1e9) for seq, ns in
            (data.split(":") for data in received(out))]


def published_after(out: Path, instant: float) -> bool:
    return any(t > instant for _, t in stamped(out))


@pytest.mark.parametrize("listener", ["c", "python"])
def test_a_steps_drop_rate_in_a_c_talker_changes_at_the_instants_python_counts_from(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path, listener: str) -> None:
    out, seed = tmp_path / "heard.txt", 5
    start_talker(faultplane, build_dir, "c", stamp=True)
    start_listener(faultplane, build_dir, listener, out)
    wait_until(lambda: len(received(out)) >= 10, 30, "the listener to hear the C talker")
    with drop_messages("/chatter", steps([(0.0, 0.0), (1.0, 0.5), (2.0, 1.0)]),
                       seed=seed) as fault:
        origin = fault.entered_at
        assert origin is not None and fault.placement == "publisher"
        wait_until(lambda: fault.in_force["rate"] == 1.0, 10, "the last step in force")
        # Nothing is heard past the last step: wait on the wall clock for the talker to
        # have published well past it (its messages are counted seen).
        wait_until(lambda: fault.read_counters().seen >= 3 * 180, 30,
                   "the talker to publish through the three steps")
        wait_until(lambda: fault.read_counters().dropped >= 100 + 0.5 * 100, 30,
                   "the steps' drops")
        counters = fault.read_counters()
        leaving = time.time() - origin  # the removal starts after this: all pass again
    heard = {seq: t - origin for seq, t in stamped(out) if t >= origin}
    first = min(heard)
    # Rate 0 for the first second: every message published then is heard.
    before = [seq for seq, t in heard.items() if t < 1.0 - EDGE_S]
    assert before and set(range(first, max(before) + 1)) <= set(heard), "dropped at rate 0"
    # Rate 0.5 from 1 s: exactly the messages Python's seeded choice keeps at 0.5.
    choice = SeededChoice(0.5, seed, "/chatter", int(fault.params.get("salt", 0)))
    middle = sorted(seq for seq, t in heard.items() if 1.0 + EDGE_S < t < 2.0 - EDGE_S)
    assert len(middle) >= 20, f"only {len(middle)} heard in the 0.5 step"
    span = range(middle[0], middle[-1] + 1)
    kept = [seq for seq in span if not choice.chooses_published(IDENTITY, seq)]
    assert middle == kept, "the 0.5 step dropped other messages than Python's choice"
    # Rate 1.0 from 2 s: nothing published after it is heard.
    assert leaving > 2.5, f"left {leaving:.2f} s in: the last step not observed"
    late = sorted(t for t in heard.values() if 2.0 + EDGE_S < t < leaving)
    assert late == [], f"{len(late)} heard after the step to 1.0 (first at {late[:1]} s)"
    assert counters.dropped > 0 and counters.seen > counters.dropped


def test_a_steps_drop_at_a_c_subscriber_changes_at_the_step(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    # A publisher without an agent: the drop sits at the subscribers, the C listener's
    # shim (droprx), which reads the step in force when it takes a message.
    out = tmp_path / "heard.txt"
    faultplane.spawn([c_node("listener", build_dir), "listener", "/chatter", str(out)],
                     native=True)
    faultplane.wait_for(["/listener"])
    faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "200", "--stamp"],
                     agent=False)
    faultplane.wait_for_graph(["/talker"])
    wait_until(lambda: len(received(out)) >= 10, 30, "the C listener to hear the talker")
    with drop_messages("/chatter", steps([(0.0, 0.0), (1.0, 1.0)]), seed=2) as fault:
        origin = fault.entered_at
        assert origin is not None and fault.placement == "subscriber"
        wait_until(lambda: time.time() > origin + 2.0, 10, "two seconds into the block")
        wait_until(lambda: fault.read_counters().dropped >= 100, 30, "the step's drops")
        leaving = time.time() - origin
    heard = sorted(t - origin for _, t in stamped(out) if t >= origin)
    before = [t for t in heard if t < 1.0 - EDGE_S]
    assert len(before) >= 50, f"only {len(before)} heard at rate 0"
    assert not [t for t in heard if 1.0 + EDGE_S < t < leaving], "heard after the step to 1.0"


def test_a_ramp_of_limit_rate_in_a_c_talker_passes_the_rate_in_force(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    start_talker(faultplane, build_dir, "c", stamp=True)  # 200 Hz offered
    schedule = ramp(10.0, 100.0, over_s=2.0)
    with limit_rate("/chatter", schedule) as fault:
        origin = fault.entered_at
        assert origin is not None and fault.placement == "publisher"
        start_listener(faultplane, build_dir, "c", out)
        wait_until(lambda: published_after(out, origin + 3.0), 30,
                   "the talker to publish 3 s into the ramp")
    passed = sorted(t - origin for _, t in stamped(out) if t >= origin)

    def allowed(a: float, b: float) -> float:  # the ramp's integral over [a, b]
        n = 200
        return sum(schedule.at(a + (b - a) * (i + 0.5) / n) for i in range(n)) * (b - a) / n

    start = passed[0]  # the listener matched then (the talker waits for it)
    for a in [start + 0.5 * k for k in range(int((3.0 - start) / 0.5))]:
        count = sum(1 for t in passed if a <= t < a + 0.5)
        # A token bucket of one with half a period forgiven: at most the integral, and
        # one token more at the window's edge.
        assert count <= allowed(a, a + 0.5) + 2, (a, count, allowed(a, a + 0.5))
    # At 100 Hz (the ramp's end) it passes many more than at its 10 Hz start.
    late = sum(1 for t in passed if 2.0 <= t < 3.0)
    assert late >= 0.5 * allowed(2.0, 3.0), f"{late} passed in the 100 Hz second"
    assert fault.in_force["hz"] == 100.0


def chunk_lines(fault_id: str, points: list[tuple[float, float]], req: str) -> list[str]:
    return [f"steps {req}{first} {fault_id} {first} {len(points)} " +
            ",".join(f"{t!r}:{v!r}" for t, v in points[first:first + 32])
            for first in range(0, len(points), 32)]


# A thousand steps of drop rate, the last 0 (the test's origin is long past: all pass).
POINTS = [(i * 0.01, ((i + 1) % 5) / 4) for i in range(1000)]


def test_the_shim_assembles_schedules_and_refuses_malformed_ones_installing_nothing(
        shim_on_fake_relay: tuple[FakeRelay, Path, Any]) -> None:
    relay, out, talker = shim_on_fake_relay
    chunks = chunk_lines("s1", POINTS, "c")
    install = "install i{n} s1 drop /chatter steps:1000 7 0 *"
    # Truncated: the install names more points than came; the assembly is gone after.
    for line in chunks[:-1]:
        assert relay.ask(line) == "ok", line
    assert relay.ask(install.format(n=1)).startswith("err steps: the install's points")
    assert relay.ask(install.format(n=2)).startswith("err steps: the install's points")
    # Out of order: a chunk skipped, or repeated.
    assert relay.ask(chunks[0]) == "ok"
    assert relay.ask(chunks[2]).startswith("err steps: a chunk out of order")
    assert relay.ask(chunks[1]).startswith("err steps: a chunk out of order")
    # Oversized: more than 1000 points, a chunk past its count, a line past the shim's.
    assert relay.ask("steps o1 s1 0 1001 0.0:0.1").startswith("err steps: first and count")
    assert relay.ask("steps o2 s1 0 1 0.0:0.1,1.0:0.2").startswith("err steps: bad points")
    relay.send(("steps o3 s1 0 1000 " + ",".join(["0.5:0.5"] * 400) + "\n").encode())
    assert relay.ask("counters o4") == "ok "  # the long line was discarded, unanswered
    # Values: out of the kind's bounds, times not increasing, not numbers; bad ramps.
    for line, answer in [
        ("steps v1 s1 0 2 0.0:0.1,1.0:1.5", "ok"),
        ("install v2 s1 drop /chatter steps:2 7 0 *", "err rate must be a number in [0, 1]"),
        ("steps v3 s1 0 2 1.0:0.1,1.0:0.2", "err steps: bad points"),
        ("steps v4 s1 0 1 0x1:0.1", "err steps: bad points"),
        ("steps v5 s1 0 1 nan:0.1", "err steps: bad points"),
        ("steps v6 s1 0 1 0.0", "err steps: bad points"),
        ("install v7 s2 drop /chatter ramp:0.0:1.5:2.0 7 0 *",
         "err rate must be a number in [0, 1]"),
        ("install v8 s2 limit_rate /chatter ramp:0.0:10.0:2.0 *",
         "err hz must be a number in (0, 100000]"),
        ("install v9 s2 limit_rate /chatter ramp:10.0:20.0:0.0 *",
         "err ramp takes ramp:<start>:<end>:<over_s>, over_s > 0"),
        ("install v10 s2 delay /chatter ramp:1.0:20.0 0.0 *",
         "err ramp takes ramp:<start>:<end>:<over_s>, over_s > 0"),
        ("install v11 s2 delay /chatter ramp:1.0:20.0:2.0 4.0 *",
         "err ms and jitter_ms must be numbers in [0, 60000], jitter_ms at most 2 * ms"),
        ("install v12 s2 burst /chatter ramp:0.1:0.2:1.0 3.0 7 0 *",
         "err rate must be a number in [0, 1]"),
        ("start v13 s2 -5", "err start takes <id> <origin_ns>, a positive integer"),
    ]:
        assert relay.ask(line).startswith(answer), line
    rng = random.Random(18)
    for n in range(300):  # chunks broken at random: refused, and nothing installed after
        words = rng.choice(chunks).replace("steps c", f"steps z{n}-", 1).split(" ")
        at = rng.randrange(2, len(words))
        words[at] = rng.choice(["", "x", "-1", "1e999", "2000", words[at][: len(words[at]) // 2]
                                + ",", "0:0:0"])
        answer = relay.ask(" ".join(w for w in words if w) if rng.random() < 0.5 else
                           " ".join(words))
        assert answer.startswith("err ") or answer == "ok", answer
        assert relay.ask(install.format(n=f"z{n}")).startswith("err "), n
    assert relay.ask("counters f1") == "ok "
    # Well formed: all chunks, then the install; a ramp; each starts and is counted.
    for line in chunks:
        assert relay.ask(line) == "ok", line
    assert relay.ask(install.format(n=3)) == "ok"
    assert relay.ask("install w1 s3 limit_rate /chatter ramp:10.0:100.0:2.0 *") == "ok"
    assert relay.ask("start w2 s1 1765940000000000000") == "ok"
    assert relay.ask("start w3 s3 1765940000000000000") == "ok"
    wait_until(lambda: len(received(out)) >= 5, 30, "the talker to publish through them")
    assert sorted(w.split(":")[0] for w in relay.ask("counters w4")[3:].split()) == \
        ["s1", "s3"]
    assert relay.ask("remove w5 s1").startswith("ok s1:")
    assert relay.ask("remove w6 s3").startswith("ok s3:")
    assert relay.ask("counters w7") == "ok "
    assert talker.poll() is None
