"""mcap_capture's published stream from native processes (native/src/tap.c,
faultplane_agent.relay_tap): a C talker's undegraded stream beside the degraded one."""

from __future__ import annotations

import contextlib
import random
from pathlib import Path
from typing import Any

import pytest

from faultplane import Coordinator, drop_messages, mcap_capture
from faultplane.capture import PUBLISHED_PREFIX
from faultplane_agent.seeded import SeededChoice
from tests.fake_relay import FakeRelay, shim_on
from tests.helpers import PYTHON, node_script, received, wait_until
from tests.native import c_node, require_native_layer, wait_for_publisher
from tests.system.test_capture import of_kind, read_mcap
from tests.system.test_native import shim_on_fake_relay

pytestmark = [pytest.mark.system, pytest.mark.native]

__all__ = ["shim_on_fake_relay"]  # the fixture, shared with test_native.py


@pytest.fixture(scope="module")
def build_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    require_native_layer()
    return tmp_path_factory.mktemp("c_nodes")


def sequences(path: Path, channel: str) -> list[int]:
    """The ``sequence`` of each message of ``channel`` in the file, in order."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [message.sequence for _, ch, message in make_reader(fh).iter_messages()
                if ch.topic == channel]


def test_a_c_talkers_undegraded_stream_is_recorded_beside_the_dropped_one(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    count, seed = 200, 11
    # The talker exits after its last message, so the drop's counters leave with it: the
    # survivors are counted from the sequence numbers the seeded decision keeps.
    expected = [str(seq) for seq in range(1, count + 1)
                if not SeededChoice(0.3, seed, "/chatter").chooses_published("/talker#0", seq)]
    published = PUBLISHED_PREFIX + "/chatter"
    out = tmp_path / "heard.txt"
    # The talker publishes "1".."200" once two subscriptions match: the capture's recorder
    # and the listener started inside the block (after the tap is on and the drop in).
    talker = faultplane.spawn([c_node("talker", build_dir), "talker", "/chatter", str(count),
                               "5", "2"], native=True)
    wait_for_publisher(faultplane, "/talker", "/chatter")
    (agent,) = [a for a in faultplane.agents() if "/talker" in a.nodes]
    with mcap_capture(tmp_path / "native.mcap", topics=["/chatter"],
                      include_published=True) as cap:
        with drop_messages("/chatter", 0.3, seed=seed) as drop:
            assert drop.placement == "publisher"
            faultplane.spawn([PYTHON, node_script("listener.py"), "--out", str(out)])
            assert cap.wait_for(published, count, 60), cap.counts
            assert talker.wait(30) == 0, talker.log_tail(20)
        assert cap.wait_for("/chatter", len(expected), 30), (cap.counts, len(expected))
    data = read_mcap(cap.path)
    # Undegraded: every message as published, numbered by the publisher from 1.
    assert [r.data.data for r in data.messages[published]] == [str(n) for n in
                                                                range(1, count + 1)]
    assert sequences(cap.path, published) == list(range(1, count + 1))
    stamps = [r.publish_time for r in data.messages[published]]
    assert stamps == sorted(stamps) and stamps[0] >= int(cap.started_at * 1e9) - 10**9
    # Degraded: the survivors of the seeded drop, exactly those the decision keeps.
    assert [r.data.data for r in data.messages["/chatter"]] == expected
    assert 0 < len(expected) < count
    assert data.schemas[published].name == "std_msgs/msg/String"
    # The timeline: the drop, and the native process tapped, nothing lost by its queue.
    (installed,) = of_kind(data.events, "fault_installed")
    assert (installed["kind"], installed["topic"], installed["seed"]) == ("drop", "/chatter",
                                                                          seed)
    assert [e["fault_id"] for e in of_kind(data.events, "fault_removed")] == \
        [installed["fault_id"]]
    taps = of_kind(data.events, "capture_tap")
    assert [t["enable"] for t in taps] == [True] * (len(taps) - 1) + [False]  # joiners: on
    assert agent.agent_id in taps[0]["agents"] and not taps[0]["refused"]
    assert not taps[-1].get("dropped"), taps[-1]  # (the talker has exited by then)
    wait_until(lambda: received(out) == expected, 30, "the listener to hear the survivors")


def test_a_native_process_without_publishers_acks_the_tap_and_sends_nothing(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "heard.txt"
    faultplane.spawn([c_node("listener", build_dir), "listener", "/chatter", str(out)],
                     native=True)
    faultplane.wait_for(["/listener"])
    faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "100"])
    wait_for_publisher(faultplane, "/talker", "/chatter")
    with mcap_capture(tmp_path / "python.mcap", topics=["/chatter"],
                      include_published=True) as cap:
        assert cap.wait_for(PUBLISHED_PREFIX + "/chatter", 30, 30), cap.counts
        assert cap.wait_for("/chatter", 30, 30), cap.counts
    taps = of_kind(read_mcap(cap.path).events, "capture_tap")
    (native_agent,) = [a for a in faultplane.agents() if "/listener" in a.nodes]
    assert native_agent.agent_id in taps[0]["agents"] and not taps[0]["refused"], taps
    wait_until(lambda: len(received(out)) >= 30, 30, "the C listener to hear the talker")


def read_frame(stream: Any) -> tuple[list[str], bytes]:
    words = stream.readline().decode().rstrip("\n").split(" ")
    return words, stream.read(int(words[5]))


MALFORMED_TAPS = [
    ("tap r1 chatter", "err bad topic list"),
    ("tap r2 /a,,/b", "err bad topic list"),
    ("tap r3 /a,", "err bad topic list"),
    ("tap r4 /chat;ter", "err bad topic list"),
    ("tap r5 /" + "t" * 300, "err bad topic list"),
    ("tap r6", "err unknown command tap (2 words)"),
    ("tap r7 * extra", "err unknown command tap (4 words)"),
]


def test_the_shim_taps_on_a_channel_of_its_own_and_refuses_malformed_tap_lines(
        shim_on_fake_relay: tuple[FakeRelay, Path, Any]) -> None:
    relay, _, talker = shim_on_fake_relay
    answers = {line: relay.ask(line) for line, _ in MALFORMED_TAPS}
    assert answers == dict(MALFORMED_TAPS)
    rng = random.Random(18)
    for n in range(300):  # random topic words: refused, or a valid list acked
        word = "".join(rng.choice("/ab_,~;-x") for _ in range(rng.randrange(1, 12)))
        answer = relay.ask(f"tap q{n} {word}")
        assert answer == "err bad topic list" or answer.startswith("ok "), (word, answer)
        assert relay.ask(f"tap o{n} -").startswith("ok "), word
    # On: the shim opens its tap channel (hello "tap <pid>") and writes each publish.
    assert relay.ask("tap r8 /other,/chatter").split(" ")[0] == "ok"
    relay.listener.settimeout(10)
    channel, _ = relay.listener.accept()
    stream = channel.makefile("rb")
    assert stream.readline() == f"tap {talker.pid}\n".encode()
    frames = [read_frame(stream) for _ in range(5)]
    for (topic, type_name, identity, seq, stamp, length), data in frames:
        assert (topic, type_name, identity) == ("/chatter", "std_msgs/msg/String", "/talker#0")
        assert len(data) == int(length) and int(stamp) > 0
        assert data[4:8] == (len(seq) + 1).to_bytes(4, "little") and seq.encode() in data
    numbers = [int(words[3]) for words, _ in frames]
    assert numbers == list(range(numbers[0], numbers[0] + 5))
    # Off: what was queued is written before the ack, which counts it.
    sent, dropped = map(int, relay.ask("tap r9 -").split(" ")[1:])
    assert dropped == 0 and sent >= 5, (sent, dropped)
    channel.settimeout(10)
    frames += [read_frame(stream) for _ in range(sent - 5)]
    numbers = [int(words[3]) for words, _ in frames]
    assert numbers == list(range(numbers[0], numbers[0] + sent))
    assert relay.ask("counters r10") == "ok "
    # A relay that closed the channel (it refused a frame) gets a new one at the next tap.
    stream.close()
    channel.close()
    assert relay.ask("tap r11 /chatter").split(" ")[0] == "ok"
    again, _ = relay.listener.accept()
    again.settimeout(10)
    stream = again.makefile("rb")
    assert stream.readline() == f"tap {talker.pid}\n".encode()
    words, _ = read_frame(stream)
    assert words[0] == "/chatter" and int(words[3]) > numbers[-1]
    assert relay.ask("tap r12 -").split(" ")[0] == "ok"
    again.close()
    assert talker.poll() is None


def tap_counts(relay: FakeRelay, req: str, topics: str) -> tuple[int, int]:
    """(sent, dropped): the shim's answer to ``tap <req> <topics>``."""
    ok, sent, dropped = relay.ask(f"tap {req} {topics}").split(" ")
    assert ok == "ok", (ok, sent, dropped)
    return int(sent), int(dropped)


