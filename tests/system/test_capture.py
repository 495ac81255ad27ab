"""mcap_capture with real node processes: what was recorded, the timeline, the file."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from faultplane import (
    Coordinator,
    corrupt_topic,
    delay_messages,
    drop_messages,
    kill_node,
)
from faultplane.capture import (
    EVENT_MSG_TYPE,
    EVENTS_TOPIC,
    PUBLISHED_PREFIX,
    Capture,
    CaptureError,
    mcap_capture,
)
from tests.helpers import PYTHON, node_script, received, wait_until

pytestmark = pytest.mark.system

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)


# ---------------------------------------------------------------------- reading files


@dataclass
class Recorded:
    """One recorded message, decoded by mcap-ros2-support."""

    data: Any
    log_time: int
    publish_time: int


@dataclass
class McapFile:
    messages: dict[str, list[Recorded]] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[str, Any] = field(default_factory=dict)
    schemas: dict[str, Any] = field(default_factory=dict)
    profile: str = ""


def read_mcap(path: Path) -> McapFile:
    """Read a capture with the mcap reader and the mcap-ros2-support decoder only."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = McapFile()
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        out.profile = reader.get_header().profile
        summary = reader.get_summary()
        assert summary is not None, "no summary: the file was not finished"
        assert summary.statistics is not None
        out.channels = {c.topic: c for c in summary.channels.values()}
        out.schemas = {out.channels[t].topic: summary.schemas.get(c.schema_id)
                       for t, c in out.channels.items()}
        # Every channel, the timeline included, with the stock decoder alone.
        for _, channel, message, decoded in reader.iter_decoded_messages():
            if channel.topic == EVENTS_TOPIC:
                event = json.loads(decoded.json)
                assert message.log_time == int(event["time"] * 1e9)
                assert (decoded.event, decoded.seq) == (event["event"], event["seq"])
                out.events.append(event)
                continue
            out.messages.setdefault(channel.topic, []).append(
                Recorded(decoded, message.log_time, message.publish_time))
        out.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return out


def read_rosbags(path: Path, topic: str) -> list[Any]:
    """Decode ``topic`` with rosbags, from the definitions in the file (no ROS needed)."""
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        assert connections, f"rosbags sees no {topic} in {[c.topic for c in reader.connections]}"
        return [reader.deserialize(raw, conn.msgtype)
                for conn, _, raw in reader.messages(connections=connections)]


def of_kind(events: list[dict[str, Any]], name: str) -> list[dict[str, Any]]:
    return [e for e in events if e.get("event") == name]


def numbers(values: list[str]) -> list[int]:
    return [int(v) for v in values]


# ---------------------------------------------------------------------- graphs


class Chatter:
    """A talker publishing ``count`` numbered Strings once told to, and one listener."""

    def __init__(self, coord: Coordinator, tmp: Path, name: str, *, count: int = 600,
                 rate: float = 200.0, talker_agent: bool = True, subscribers: int = 2) -> None:
        self.topic = f"/{name}_chatter"
        self.go, self.done = tmp / f"{name}.go", tmp / f"{name}.done"
        self.out = tmp / f"{name}_listener.txt"
        self.count = count
        listener = f"{name}_listener"
        coord.spawn([PYTHON, node_script("listener.py"), "--out", str(self.out), "--topic",
                     self.topic, "--name", listener])
        coord.spawn([PYTHON, node_script("talker.py"), "--rate", str(rate), "--count",
                     str(count), "--topic", self.topic, "--name", f"{name}_talker",
                     "--start-file", str(self.go), "--done-file", str(self.done),
                     "--wait-subscribers", str(subscribers)], agent=talker_agent)
        coord.wait_for([f"/{listener}"], 60)
        coord.wait_for_graph([f"/{name}_talker"], 60)
        wait_until(lambda: coord.graph.subscriptions(self.topic) and
                   coord.graph.publishers(self.topic), 30, f"discovery of {self.topic}")

    def start(self) -> None:
        self.go.touch()

    def listener_got(self) -> list[int]:
        return numbers(received(self.out))


# ---------------------------------------------------------------------- tests


