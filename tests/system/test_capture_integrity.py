"""mcap_capture evidence you can trust: one writer per file, every publisher recorded,
final counts, failures reported once (real node processes, real files, read back with
``mcap``, ``mcap_ros2`` and ``rosbags``)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from faultplane import Coordinator
from faultplane.capture import EVENTS_TOPIC, CaptureError, mcap_capture
from tests.helpers import PYTHON, ROOT, wait_until
from tests.system.test_capture import of_kind, read_mcap, read_rosbags

pytestmark = pytest.mark.system

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)


# A publisher of numbered messages: Strings "<prefix>:<n>" or PointCloud2 clouds of
# random bytes (header.stamp.sec = n), with the QoS the test asks for. It publishes once
# the go file exists and `subscribers` subscriptions matched, and writes the done file
# after the last message.
PUBLISHER = textwrap.dedent("""
    import os, sys, rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    (topic, name, kind, size, count, rate, reliability, durability, go, done,
     subscribers) = sys.argv[1:12]
    size, count, rate, subscribers = int(size), int(count), float(rate), int(subscribers)
    rclpy.init()
    node = rclpy.create_node(name)
    qos = QoSProfile(depth=100,
                     reliability=ReliabilityPolicy[reliability.upper()],
                     durability=DurabilityPolicy[durability.upper()])
    if kind == "cloud":
        from sensor_msgs.msg import PointCloud2
        msg_type = PointCloud2
    else:
        from std_msgs.msg import String
        msg_type = String
    pub = node.create_publisher(msg_type, topic, qos)
    sent = 0
    def tick():
        global sent
        if sent >= count or not os.path.exists(go):
            return
        if sent == 0 and pub.get_subscription_count() < subscribers:
            return
        sent += 1
        if kind == "cloud":
            msg = PointCloud2()
            msg.header.stamp.sec = sent
            msg.height, msg.width, msg.point_step = 1, size, 1
            msg.row_step = size
            msg.data = os.urandom(size)
        else:
            msg = msg_type(data=f"{name}:{sent}")
        pub.publish(msg)
        if sent == count:
            open(done, "w").write(str(sent))
    node.create_timer(1.0 / rate, tick)
    rclpy.spin(node)
""")


class Publisher:
    """One PUBLISHER process of the run."""

    def __init__(self, coord: Coordinator, tmp: Path, topic: str, name: str, *,
                 kind: str = "string", size: int = 0, count: int = 100, rate: float = 50.0,
                 reliability: str = "reliable", durability: str = "volatile",
                 subscribers: int = 1) -> None:
        script = tmp / "publisher.py"
        script.write_text(PUBLISHER)
        self.name, self.count = name, count
        self.go, self.done = tmp / f"{name}.go", tmp / f"{name}.done"
        coord.spawn([PYTHON, str(script), topic, name, kind, str(size), str(count),
                     str(rate), reliability, durability, str(self.go), str(self.done),
                     str(subscribers)])
        coord.wait_for([f"/{name}"], 60)
        wait_until(lambda: any(p["node"] == f"/{name}" for p in coord.graph.publishers(topic)),
                   30, f"{name}'s publisher of {topic} on the graph")

    def start(self) -> None:
        self.go.touch()

    def wait_done(self, timeout: float = 60.0) -> None:
        wait_until(self.done.exists, timeout, f"{self.name} to publish {self.count} messages")


def read_stream(path: Path) -> dict[str, int]:
    """Messages per topic, read with mcap's streaming reader (no summary, no index)."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    counts: dict[str, int] = {}
    with open(path, "rb") as fh:
        for record in StreamReader(fh).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                topic = topics[record.channel_id]
                counts[topic] = counts.get(topic, 0) + 1
    return counts


def file_counts(path: Path) -> dict[str, int]:
    """Messages per topic according to the file's summary statistics."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None, f"{path} not finished"
    channels = summary.channels
    return {channels[cid].topic: n
            for cid, n in summary.statistics.channel_message_counts.items()}


# ---------------------------------------------------------------------- one writer per file


HOLDER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from faultplane import Coordinator, mcap_capture
    path, ready, release = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    with Coordinator() as coord, mcap_capture(path, topics=[]) as cap:
        ready.touch()
        deadline = time.monotonic() + 120
        while not release.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
    print("FINISHED", cap.finished, cap.error)
""")