def test_a_full_tap_queue_drops_and_counts_and_never_blocks_publish(
        faultplane: Coordinator, build_dir: Path, tmp_path: Path) -> None:
    relay = FakeRelay(tmp_path / "relay.sock")
    out = tmp_path / "heard.txt"
    faultplane.spawn([c_node("listener", build_dir), "listener", "/chatter", str(out)],
                     native=True, agent=False)
    with shim_on(relay, [c_node("talker", build_dir), "talker", "/chatter", "0", "1"],
                 faultplane.env(native=True, agent=False)) as talker:
        # A relay that never reads the tap channel: its socket fills, then the queue.
        assert tap_counts(relay, "r1", "*")[1] == 0
        requests = iter(range(10**6))
        wait_until(lambda: tap_counts(relay, f"q{next(requests)}", "*")[1] > 0, 60,
                   "the tap to drop a message past its full queue")
        heard = len(received(out))
        wait_until(lambda: len(received(out)) > heard + 50, 30,
                   "the talker to go on publishing while the tap drops")
        sent, dropped = tap_counts(relay, "r2", "-")  # the drain gives up after 1 s
        assert dropped > 0 and sent > 0, (sent, dropped)
        # The relay reads the channel, then closes it: the shim sees it gone, and a
        # later tap opens a new one.
        relay.listener.settimeout(10)
        channel, _ = relay.listener.accept()
        assert channel.makefile("rb").readline() == f"tap {talker.pid}\n".encode()
        channel.close()
        wait_until(lambda: tap_counts(relay, f"p{next(requests)}", "-")[1] > dropped, 30,
                   "the frame the closed channel refused, counted dropped")
        assert tap_counts(relay, "r3", "/chatter")[0] >= sent
        again, _ = relay.listener.accept()
        assert again.makefile("rb").readline() == f"tap {talker.pid}\n".encode()
        assert relay.ask("counters r4") == "ok "
        assert talker.poll() is None
        again.close()