# A talker that publishes numbered Strings up to a target the test writes into a file,
# and reports each target reached: the test decides exactly which messages are published
# before, during and after a fault, with none in flight when a fault comes or goes.
PHASED = textwrap.dedent("""
    import os, sys, rclpy
    from std_msgs.msg import String
    topic, name, target_file, sent_file, subscribers = sys.argv[1:6]
    rclpy.init()
    node = rclpy.create_node(name)
    pub = node.create_publisher(String, topic, 1000)
    sent = reported = 0
    def tick():
        global sent, reported
        try:
            target = int(open(target_file).read() or 0)
        except (OSError, ValueError):
            return
        if sent == 0 and pub.get_subscription_count() < int(subscribers):
            return  # every subscriber matched before the first message
        if sent < target:
            sent += 1
            pub.publish(String(data=str(sent)))
        elif reported != sent:
            reported = sent
            with open(sent_file + ".tmp", "w") as fh:
                fh.write(str(sent))
            os.replace(sent_file + ".tmp", sent_file)
    node.create_timer(0.004, tick)
    rclpy.spin(node)
""")


class Phased:
    """The phased talker above and a listener.py in another process (and a capture)."""

    def __init__(self, coord: Coordinator, tmp: Path, name: str, *,
                 talker_agent: bool = True) -> None:
        self.topic = f"/{name}_chatter"
        self.target, self.sent = tmp / f"{name}.target", tmp / f"{name}.sent"
        self.out = tmp / f"{name}_listener.txt"
        script = tmp / "phased.py"
        script.write_text(PHASED)
        coord.spawn([PYTHON, node_script("listener.py"), "--out", str(self.out), "--topic",
                     self.topic, "--name", f"{name}_listener"])
        coord.spawn([PYTHON, str(script), self.topic, f"{name}_talker", str(self.target),
                     str(self.sent), "2"], agent=talker_agent)  # the listener, the recorder
        coord.wait_for([f"/{name}_listener"], 60)
        coord.wait_for_graph([f"/{name}_talker"], 60)
        wait_until(lambda: coord.graph.subscriptions(self.topic) and
                   coord.graph.publishers(self.topic), 30, f"discovery of {self.topic}")

    def publish_until(self, target: int, timeout: float = 30.0) -> None:
        """Publish up to message ``target`` and wait until the talker has."""
        self.target.write_text(str(target))
        wait_until(lambda: self.sent.exists() and self.sent.read_text() == str(target),
                   timeout, f"the talker to publish up to {target}")

    def listener_got(self) -> list[int]:
        return numbers(received(self.out))

    def both_have(self, cap: Capture, count: int, timeout: float = 30.0) -> None:
        wait_until(lambda: cap.count(self.topic) >= count and
                   len(self.listener_got()) >= count, timeout,
                   f"{count} messages at the recorder and the listener")


BEFORE, DURING, AFTER = 100, 400, 550  # last message of each phase


def _check_drop_capture(chatter: Phased, cap: Capture, dropped: int,
                        counted: int) -> McapFile:
    data = read_mcap(cap.path)
    recorded = data.messages[chatter.topic]
    got = numbers([r.data.data for r in recorded])
    # Message for message what the subscriber in another process received, in order.
    assert got == chatter.listener_got()
    assert len(got) == AFTER - dropped and dropped > 0
    missing = sorted(set(range(1, AFTER + 1)) - set(got))
    assert len(missing) == dropped and missing[0] > BEFORE and missing[-1] <= DURING

    installed = of_kind(data.events, "fault_installed")
    removed = of_kind(data.events, "fault_removed")
    assert len(installed) == 1 and len(removed) == 1
    on, off = installed[0], removed[0]
    assert on["kind"] == off["kind"] == "drop" and on["topic"] == chatter.topic
    assert on["seed"] == off["seed"] == 7 and on["params"]["rate"] == 0.3
    assert on["agents"] and set(on["agents"]) <= set(off["agents"])
    assert on["requested_at"] <= on["time"] < off["time"]
    assert off["counters"]["dropped"] == counted
    # The install and the removal bracket the gap: every message published between
    # them is in the fault's phase, every one outside it is outside.
    published = {n: r.publish_time / 1e9 for n, r in zip(got, recorded, strict=True)}
    for n, stamp in published.items():
        inside = on["time"] < stamp < off["time"]
        assert inside == (BEFORE < n <= DURING), (n, stamp, on["time"], off["time"])
    assert max(published[n] for n in published if n <= BEFORE) < on["requested_at"]
    assert min(published[n] for n in published if n > DURING) > off["time"]
    assert json.loads(data.metadata["faultplane"]["seeds"]) == [7]
    return data


