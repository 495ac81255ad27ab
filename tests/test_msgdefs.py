"""The ros2msg definitions faultplane writes into MCAP schemas (no graph needed)."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from faultplane import msgdefs
from faultplane.msgdefs import (
    SEPARATOR,
    DefinitionNotFound,
    dependencies,
    message_definition,
    schema_name,
    split_type,
)

SHARE = Path(sys.prefix) / "share"
INSTALLED = sorted(f"{p.parent.parent.name}/msg/{p.stem}" for p in SHARE.glob("*/msg/*.msg"))


@pytest.fixture(autouse=True)
def _fresh_cache(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv("AMENT_PREFIX_PATH", sys.prefix)
    msgdefs.clear_cache()
    yield
    msgdefs.clear_cache()


def _blocks(definition: str) -> list[str]:
    """The ``MSG:`` names of a concatenated definition, in order."""
    return [line[len("MSG: "):] for line in definition.splitlines() if line.startswith("MSG: ")]


def test_a_message_without_dependencies_is_its_file() -> None:
    text = (SHARE / "std_msgs" / "msg" / "String.msg").read_text()
    assert message_definition("std_msgs/msg/String") == text
    assert message_definition("std_msgs/String") == text


def test_dependencies_are_appended_depth_first_sorted_each_once() -> None:
    definition = message_definition("sensor_msgs/msg/Imu")
    assert _blocks(definition) == ["geometry_msgs/Quaternion", "geometry_msgs/Vector3",
                                   "std_msgs/Header", "builtin_interfaces/Time"]
    assert definition.startswith((SHARE / "sensor_msgs/msg/Imu.msg").read_text())
    for block in definition.split(SEPARATOR + "\n")[1:]:
        header, _, body = block.partition("\n")
        package, name = header[len("MSG: "):].split("/")
        assert body.rstrip("\n") == (SHARE / package / "msg" / f"{name}.msg").read_text() \
            .rstrip("\n")


def test_relative_names_resolve_in_the_own_package() -> None:
    assert _blocks(message_definition("sensor_msgs/msg/PointCloud2")) == [
        "sensor_msgs/PointField", "std_msgs/Header", "builtin_interfaces/Time"]


def test_nested_types_recurse() -> None:
    blocks = _blocks(message_definition("nav_msgs/msg/Odometry"))
    assert blocks[0] == "geometry_msgs/PoseWithCovariance"
    assert set(blocks) == {"geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose",
                           "geometry_msgs/Point", "geometry_msgs/Quaternion",
                           "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist",
                           "geometry_msgs/Vector3", "std_msgs/Header",
                           "builtin_interfaces/Time"}
    assert len(blocks) == len(set(blocks))


def test_dependency_parsing() -> None:
    text = "\n".join([
        "# std_msgs/Header in a comment is no field",
        "std_msgs/Header header  # trailing comment with geometry_msgs/Point",
        "uint8 CONSTANT=3",
        "string<=10 bounded",
        "string NAME=\"a#b/c d\"",
        "Foo[] relative",
        "geometry_msgs/msg/Point[<=4] bounded_points",
        "float64[36] covariance",
        "  int32 indented",
        "",
    ])
    assert dependencies("pkg", text) == ["geometry_msgs/Point", "pkg/Foo", "std_msgs/Header"]


@pytest.mark.parametrize("name", ["String", "std_msgs/msg/", "a/b/c/d", "a/srv/B", ""])
def test_bad_type_names(name: str) -> None:
    with pytest.raises(ValueError):
        split_type(name)


def test_a_missing_type_names_the_file() -> None:
    with pytest.raises(DefinitionNotFound, match=r"NoSuch\.msg"):
        message_definition("std_msgs/msg/NoSuch")
    with pytest.raises(DefinitionNotFound, match="no_such_pkg"):
        message_definition("no_such_pkg/msg/X")


def test_without_ament_prefix_path_the_environment_prefix_is_used(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("AMENT_PREFIX_PATH")
    msgdefs.clear_cache()
    assert _blocks(message_definition("geometry_msgs/msg/PoseStamped"))[0] == \
        "geometry_msgs/Pose"


def test_schema_name_is_the_ros2_name() -> None:
    assert schema_name("std_msgs/String") == "std_msgs/msg/String"


def test_every_installed_message_parses_with_both_readers() -> None:
    """mcap-ros2-support's parser and rosbags' parser accept every definition, and
    rosbags finds the very fields its own Jazzy type store has."""
    from mcap_ros2._dynamic import generate_dynamic
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    jazzy = get_typestore(Stores.ROS2_JAZZY).fielddefs
    assert len(INSTALLED) > 100
    compared = 0
    for type_name in INSTALLED:
        definition = message_definition(type_name)
        assert type_name in generate_dynamic(type_name, definition)
        parsed = get_types_from_msg(definition, type_name)
        for name, fields in parsed.items():
            if name in jazzy:
                # rosbags' store gives constant-only types the IDL placeholder member
                expected = [f for f in jazzy[name][1]
                            if f[0] != "structure_needs_at_least_one_member"]
                assert fields == (jazzy[name][0], expected), name
                compared += 1
    assert compared > 100


def _filled(type_name: str) -> object:
    package, name = split_type(type_name)
    cls = getattr(importlib.import_module(f"{package}.msg"), name)
    msg = cls()
    if type_name == "sensor_msgs/msg/LaserScan":
        msg.header.frame_id = "laser"
        msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
        msg.angle_min, msg.ranges, msg.intensities = -1.5, [1.0, 2.5, 3.25], [7.0, 8.0, 9.0]
    elif type_name == "sensor_msgs/msg/PointCloud2":
        from sensor_msgs.msg import PointField

        msg.header.frame_id = "cloud"
        msg.height, msg.width, msg.point_step, msg.row_step = 1, 2, 4, 8
        msg.fields = [PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1)]
        msg.data = bytes(range(8))
    elif type_name == "nav_msgs/msg/Odometry":
        msg.child_frame_id = "base"
        msg.pose.pose.position.x = 1.5
        msg.pose.covariance = [float(i) for i in range(36)]
        msg.twist.twist.angular.z = -0.25
    elif type_name == "diagnostic_msgs/msg/DiagnosticArray":
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

        msg.status = [DiagnosticStatus(level=DiagnosticStatus.WARN, name="motor",
                                       values=[KeyValue(key="temp", value="80")])]
    return msg


@pytest.mark.parametrize("type_name", ["sensor_msgs/msg/LaserScan",
                                       "sensor_msgs/msg/PointCloud2",
                                       "nav_msgs/msg/Odometry",
                                       "diagnostic_msgs/msg/DiagnosticArray"])
def test_rclpy_cdr_decodes_with_the_definition(type_name: str) -> None:
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory
    from rclpy.serialization import serialize_message
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    msg = _filled(type_name)
    raw = serialize_message(msg)
    definition = message_definition(type_name)
    schema = Schema(id=1, name=schema_name(type_name), encoding="ros2msg",
                    data=definition.encode())
    decoder = DecoderFactory().decoder_for("cdr", schema)
    assert decoder is not None
    via_mcap = decoder(raw)
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(definition, type_name))
    via_rosbags = store.deserialize_cdr(raw, type_name)
    for decoded in (via_mcap, via_rosbags):
        assert decoded.header.frame_id == msg.header.frame_id  # type: ignore[attr-defined]
    if type_name == "sensor_msgs/msg/LaserScan":
        for decoded in (via_mcap, via_rosbags):
            assert list(decoded.ranges) == [1.0, 2.5, 3.25]
            assert decoded.header.stamp.nanosec == 345
    elif type_name == "sensor_msgs/msg/PointCloud2":
        for decoded in (via_mcap, via_rosbags):
            assert bytes(decoded.data) == bytes(range(8))
            assert decoded.fields[0].name == "x"
    elif type_name == "nav_msgs/msg/Odometry":
        for decoded in (via_mcap, via_rosbags):
            assert list(decoded.pose.covariance) == [float(i) for i in range(36)]
            assert decoded.twist.twist.angular.z == -0.25
    else:
        for decoded in (via_mcap, via_rosbags):
            assert decoded.status[0].values[0].value == "80"
