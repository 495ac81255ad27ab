"""``faultplane capture info|cat|recover`` on captures recorded by real runs.

What the command prints is checked against what the mcap reader and mcap-ros2-support
read from the same file (``read_mcap``), never against the command's own reader.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest

from faultplane import Coordinator, corrupt_topic, drop_messages, kill_node, mcap_capture, shm
from faultplane.capture import EVENTS_TOPIC
from faultplane.capture_inspect import CaptureFileError, inspect_capture
from tests.helpers import PYTHON, ROOT, node_script, wait_until
from tests.system.test_capture import LASER, of_kind, read_mcap, read_rosbags

pytestmark = pytest.mark.system

if sys.platform != "linux":  # pragma: no cover
    pytest.skip("faultplane's system tests need Linux", allow_module_level=True)

FAULTPLANE = str(Path(PYTHON).parent / "faultplane")  # the venv's console script


def faultplane_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([FAULTPLANE, *args], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)


def json_lines(text: str) -> list[dict[str, Any]]:
    # strict JSON: NaN and Infinity would make json.loads call this
    def refuse(name: str) -> Any:
        raise AssertionError(f"{name} in a JSON line")
    return [json.loads(line, parse_constant=refuse) for line in text.splitlines()]


def nan_ranges(msg: Any) -> Any:
    msg.ranges = [float("nan")] * len(msg.ranges)
    return msg


def test_info_and_cat_show_what_a_real_run_recorded(faultplane: Coordinator,
                                                    tmp_path: Path) -> None:
    script = tmp_path / "laser.py"
    script.write_text(LASER)
    go, done = tmp_path / "laser.go", tmp_path / "laser.done"
    faultplane.spawn([PYTHON, str(script), str(go), str(done), "1000"])  # 100 Hz, 10 s
    victim = faultplane.spawn([PYTHON, node_script("talker.py"), "--rate", "20", "--topic",
                               "/i_chatter", "--name", "i_talker"], respawn=True,
                              respawn_delay=0.2)
    faultplane.wait_for(["/laser", "/i_talker"], 60)
    path = tmp_path / "run.mcap"
    with mcap_capture(path, topics=["/scan"]) as cap:
        go.touch()
        assert cap.wait_for("/scan", 5, 30)
        with corrupt_topic("/scan", nan_ranges) as corrupt:
            wait_until(lambda: corrupt.read_counters().mutated >= 5, 30, "5 NaN scans")
        with drop_messages("/scan", 0.5, seed=7) as drop:
            wait_until(lambda: drop.read_counters().seen >= 10, 30, "10 scans through the drop")
        with kill_node("/i_talker", expect_respawn=True) as killed:
            pass
    data = read_mcap(path)
    scans = data.messages["/scan"]

    # info --json: the summary, the metadata and the timeline, as the file has them
    result = faultplane_cli("capture", "info", str(path), "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["finished"] is True and info["damage"] is None
    assert info["profile"] == "ros2" and info["library"].startswith("faultplane/")
    channels = {c["topic"]: c for c in info["channels"]}
    assert set(channels) == {"/scan", EVENTS_TOPIC}
    assert channels["/scan"]["messages"] == len(scans)
    assert channels["/scan"]["schema"] == "sensor_msgs/msg/LaserScan"
    assert channels["/scan"]["schema_encoding"] == "ros2msg"
    assert channels[EVENTS_TOPIC]["messages"] == len(data.events)
    assert channels[EVENTS_TOPIC]["message_encoding"] == "cdr"
    assert channels[EVENTS_TOPIC]["schema"] == "faultplane_msgs/msg/FaultEvent"
    assert info["messages"] == len(scans) + len(data.events)
    stamps = [r.log_time for r in scans] + [int(e["time"] * 1e9) for e in data.events]
    assert (info["start_ns"], info["end_ns"]) == (min(stamps), max(stamps))
    assert info["metadata"] == data.metadata
    assert info["events"] == data.events

    # info: the timeline decoded, one line per event
    result = faultplane_cli("capture", "info", str(path))
    assert result.returncode == 0, result.stderr
    text = result.stdout
    assert f"{path}: " in text.splitlines()[0] and "finished" in text.splitlines()[0]
    assert "sensor_msgs/msg/LaserScan (ros2msg)" in text
    assert f"timeline ({len(data.events)} events on {EVENTS_TOPIC}):" in text
    lines = [line for line in text.splitlines() if " s  " in line]
    assert len(lines) == len(data.events)
    corrupt_off, drop_off = (e["counters"] for e in of_kind(data.events, "fault_removed"))
    dropped = f"dropped {drop_off['dropped']}, " if drop_off["dropped"] else ""
    for expected in ("corrupt /scan mutator=nan_ranges on_error=drop installed at the "
                     "publishers",
                     f"corrupt /scan mutator=nan_ranges on_error=drop removed: mutated "
                     f"{corrupt_off['mutated']}, seen {corrupt_off['seen']}",
                     "drop /scan rate=0.5 seed=7 installed at the publishers",
                     f"drop /scan rate=0.5 seed=7 removed: {dropped}seen {drop_off['seen']}",
                     f"kill /i_talker: SIGTERM to pid {killed.pid}",
                     f"/i_talker respawned: pid {killed.respawned_pid} (was {killed.pid})",
                     "capture stopped"):
        assert any(expected in line for line in lines), (expected, text)
    assert ["seeds", json.dumps(cap.seeds)] in [line.split() for line in text.splitlines()]
    assert victim.restarts >= 1

    # cat: every message decoded, strict JSON, in log time order
    result = faultplane_cli("capture", "cat", str(path), "--topic", "/scan")
    assert result.returncode == 0, result.stderr
    rows = json_lines(result.stdout)
    assert len(rows) == len(scans)
    nan_rows = 0
    for row, scan in zip(rows, scans, strict=True):
        assert row["topic"] == "/scan" and row["type"] == "sensor_msgs/msg/LaserScan"
        assert (row["log_time"], row["publish_time"]) == (scan.log_time, scan.publish_time)
        msg = row["message"]
        assert msg["header"]["frame_id"] == scan.data.header.frame_id == "laser"
        assert msg["header"]["stamp"] == {"sec": scan.data.header.stamp.sec,
                                          "nanosec": scan.data.header.stamp.nanosec}
        assert msg["intensities"] == list(scan.data.intensities)
        if all(math.isnan(r) for r in scan.data.ranges):
            assert msg["ranges"] == ["NaN"] * len(scan.data.ranges)
            nan_rows += 1
        else:
            assert msg["ranges"] == list(scan.data.ranges)
    assert nan_rows >= 5

    result = faultplane_cli("capture", "cat", str(path), "--topic", EVENTS_TOPIC)
    assert result.returncode == 0, result.stderr
    assert [row["message"] for row in json_lines(result.stdout)] == data.events

    result = faultplane_cli("capture", "cat", str(path), "--limit", "3")
    assert result.returncode == 0, result.stderr
    assert len(json_lines(result.stdout)) == 3
    result = faultplane_cli("capture", "cat", str(path))
    assert len(json_lines(result.stdout)) == info["messages"]
    result = faultplane_cli("capture", "cat", str(path), "--topic", "/nope")
    assert result.returncode == 2 and result.stderr == (
        f"faultplane: error: {path} has no channel /nope; its channels: "
        f"{EVENTS_TOPIC}, /scan\n") and not result.stdout


def test_bad_input_is_one_line_and_exit_status_2(tmp_path: Path) -> None:
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not a capture\n")
    cases = [
        (["capture", "info", str(tmp_path / "missing.mcap")], "no such capture file"),
        (["capture", "info", str(not_mcap)], "is not an MCAP file"),
        (["capture", "cat", str(not_mcap)], "is not an MCAP file"),
        (["capture", "cat", str(not_mcap), "--limit", "0"], "--limit must be at least 1"),
        (["capture", "recover", str(not_mcap), str(not_mcap)], "other than the input"),
        (["capture"], "capture needs an action"),
    ]
    for argv, message in cases:
        result = faultplane_cli(*argv)
        assert result.returncode == 2, (argv, result.stdout, result.stderr)
        assert result.stderr.startswith("faultplane: error: ") and message in result.stderr
        assert len(result.stderr.splitlines()) == 1 and "Traceback" not in result.stderr
    assert not (tmp_path / "missing.mcap").exists()


# A process that records a capture around a seeded drop and is SIGKILLed mid-block: its
# own publisher (no child process is left behind when it dies).
KILLED_RECORDER = textwrap.dedent("""
    import sys, time
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import String
    import faultplane

    path, run_dir = sys.argv[1], sys.argv[2]
    coord = faultplane.Coordinator(run_dir=run_dir).start()
    context = Context()
    rclpy.init(context=context, domain_id=coord.domain_id)
    node = rclpy.create_node("crash_talker", context=context)
    pub = node.create_publisher(String, "/crash_chatter", 100)
    coord.wait_for(["/crash_talker"], timeout=60)
    with faultplane.mcap_capture(path, topics=["/crash_chatter"]) as cap, \\
            faultplane.drop_messages("/crash_chatter", 0.2, seed=5):
        n = 0
        while True:  # until SIGKILLed
            n += 1
            pub.publish(String(data=str(n)))
            time.sleep(0.005)