def test_capture_around_a_seeded_drop_equals_what_a_subscriber_received(
        faultplane: Coordinator, tmp_path: Path) -> None:
    chatter = Phased(faultplane, tmp_path, "pubside")
    with mcap_capture(topics=[chatter.topic]) as cap:
        assert cap.topics == {chatter.topic: "std_msgs/msg/String"}
        chatter.publish_until(BEFORE)
        chatter.both_have(cap, BEFORE)
        with drop_messages(chatter.topic, 0.3, seed=7) as drop:
            assert drop.placement == "publisher"
            chatter.publish_until(DURING)  # the drop happens at the publisher
        dropped = drop.counters.dropped
        chatter.publish_until(AFTER)
        chatter.both_have(cap, AFTER - dropped)
    assert cap.finished and cap.error is None
    assert cap.path.parent == faultplane.run_dir / "captures"
    _check_drop_capture(chatter, cap, dropped, counted=dropped)


def test_subscriber_placement_faults_the_recorder_like_any_subscriber(
        faultplane: Coordinator, tmp_path: Path) -> None:
    # The talker has no agent: the drop sits at every agent-equipped subscription,
    # the recorder's included, which must see what the other subscriber sees.
    chatter = Phased(faultplane, tmp_path, "subside", talker_agent=False)
    with mcap_capture(tmp_path / "sub.mcap", topics=[chatter.topic]) as cap:
        chatter.publish_until(BEFORE)
        chatter.both_have(cap, BEFORE)
        with drop_messages(chatter.topic, 0.3, seed=7) as drop:
            assert drop.placement == "subscriber"
            chatter.publish_until(DURING)
            # Decided where they are received: wait until both subscribers saw them all.
            wait_until(lambda: [r["seen"] for r in drop.read_counters().per_process.values()] ==
                       [DURING - BEFORE] * 2, 30, "both subscribers to see the fault phase")
        per_process = drop.counters.per_process
        dropped = {row["dropped"] for row in per_process.values()}
        assert len(per_process) == 2 and len(dropped) == 1, per_process
        lost = dropped.pop()
        chatter.publish_until(AFTER)
        chatter.both_have(cap, AFTER - lost)
    assert cap.path == tmp_path / "sub.mcap"
    data = _check_drop_capture(chatter, cap, lost, counted=2 * lost)
    assert of_kind(data.events, "fault_installed")[0]["placement"] == "subscriber"


LASER = textwrap.dedent("""
    import os, sys, rclpy
    from sensor_msgs.msg import LaserScan
    go, done, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
    rclpy.init()
    node = rclpy.create_node("laser")
    pub = node.create_publisher(LaserScan, "/scan", 100)
    sent = 0
    def tick():
        global sent
        if sent >= count or not os.path.exists(go) or pub.get_subscription_count() < 1:
            return
        sent += 1
        msg = LaserScan()
        msg.header.frame_id = "laser"
        msg.header.stamp.sec, msg.header.stamp.nanosec = sent, 1000 * sent
        msg.angle_min, msg.angle_max, msg.range_max = -1.0, 1.0, 30.0
        msg.ranges = [float(sent), sent + 0.5, sent + 0.25]
        msg.intensities = [7.0] * sent
        pub.publish(msg)
        if sent == count:
            open(done, "w").write(str(sent))
    node.create_timer(0.01, tick)
    rclpy.spin(node)
""")


