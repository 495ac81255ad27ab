"""Swapping a subscription's callback while rclpy has a message half taken.

rclpy's executor reads a subscription's callback type when it takes a message
(``(msg,)`` for a one-argument callback, ``(msg, info)`` otherwise) and reads its
callback only when it runs it. A fault installed or removed at subscriber placement
swaps the callback in between: before, the wrapper was then called without the info
(``faulted() missing 'info'``, seen in the fuzz test) and, at removal, the user's
one-argument callback with two arguments (a TypeError inside the node).
"""

from __future__ import annotations

import json
import subprocess
import textwrap
from pathlib import Path

import pytest

from tests.helpers import PYTHON

pytestmark = pytest.mark.system

SWAP = textwrap.dedent("""
    import asyncio, json, sys, time
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String
    from faultplane_agent.registry import SubscriptionEntry
    from faultplane_agent.topic_chain import TopicChain, wrap_subscription
    import weakref

    rclpy.init()
    node = rclpy.create_node("swap_node")
    got = []
    sub = node.create_subscription(String, "/swap", lambda msg: got.append(msg.data), 10)
    pub = node.create_publisher(String, "/swap", 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    entry = SubscriptionEntry("/swap_node", "/swap", "std_msgs/msg/String", 0, weakref.ref(sub))
    chain = TopicChain("/swap", "subscriber", events=lambda event: None)

    def take(data):
        pub.publish(String(data=data))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            run = executor._take_subscription(sub)
            if run is not None:
                return run
            time.sleep(0.01)
        raise SystemExit("no message to take")

    errors = []
    def run(coroutine_fn):
        try:
            asyncio.run(coroutine_fn())
        except Exception as exc:
            errors.append(f"{type(exc).__name__}: {exc}")

    run_installed = take("taken before the install")   # taken as (msg,)
    wrapped = wrap_subscription(sub, entry, chain, node)
    run(run_installed)
    run_removed = take("taken before the removal")     # taken as (msg, info)
    wrapped.restore()
    run(run_removed)
    executor.spin_once(timeout_sec=1.0)                 # the restore's last step
    json.dump({"errors": errors, "got": got, "restored": sub.callback is wrapped.original},
              open(sys.argv[1], "w"))
""")


def test_a_message_taken_across_a_callback_swap_reaches_the_callback(tmp_path: Path) -> None:
    script, out = tmp_path / "swap.py", tmp_path / "swap.json"
    script.write_text(SWAP)
    result = subprocess.run([PYTHON, str(script), str(out)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert report["errors"] == [], f"a swap broke a half-taken message: {report['errors']}"
    assert report["got"] == ["taken before the install", "taken before the removal"]
    assert report["restored"], "the original callback is not back after the executor ran"
