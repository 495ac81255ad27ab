"""cdr_size: the serialized size of a message from its fields equals serialize_message's."""

from __future__ import annotations

from typing import Any

import pytest
from geometry_msgs.msg import Point32, Polygon, PoseStamped, PoseWithCovariance
from nav_msgs.msg import Odometry, Path
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image, Imu, LaserScan, PointCloud2, PointField
from std_msgs.msg import (
    Bool,
    Empty,
    Float64MultiArray,
    Header,
    Int8,
    MultiArrayDimension,
    MultiArrayLayout,
    String,
    UInt8MultiArray,
)

from faultplane_agent.cdr_size import cdr_size

MESSAGES: list[Any] = [
    String(), String(data="x" * 7), String(data="héllo wörld"), Bool(), Int8(), Empty(),
    Header(frame_id="ab"), LaserScan(ranges=[1.0] * 7),
    LaserScan(header=Header(frame_id="laser"), ranges=[1.0] * 720, intensities=[0.5] * 3),
    PointCloud2(fields=[PointField(name="x", offset=0, datatype=7, count=1)],
                data=bytes(range(13))),
    Float64MultiArray(), Float64MultiArray(data=[1.0, 2.0]),
    Float64MultiArray(layout=MultiArrayLayout(dim=[MultiArrayDimension(label="abc", size=2)]),
                      data=[1.0]),
    UInt8MultiArray(data=[1, 2, 3]), Imu(), Image(encoding="rgb8", data=bytes(30)),
    Odometry(child_frame_id="b"), Path(poses=[PoseStamped(header=Header(frame_id="m"))] * 3),
    PoseWithCovariance(), Polygon(points=[Point32()] * 3),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_cdr_size_is_the_serialized_length(msg: Any) -> None:
    assert cdr_size(msg) == len(serialize_message(msg))