def test_the_file_is_plain_ros2_mcap_for_mcap_and_rosbags(
        faultplane: Coordinator, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    script = tmp_path / "laser.py"
    script.write_text(LASER)
    go, done, count = tmp_path / "laser.go", tmp_path / "laser.done", 40
    faultplane.spawn([PYTHON, str(script), str(go), str(done), str(count)])
    faultplane.wait_for(["/laser"], 60)
    with mcap_capture(tmp_path / "laser.mcap", topics=["/scan"]) as cap:
        go.touch()
        assert cap.wait_for("/scan", count, 30)
    data = read_mcap(cap.path)
    assert data.profile == "ros2"
    channel, schema = data.channels["/scan"], data.schemas["/scan"]
    assert channel.message_encoding == "cdr"
    assert schema.name == "sensor_msgs/msg/LaserScan" and schema.encoding == "ros2msg"
    text = schema.data.decode()
    assert "MSG: std_msgs/Header" in text and "MSG: builtin_interfaces/Time" in text
    assert data.channels[EVENTS_TOPIC].message_encoding == "cdr"
    events_schema = data.schemas[EVENTS_TOPIC]
    assert (events_schema.name, events_schema.encoding) == (EVENT_MSG_TYPE, "ros2msg")
    assert "MSG: faultplane_msgs/KeyValue" in events_schema.data.decode()
    # plain mcap: every channel is cdr with a ros2msg schema, nothing schemaless
    assert {(c.message_encoding, data.schemas[t].encoding if data.schemas[t] else None)
            for t, c in data.channels.items()} == {("cdr", "ros2msg")}

    def check(decoded: list[Any]) -> None:
        assert len(decoded) == count
        for n, msg in enumerate(decoded, start=1):
            assert msg.header.frame_id == "laser"
            assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (n, 1000 * n)
            assert list(msg.ranges) == [float(n), n + 0.5, n + 0.25]
            assert list(msg.intensities) == [7.0] * n
            assert (msg.angle_min, msg.angle_max, msg.range_max) == (-1.0, 1.0, 30.0)

    scans = data.messages["/scan"]
    check([r.data for r in scans])
    check(read_rosbags(cap.path, "/scan"))
    # rosbags decodes the timeline from the definition in the file, like any channel
    timeline = read_rosbags(cap.path, EVENTS_TOPIC)
    assert [json.loads(m.json) for m in timeline] == data.events
    assert [(m.event, m.seq) for m in timeline] == [(e["event"], e["seq"]) for e in data.events]
    for r in scans:  # publish time: the publisher's stamp; log time: our reception
        assert 0 < r.publish_time <= r.log_time
    meta = data.metadata["faultplane"]
    assert meta["session_id"] == faultplane.session_id
    assert meta["test_id"] == request.node.nodeid == cap.test_id
    assert meta["faultplane_version"] and meta["outcome"] == "ok"
    assert json.loads(meta["topics"]) == {"/scan": "sensor_msgs/msg/LaserScan"}
    assert [e["event"] for e in data.events][:1] == ["capture_started"]
    assert data.events[-1]["event"] == "capture_stopped"
    assert [e["seq"] for e in data.events] == list(range(1, len(data.events) + 1))


def test_a_failing_test_inside_the_block_leaves_a_finished_file(
        faultplane: Coordinator, tmp_path: Path) -> None:
    chatter = Chatter(faultplane, tmp_path, "failing", count=200, subscribers=1)
    path = tmp_path / "failed.mcap"
    with pytest.raises(AssertionError, match="the robot hit the wall"), \
            mcap_capture(path, topics=[chatter.topic]) as cap, \
            drop_messages(chatter.topic, 0.5, seed=11):
        chatter.start()
        cap.wait_for(chatter.topic, 20, 30)
        raise AssertionError("the robot hit the wall")
    assert cap.finished
    data = read_mcap(path)
    assert len(data.messages[chatter.topic]) >= 20
    assert of_kind(data.events, "fault_removed")
    stopped = data.events[-1]
    assert stopped["event"] == "capture_stopped"
    assert stopped["exception"] == "AssertionError: the robot hit the wall"
    assert data.metadata["faultplane"]["outcome"].startswith("AssertionError")
    assert json.loads(data.metadata["faultplane"]["seeds"]) == [11]
    assert len(read_rosbags(path, chatter.topic)) == len(data.messages[chatter.topic])


def test_kill_exit_and_respawn_are_on_the_timeline(faultplane: Coordinator,
                                                   tmp_path: Path) -> None:
    child = faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "20", "--topic",
                              "/k_chatter", "--name", "k_talker"], respawn=True,
                             respawn_delay=0.2)
    faultplane.wait_for(["/k_talker"], 60)
    first_pid = child.pid
    with mcap_capture(tmp_path / "kill.mcap", topics=["/k_chatter"]) as cap:
        assert cap.wait_for("/k_chatter", 5, 30)
        with kill_node("/k_talker", expect_respawn=True) as killed:
            pass
        assert killed.respawned
    events = read_mcap(cap.path).events
    kinds = [e["event"] for e in events]
    for name in ("node_kill", "node_exit", "node_respawn"):
        assert name in kinds, kinds
    kill, exit_, respawn = (of_kind(events, n)[0] for n in
                            ("node_kill", "node_exit", "node_respawn"))
    assert kinds.index("node_kill") < kinds.index("node_exit") < kinds.index("node_respawn")
    assert kill["name"] == exit_["name"] == respawn["name"] == "/k_talker"
    assert kill["pid"] == exit_["pid"] == first_pid
    assert respawn["pid"] == killed.respawned_pid != first_pid
    assert kill["time"] <= exit_["time"] <= respawn["time"]
    assert {e["pid"] for e in of_kind(events, "process_exited")} >= {first_pid}
    assert {e["pid"] for e in of_kind(events, "process_started")} >= {killed.respawned_pid}