def test_a_second_capture_to_the_same_path_is_refused_at_entry(
        faultplane: Coordinator, tmp_path: Path) -> None:
    pub = Publisher(faultplane, tmp_path, "/same_chatter", "same_talker", count=60)
    path = tmp_path / "same.mcap"
    link = tmp_path / "link.mcap"
    with mcap_capture(path, topics=["/same_chatter"]) as first:
        pub.start()
        assert first.wait_for("/same_chatter", 10, 30)
        # The same file, by its name, through a symbolic link, and by a relative name.
        link.symlink_to(path)
        for spelling in (path, link, Path(os.path.relpath(path))):
            with pytest.raises(CaptureError, match="already being written") as refused:
                with mcap_capture(spelling, topics=[]):
                    pytest.fail("the second capture was entered")
            assert str(spelling) in str(refused.value)
            assert str(first.path) in str(refused.value)  # it names the writer
        pub.wait_done()
        assert first.wait_for("/same_chatter", pub.count, 30)
    assert first.finished and first.error is None
    data = read_mcap(path)
    assert [r.data.data for r in data.messages["/same_chatter"]] == \
        [f"same_talker:{n}" for n in range(1, pub.count + 1)]
    assert read_stream(path)["/same_chatter"] == pub.count
    assert len(read_rosbags(path, "/same_chatter")) == pub.count
    # Once the first is finished, the path may be written again (a new capture).
    with mcap_capture(path, topics=[]) as again:
        pass
    assert again.finished and read_mcap(path).events[0]["path"] == str(path)


def test_a_capture_to_a_path_another_process_writes_is_refused(
        faultplane: Coordinator, tmp_path: Path) -> None:
    path, ready, release = tmp_path / "shared.mcap", tmp_path / "ready", tmp_path / "release"
    script = tmp_path / "scripts" / "holder.py"  # not beside the fixture's faultplane/
    script.parent.mkdir()
    script.write_text(HOLDER)
    env = {k: v for k, v in os.environ.items() if not k.startswith("FAULTPLANE")}
    holder = subprocess.Popen([PYTHON, str(script), str(path), str(ready), str(release)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              cwd=ROOT, env=env)
    try:
        wait_until(lambda: ready.exists() or holder.poll() is not None, 90,
                   "the other process to open its capture")
        assert holder.poll() is None, holder.communicate()
        with pytest.raises(CaptureError, match="another process"):
            with mcap_capture(path, topics=[]):
                pytest.fail("the second capture was entered")
        release.touch()
        out, err = holder.communicate(timeout=60)
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
    assert holder.returncode == 0, err
    assert "FINISHED True None" in out, out + err
    data = read_mcap(path)
    assert [e["event"] for e in data.events][:1] == ["capture_started"]
    assert data.events[-1]["event"] == "capture_stopped"
    assert read_stream(path)[EVENTS_TOPIC] == len(data.events)
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        assert reader.message_count == len(data.events)


# ---------------------------------------------------------------------- every publisher


@pytest.mark.parametrize(("first_qos", "joining_qos"), [
    (("reliable", "volatile"), ("best_effort", "volatile")),
    (("reliable", "transient_local"), ("reliable", "volatile")),
    # The relaxed subscription is latched too: the stored history must not come twice.
    (("reliable", "transient_local"), ("best_effort", "transient_local")),
], ids=["best_effort_joins_reliable", "volatile_joins_transient_local",
        "best_effort_joins_latched"])
def test_a_publisher_joining_with_incompatible_qos_is_recorded(
        faultplane: Coordinator, tmp_path: Path, first_qos: tuple[str, str],
        joining_qos: tuple[str, str]) -> None:
    topic = "/qos_chatter"
    # Still publishing while the recorder changes its subscription (6 s).
    first = Publisher(faultplane, tmp_path, topic, "first_talker", count=600, rate=100.0,
                      reliability=first_qos[0], durability=first_qos[1])
    with mcap_capture(tmp_path / "qos.mcap", topics=[topic]) as cap:
        first.start()
        assert cap.wait_for(topic, 20, 30)
        started = of_kind(cap.events, "capture_topic")
        assert [(e["reliability"], e["durability"]) for e in started] == [first_qos]
        joining = Publisher(faultplane, tmp_path, topic, "joining_talker", count=100,
                            reliability=joining_qos[0], durability=joining_qos[1])
        # The joining publisher waits until the recorder's subscription matches it.
        joining.start()
        joining.wait_done()
        first.wait_done()
        assert cap.wait_for(topic, first.count + joining.count, 30), cap.counts
    data = read_mcap(cap.path)
    values = [r.data.data for r in data.messages[topic]]
    for pub in (first, joining):  # all of each, once each, in order
        mine = [v for v in values if v.startswith(pub.name + ":")]
        assert mine == [f"{pub.name}:{n}" for n in range(1, pub.count + 1)], pub.name
    assert len(values) == first.count + joining.count
    assert len(read_rosbags(cap.path, topic)) == len(values)
    # The first publisher keeps the subscription chosen for it; a second one, relaxed on
    # the conflicting policy, records the joining publisher.
    [mismatch] = of_kind(data.events, "capture_qos_mismatch")
    assert mismatch["topic"] == topic and mismatch["subscriptions"] == 2
    relaxed = ("best_effort" if joining_qos[0] == "best_effort" else first_qos[0],
               "volatile" if "volatile" in (first_qos[1], joining_qos[1])
               else "transient_local")
    assert (mismatch["reliability"], mismatch["durability"]) == relaxed
    assert not cap.skipped


# ---------------------------------------------------------------------- final counts


def test_capture_stopped_counts_are_the_counts_of_the_finished_file(
        faultplane: Coordinator, tmp_path: Path) -> None:
    topic, size = "/big_cloud", 8 * 1024 * 1024
    clouds = Publisher(faultplane, tmp_path, topic, "cloud_talker", kind="cloud",
                       size=size, count=40, rate=20.0)
    with mcap_capture(tmp_path / "clouds.mcap", topics=[topic]) as cap:
        clouds.start()
        # Leave while clouds are still arriving: the writer is behind the recorder.
        assert cap.wait_for(topic, 10, 60)
    stopped = cap.events[-1]
    assert stopped["event"] == "capture_stopped"
    in_file = file_counts(cap.path)
    assert stopped["counts"] == in_file == cap.counts
    data = read_mcap(cap.path)
    assert data.events[-1]["counts"] == in_file
    assert len(data.messages[topic]) == in_file[topic] >= 10
    assert len(data.events) == in_file[EVENTS_TOPIC]
    assert read_stream(cap.path) == in_file
    assert len(read_rosbags(cap.path, topic)) == in_file[topic]


# ---------------------------------------------------------------------- a full disk


# A run recording 256 KiB clouds uncompressed to a file that cannot grow past a point:
# with `limit` > 0 this process may not write files larger than `limit` bytes
# (RLIMIT_FSIZE: writes fail with EFBIG); with 0 the file is on a small full file system.
FULL_DISK = textwrap.dedent("""
    import logging, resource, signal, sys, time
    from pathlib import Path
    from faultplane import Coordinator, mcap_capture
    from faultplane.capture import CaptureError
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="LOG %(levelname)s %(name)s: %(message)s")
    path, publisher, tmp, limit = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3]), \\
        int(sys.argv[4])
    go, done = tmp / "filler.go", tmp / "filler.done"
    with Coordinator() as coord:
        coord.spawn([sys.executable, publisher, "/fill", "filler", "cloud", "262144", "400",
                     "50", "reliable", "volatile", str(go), str(done), "1"])
        coord.wait_for(["/filler"], 60)
        deadline = time.monotonic() + 30
        while not coord.graph.publishers("/fill") and time.monotonic() < deadline:
            time.sleep(0.02)
        if limit:
            # From here on this process (not its children, started already) cannot
            # write past `limit`; SIGXFSZ would kill it instead of failing the write.
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
        try:
            with mcap_capture(path, topics=["/fill"], compression="none") as cap:
                go.touch()
                deadline = time.monotonic() + 60
                while cap.error is None and time.monotonic() < deadline:
                    time.sleep(0.05)
                print("ERROR_SEEN", cap.error is not None, flush=True)
        except CaptureError as exc:
            print("CAPTURE_ERROR", exc, flush=True)
        print("FINISHED", cap.finished, "ERROR", cap.error, flush=True)
""")


@contextlib.contextmanager
def small_file_system(where: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted at ``where`` (needs root; skips otherwise)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    where.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs",
                              str(where)], capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=True)


