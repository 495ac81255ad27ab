"""The Foxglove layout shipped for the example robot (examples/robot/foxglove_layout.json):
every panel it arranges is configured, and every message path it plots names a topic
the robot publishes (or the timeline, or its own script's output) and a field that the
topic's type has, as the definition a capture embeds says. (Foxglove itself is not run:
it is a web application, not a package this machine installs.)"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from faultplane.capture import EVENT_MSG_DEFINITION, EVENT_MSG_TYPE, EVENTS_TOPIC
from faultplane.msgdefs import message_definition

ROBOT = Path(__file__).resolve().parents[1] / "examples" / "robot"
LAYOUT = ROBOT / "foxglove_layout.json"
PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
              "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"}


def robot_topics() -> dict[str, str]:
    """topic -> type of every publisher in the robot's nodes, read from their code."""
    topics: dict[str, str] = {}
    for source in ROBOT.glob("*.py"):
        text = source.read_text()
        imports = dict(re.findall(r"from (\w+)\.msg import ([\w, ]+)", text))
        packages = {name.strip(): pkg for pkg, names in imports.items()
                    for name in names.split(",")}
        for cls, topic in re.findall(r'create_publisher\((\w+), "(/[^"]+)"', text):
            topics[topic] = f"{packages[cls]}/msg/{cls}"
    return topics


def sections(definition: str) -> dict[str, dict[str, str]]:
    """type -> {field: field type} of a concatenated definition (first: the main one)."""
    out: dict[str, dict[str, str]] = {}
    current = ""
    for raw in definition.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line or set(line) == {"="}:
            continue
        if line.startswith("MSG: "):
            current = line[5:].replace("/msg/", "/")
            continue
        kind, name = line.split()[:2]
        if "=" in name:  # a constant
            continue
        out.setdefault(current, {})[name] = kind
    return out


def resolve(definition: str, path: list[str]) -> str:
    """The type of the field ``path`` (e.g. linear.x) in ``definition``'s message."""
    types = sections(definition)
    fields = types[""]
    kind = ""
    for name in path:
        assert name in fields, f"no field {name} (fields: {sorted(fields)})"
        kind = fields[name].split("[")[0]
        if kind in PRIMITIVES:
            fields = {}
            continue
        package = next(k for k in types if k.endswith("/" + kind.rsplit("/", 1)[-1]))
        fields = types[package]
    return kind


def message_paths(config: dict[str, Any]) -> list[str]:
    found: list[str] = []
    for panel in config["configById"].values():
        found += [p["value"] for p in panel.get("paths", [])]
        if "topicPath" in panel:
            found.append(panel["topicPath"])
    return found


def panels(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    return panels(node["first"]) + panels(node["second"])


def test_every_panel_of_the_layout_is_configured_and_every_script_is_there() -> None:
    config = json.loads(LAYOUT.read_text())
    assert sorted(panels(config["layout"])) == sorted(config["configById"])
    for panel_id, panel in config["configById"].items():
        if panel_id.startswith("NodePlayground!"):
            assert panel["selectedNodeId"] in config["userNodes"]
    kinds = {panel_id.split("!")[0] for panel_id in config["configById"]}
    assert {"Plot", "StateTransitions", "RawMessages"} <= kinds


def test_every_path_names_a_robot_topic_and_a_field_of_its_type() -> None:
    config = json.loads(LAYOUT.read_text())
    topics = robot_topics()
    assert topics["/scan"] == "sensor_msgs/msg/LaserScan"
    assert topics["/cmd_vel"] == "geometry_msgs/msg/Twist"
    scripts = {}
    for script in config["userNodes"].values():
        source = script["sourceCode"]
        output = re.search(r'export const output = "([^"]+)"', source)
        inputs = re.search(r"export const inputs = \[([^\]]*)\]", source)
        assert output and inputs, script["name"]
        assert set(re.findall(r'"([^"]+)"', inputs.group(1))) <= set(topics)
        fields = re.search(r"type Output = \{([^}]*)\}", source)
        assert fields, script["name"]
        scripts[output.group(1)] = set(re.findall(r"(\w+):", fields.group(1)))
    paths = message_paths(config)
    assert {"/studio_script/scan_rate.rate", "/cmd_vel.linear.x", f"{EVENTS_TOPIC}.event",
            EVENTS_TOPIC} <= set(paths)
    for path in paths:
        topic = next((t for t in [*topics, EVENTS_TOPIC, *scripts]
                      if path == t or path.startswith(t + ".")), None)
        assert topic is not None, f"{path}: no such topic"
        fields = path[len(topic) + 1:].split(".") if path != topic else []
        if topic in scripts:
            assert fields and fields[0] in scripts[topic], path
        elif fields:
            definition = EVENT_MSG_DEFINITION if topic == EVENTS_TOPIC else \
                message_definition(topics[topic])
            assert resolve(definition, fields) in PRIMITIVES, path
    assert EVENT_MSG_TYPE == "faultplane_msgs/msg/FaultEvent"