def test_nesting_in_any_order_and_several_blocks(faultplane: Coordinator,
                                                 tmp_path: Path) -> None:
    chatter = Chatter(faultplane, tmp_path, "nested", count=900, rate=300, subscribers=1)
    with drop_messages(chatter.topic, 0.2, seed=5):  # opened before the capture
        with mcap_capture(tmp_path / "nested.mcap") as cap:
            assert chatter.topic in cap.topics
            chatter.start()
            assert cap.wait_for(chatter.topic, 50, 30)
            with delay_messages(chatter.topic, 30) as delay:
                assert cap.wait_for(chatter.topic, 150, 30)
            with corrupt_topic(chatter.topic, _shout):
                assert cap.wait_for(chatter.topic, 250, 30)
            assert cap.wait_for(chatter.topic, 300, 30)
        assert cap.finished
    data = read_mcap(cap.path)
    active = of_kind(data.events, "fault_active")
    assert [(e["kind"], e["seed"]) for e in active] == [("drop", 5)]
    installed = of_kind(data.events, "fault_installed")
    assert [e["kind"] for e in installed] == ["delay", "corrupt"]
    assert installed[0]["params"]["ms"] == 30.0
    assert [e["kind"] for e in of_kind(data.events, "fault_removed")] == ["delay", "corrupt"]
    assert delay.counters.delayed > 0
    values = [r.data.data for r in data.messages[chatter.topic]]
    shouted = [v for v in values if v.startswith("X")]
    assert shouted and len(shouted) < len(values)
    assert json.loads(data.metadata["faultplane"]["seeds"]) == [5]
    # The capture took the graph's topics (the default), not faultplane's own.
    assert not [t for t in cap.topics if t.startswith("/faultplane")]


def _shout(msg: Any) -> Any:
    msg.data = "X" + msg.data
    return msg


def test_include_published_records_the_undegraded_stream_side_by_side(
        faultplane: Coordinator, tmp_path: Path) -> None:
    chatter = Chatter(faultplane, tmp_path, "tapped", count=400)
    published_channel = PUBLISHED_PREFIX + chatter.topic
    with mcap_capture(tmp_path / "tap.mcap", topics=[chatter.topic],
                      include_published=True) as cap:
        chatter.start()
        assert cap.wait_for(chatter.topic, 50, 30)
        with drop_messages(chatter.topic, 0.3, seed=7) as drop, \
                corrupt_topic(chatter.topic, _shout):
            assert cap.wait_for(chatter.topic, 200, 30)
        wait_until(chatter.done.exists, 30, "the talker to finish")
        dropped = drop.counters.dropped
        assert cap.wait_for(chatter.topic, chatter.count - dropped, 30)
        assert cap.wait_for(published_channel, chatter.count, 30)
    wait_until(lambda: len(received(chatter.out)) >= chatter.count - dropped, 30,
               "the listener to receive the stream")
    data = read_mcap(cap.path)
    as_published = [r.data.data for r in data.messages[published_channel]]
    assert as_published == [str(n) for n in range(1, chatter.count + 1)]
    as_received = [r.data.data for r in data.messages[chatter.topic]]
    assert as_received == received(chatter.out)
    shouted = [v for v in as_received if v.startswith("X")]
    assert shouted and len(shouted) < len(as_received)
    undone = [v.removeprefix("X") for v in as_received]
    assert len(set(as_published) - set(undone)) == dropped > 0
    assert set(undone) <= set(as_published)
    assert [m.data for m in read_rosbags(cap.path, published_channel)] == as_published
    taps = of_kind(data.events, "capture_tap")
    assert [t["enable"] for t in taps] == [True, False]
    assert len(taps[0]["agents"]) >= 3 and not taps[0]["missing"]
    assert data.schemas[published_channel].name == "std_msgs/msg/String"