@pytest.mark.parametrize("limit", ["file_size_limit", "full_file_system"])
def test_a_full_disk_is_one_clear_error(tmp_path: Path, limit: str) -> None:
    script, publisher = tmp_path / "full_disk.py", tmp_path / "publisher.py"
    script.write_text(FULL_DISK)
    publisher.write_text(PUBLISHER)
    with contextlib.ExitStack() as stack:
        if limit == "file_size_limit":
            path, size_limit, reason = tmp_path / "full.mcap", 3 * 1024 * 1024, \
                "File too large"
        else:
            disk = stack.enter_context(small_file_system(tmp_path / "disk", "3m"))
            path, size_limit, reason = disk / "full.mcap", 0, "No space left on device"
        env = {k: v for k, v in os.environ.items() if not k.startswith("FAULTPLANE")}
        result = subprocess.run([PYTHON, str(script), str(path), str(publisher),
                                 str(tmp_path), str(size_limit)], capture_output=True,
                                text=True, cwd=ROOT, env=env, timeout=240)
        assert path.stat().st_size <= 3 * 1024 * 1024
    out, err = result.stdout, result.stderr
    assert result.returncode == 0, out + err
    assert "ERROR_SEEN True" in out, out + err
    # The block did not raise: exit raises CaptureError, naming the file and the reason.
    raised = [line for line in out.splitlines() if line.startswith("CAPTURE_ERROR")]
    assert len(raised) == 1, out
    assert str(path) in raised[0] and reason in raised[0], raised
    finished = [line for line in out.splitlines() if line.startswith("FINISHED")]
    assert finished and finished[0].startswith("FINISHED False ERROR"), out
    assert reason in finished[0], finished
    # One condition, one log line: no traceback, one error from the capture.
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines()
              if line.startswith(("LOG ERROR", "LOG CRITICAL", "LOG WARNING"))
              and "faultplane.capture" in line]
    assert len(errors) == 1, "\n".join(errors) or err
    assert str(path) in errors[0] and reason in errors[0], errors