def test_the_shims_fail_safe_turns_its_tap_off(
        shim_on_fake_relay: tuple[FakeRelay, Path, Any]) -> None:
    relay, out, talker = shim_on_fake_relay
    assert tap_counts(relay, "r1", "*") == (0, 0)
    relay.listener.settimeout(10)
    channel, _ = relay.listener.accept()
    stream = channel.makefile("rb")
    assert stream.readline() == f"tap {talker.pid}\n".encode()
    read_frame(stream)  # tapping
    relay.pinging.clear()  # a hung relay: the lease runs out, the fail-safe runs
    wait_until(lambda: relay.next_line(timeout=10) == "cleared lease", 15,
               "the shim's fail-safe (cleared lease)")
    heard = len(received(out))
    wait_until(lambda: len(received(out)) > heard + 20, 30, "20 more messages published")
    latest = int(received(out)[-1])
    # What the channel holds: the frames tapped until the fail-safe, none since.
    channel.settimeout(1.0)
    last = 0
    with contextlib.suppress(TimeoutError):
        while last < latest:  # a tap left on reaches it; an off one runs dry (timeout)
            last = int(read_frame(stream)[0][3])
    assert last < latest - 10, f"frame {last} tapped after the fail-safe (at {latest})"
    stream.close()
    channel.close()