def test_a_topic_that_appears_during_the_block_is_recorded(faultplane: Coordinator,
                                                           tmp_path: Path) -> None:
    with mcap_capture(tmp_path / "late.mcap") as cap:
        assert "/late_chatter" not in cap.topics
        faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "50", "--topic",
                          "/late_chatter", "--name", "late_talker"])
        assert cap.wait_for("/late_chatter", 10, 60)
        faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "50", "--topic",
                          "/ns/_hidden_chatter", "--name", "hidden_talker"])
        faultplane.wait_for(["/hidden_talker"], 60)
    data = read_mcap(cap.path)
    late = numbers([r.data.data for r in data.messages["/late_chatter"]])
    # From the moment it was found, nothing was lost (what came before discovery was).
    assert len(late) >= 10 and late == list(range(late[0], late[0] + len(late)))
    assert "/ns/_hidden_chatter" not in data.channels
    assert any(e.get("topic") == "/late_chatter" for e in of_kind(data.events, "capture_topic"))
    assert of_kind(data.events, "agent_joined")


def test_bad_arguments_and_no_coordinator() -> None:
    with pytest.raises(TypeError, match="list of topic names"):
        mcap_capture(topics="/chatter")
    with pytest.raises(ValueError, match="relative"):
        mcap_capture(topics=["chatter"])
    with pytest.raises(ValueError, match="compression"):
        mcap_capture(compression="gzip")
    with pytest.raises(ValueError, match="qos_depth"):
        mcap_capture(qos_depth=0)
    with pytest.raises(RuntimeError, match="no faultplane Coordinator"), mcap_capture():
        pass
    assert issubclass(CaptureError, RuntimeError)


PLUGIN_TESTS = textwrap.dedent("""
    from faultplane import mcap_capture

    def test_passes(faultplane):
        with mcap_capture(topics=[]) as cap:
            pass
        assert cap.path.exists()
        print("PASSED_CAPTURE", cap.path)

    def test_fails(faultplane):
        with mcap_capture(topics=[]) as cap:
            print("FAILED_CAPTURE", cap.path)
            assert 1 == 2, "boom"
""")


def test_pytest_reports_capture_paths_and_deletes_those_of_passed_tests(
        tmp_path: Path) -> None:
    (tmp_path / "test_inner.py").write_text(PLUGIN_TESTS)
    junit = tmp_path / "junit.xml"
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("FAULTPLANE", "PYTEST_"))}
    result = subprocess.run(
        [PYTHON, "-m", "pytest", "-s", "-p", "no:cacheprovider", f"--junitxml={junit}",
         "--faultplane-delete-passed-captures", "--rootdir", str(tmp_path),
         str(tmp_path / "test_inner.py")],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert result.returncode == 1, result.stdout + result.stderr
    paths = {m.group(1): Path(m.group(2)) for m in
             re.finditer(r"(PASSED_CAPTURE|FAILED_CAPTURE) (\S+)", result.stdout)}
    passed, failed = paths["PASSED_CAPTURE"], paths["FAILED_CAPTURE"]
    assert not passed.exists(), "the passed test's capture was not deleted"
    assert failed.exists()
    read_mcap(failed)
    summary = result.stdout.split("faultplane captures of failed tests", 1)
    assert len(summary) == 2, result.stdout
    assert f"test_inner.py::test_fails: {failed}" in summary[1]
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    props = {name: [(p.get("name"), p.get("value")) for p in case.iter("property")]
             for name, case in cases.items()}
    assert props["test_fails"] == [("faultplane_capture", str(failed))]
    assert props["test_passes"] == []
