"""faultplane_agent.field_edits without processes: the wire check, the shim's line form,
the editor on rclpy messages (arrays, sequences, nested fields)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import LaserScan

from faultplane_agent import field_edits


def test_the_shim_line_form_is_one_word_per_edit_list() -> None:
    edits = [{"path": "ranges", "op": "nan"},
             {"path": "pose.position.x", "op": "noise", "sigma": 0.5, "mean": 0.0},
             {"path": "header.frame_id", "op": "set", "value": "a b,c"},
             {"path": "range_max", "op": "set", "value": 7.5},
             {"path": "header.stamp.sec", "op": "set", "value": -3},
             {"path": "flag", "op": "set", "value": True}]
    assert field_edits.shim_word(edits) == (
        "ranges=nan,pose.position.x=noise:0.5:0.0,header.frame_id=s:6120622c63,"
        "range_max=f:7.5,header.stamp.sec=i:-3,flag=b:1")


@pytest.mark.parametrize(("edits", "says"), [
    ([], "non-empty"),
    ([{"path": "a", "op": "nan"}] * 2, "edited twice"),
    ([{"path": "a", "op": "zap"}], "unknown edit"),
    ([{"path": "a", "op": "noise", "sigma": -1.0, "mean": 0.0}], "sigma must be >= 0"),
    ([{"path": "a", "op": "noise", "sigma": math.nan, "mean": 0.0}], "finite number"),
    ([{"path": "a", "op": "set", "value": "x" * 300}], "at most 256"),
    ([{"path": "a", "op": "set", "value": "\n"}], "printable"),
    ([{"path": "a.", "op": "nan"}], "dotted path"),
    ([{"path": f"f{i}", "op": "nan"} for i in range(17)], "at most 16"),
])
def test_the_rulebook_refuses_malformed_edits(edits: list[dict[str, object]],
                                               says: str) -> None:
    with pytest.raises(ValueError, match=says):
        field_edits.check_wire(edits)


def test_the_editor_edits_nested_fields_sequences_and_fixed_arrays() -> None:
    editor = field_edits.FieldEditor(
        [{"path": "pose.position.x", "op": "noise", "sigma": 1.0, "mean": 10.0},
         {"path": "header.frame_id", "op": "set", "value": "map"}], 3, "/pose")
    pose = PoseStamped()
    key = editor.published_key("/n#0", 1)
    editor.apply(pose, key)
    assert pose.header.frame_id == "map"
    assert pose.pose.position.x == 10.0 + field_edits.gaussian(key, "pose.position.x", 0)
    scan = LaserScan()
    scan.ranges = [1.0, 2.0]
    field_edits.FieldEditor([{"path": "ranges", "op": "set", "value": 4}], 3, "/s").apply(
        scan, 0)
    assert list(scan.ranges) == [4.0, 4.0]
    from sensor_msgs.msg import Imu
    imu = Imu()  # orientation_covariance: a fixed float64[9] (numpy)
    field_edits.FieldEditor([{"path": "orientation_covariance", "op": "nan"}], 3,
                            "/imu").apply(imu, 0)
    assert np.isnan(imu.orientation_covariance).all()