""")


def test_recover_a_capture_whose_process_was_killed(tmp_path: Path) -> None:
    script = tmp_path / "recorder.py"
    script.write_text(KILLED_RECORDER)
    path, recovered = tmp_path / "killed.mcap", tmp_path / "recovered.mcap"
    segments_before = shm.snapshot()
    log = open(tmp_path / "recorder.log", "w")  # noqa: SIM115
    recorder = subprocess.Popen([PYTHON, str(script), str(path), str(tmp_path / "run")],
                                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    try:
        # The capture flushes a chunk every second: wait until a reader of the live file
        # sees 100 messages, and what it read is on disk, then kill the recorder.
        def readable() -> int:
            try:
                channel = inspect_capture(path).channel("/crash_chatter")
            except CaptureFileError:  # not there yet, or not even its magic written
                return 0
            return channel.messages if channel is not None else 0

        wait_until(lambda: readable() >= 100 or recorder.poll() is not None, 90,
                   "100 recorded messages in the live capture file")
        assert recorder.poll() is None, (tmp_path / "recorder.log").read_text()[-3000:]
        recorder.kill()
        recorder.wait(30)
        readable_at_kill = readable()
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait(30)
        log.close()
        shm.remove_zombie_segments(shm.snapshot() - segments_before)
    assert readable_at_kill >= 100

    result = faultplane_cli("capture", "info", str(path), "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["finished"] is False and info["damage"]
    assert 0 < info["readable_bytes"] <= info["size"] == path.stat().st_size
    counts = {c["topic"]: c["messages"] for c in info["channels"]}
    assert counts["/crash_chatter"] == readable_at_kill
    kinds = [e["event"] for e in info["events"]]
    assert kinds[0] == "capture_started" and "capture_stopped" not in kinds
    installed = of_kind(info["events"], "fault_installed")
    assert len(installed) == 1 and installed[0]["seed"] == 5
    assert "faultplane" not in info["metadata"]  # written when a capture finishes
    text = faultplane_cli("capture", "info", str(path)).stdout
    assert "NOT finished" in text and "faultplane capture recover" in text

    result = faultplane_cli("capture", "cat", str(path), "--topic", "/crash_chatter")
    assert result.returncode == 0, result.stderr
    numbers = [int(row["message"]["data"]) for row in json_lines(result.stdout)]
    assert len(numbers) == readable_at_kill
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    assert "is not finished" in result.stderr

    result = faultplane_cli("capture", "recover", str(path), str(recovered))
    assert result.returncode == 0, result.stderr
    assert f"recovered {info['messages']} messages" in result.stdout
    data = read_mcap(recovered)  # needs the summary: the copy is a finished file
    assert [int(r.data.data) for r in data.messages["/crash_chatter"]] == numbers
    assert data.events == info["events"]
    recovery = data.metadata["faultplane_recovery"]
    assert recovery["source"] == str(path) and recovery["damage"] == info["damage"]
    assert recovery["readable_bytes"] == str(info["readable_bytes"])
    assert data.schemas["/crash_chatter"].name == "std_msgs/msg/String"
    assert [m.data for m in read_rosbags(recovered, "/crash_chatter")] == \
        [str(n) for n in numbers]

    again = faultplane_cli("capture", "recover", str(path), str(recovered))
    assert again.returncode == 2 and "exists" in again.stderr
    assert read_mcap(recovered).messages["/crash_chatter"]  # left as it was
