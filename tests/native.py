"""The C test nodes (native/nodes/*.c), compiled once per test session with the system compiler."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from faultplane_agent import native
from tests.helpers import ROOT, wait_until

C_NODES = ROOT / "native" / "nodes"


# The message packages each C node uses (their C type support is linked).
LIBRARIES = {"scan_talker": ("sensor_msgs", "std_msgs", "builtin_interfaces"),
             "scan_listener": ("sensor_msgs", "std_msgs", "builtin_interfaces"),
             "service_server": ("test_msgs",), "service_client": ("test_msgs",),
             "talking_server": ("test_msgs", "std_msgs")}


def c_node(name: str, build_dir: Path) -> str:
    """The path of C node ``name`` (``talker``, ``listener``, ``scan_talker``,
    ``scan_listener``, ``service_server``, ``service_client``, ``talking_server``), compiled
    into ``build_dir``."""
    output = build_dir / name
    if not output.exists():
        native.compile_c_node(C_NODES / f"{name}.c", output,
                              LIBRARIES.get(name, ("std_msgs",)))
    return str(output)


def require_native_layer() -> None:
    """Skip (saying why) where rmw_faultplane is not built."""
    try:
        native.library_path()
    except native.NativeLayerError as exc:
        pytest.skip(str(exc))


def wait_for_publisher(coord: Any, node: str, topic: str, count: int = 1) -> None:
    """Until the agents hosting ``node`` report ``count`` of its publishers on ``topic``.

    A node is up before its publishers, and a fault's placement is decided on the
    publishers reported: an install waits for a hosted node's unannounced publisher at
    most 0.5 s (``FaultSet``), so a test that needs the publisher placement from the
    first message waits for the announcement here, without that bound."""
    coord.wait_for([node])
    wait_until(lambda: sum(p["topic"] == topic for a in coord.agents() if node in a.nodes
                           for p in a.publishers) >= count, 30,
               f"{count} publisher(s) of {node} on {topic} reported by its agent")
