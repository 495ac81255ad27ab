"""The example robot graph as a launch description, and how to read its /cmd_vel.

``robot_graph()`` lists the processes (as ``faultplane.NodeProcess``); the driver is
respawned by the launcher, like launch_ros ``Node(respawn=True)``. ``moving`` and
``stopped`` are predicates on /cmd_vel messages for ``faultplane.reaction`` /
``recovery``; ``observe`` and ``moving_fraction`` read a ``faultplane.watch`` of it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from faultplane import NodeProcess, TopicWatch

HERE = Path(__file__).resolve().parent
PY = sys.executable

DRIVER = "/lidar_driver"
NODES = [DRIVER, "/odometry", "/controller", "/safety_watchdog"]

# The robot's requirement after a respawn of the driver: moving again within this many
# seconds of the kill block's exit. Fast DDS discovery of the new driver by the controller
# and the watchdog takes up to about 3.6 s here (its peers may answer only with their next
# periodic announcement, every 3 s; docs/kill_node.md).
RECOVERY_AFTER_RESPAWN_S = 5.0


def robot_graph(obstacle: float = 1000.0, respawn_delay: float = 0.5) -> list[NodeProcess]:
    """The four processes of the robot; ``obstacle`` metres to the wall ahead."""
    return [
        NodeProcess([PY, str(HERE / "lidar_driver.py"), "--obstacle", str(obstacle)],
                    name="lidar_driver", nodes=[DRIVER], respawn=True,
                    respawn_delay=respawn_delay),
        NodeProcess([PY, str(HERE / "odometry.py")], name="odometry", nodes=["/odometry"]),
        NodeProcess([PY, str(HERE / "controller.py")], name="controller",
                    nodes=["/controller"]),
        NodeProcess([PY, str(HERE / "safety_watchdog.py")], name="safety_watchdog",
                    nodes=["/safety_watchdog"]),
    ]


def moving(cmd: Any) -> bool:
    """A /cmd_vel message commanding the robot forward."""
    return bool(cmd.linear.x > 0.0)


def stopped(cmd: Any) -> bool:
    """A /cmd_vel message commanding a stop."""
    return bool(cmd.linear.x == 0.0)


def observe(watch: TopicWatch, seconds: float) -> tuple[float, float]:
    """Let the robot run ``seconds`` (until a message after that arrived); the window's
    (start, end) as unix times, the watches' clock."""
    start = time.time()
    watch.first(after=start + seconds, timeout=seconds + 5.0)
    return start, start + seconds


def moving_fraction(cmd_vel: TopicWatch, start: float, end: float) -> float:
    """The share of /cmd_vel messages in [start, end] that command the robot forward."""
    window = cmd_vel.all(None, start, end)
    return len([s for s in window if moving(s.message)]) / len(window) if window else 0.0
