"""The rclpy.action patches: installed once however often ``install`` runs, and undone.

In a subprocess: the test process's own agent (of the ``faultplane`` fixture) must keep
its patches.
"""

from __future__ import annotations

import subprocess
import textwrap

from tests.helpers import PYTHON, ROOT

SCRIPT = textwrap.dedent("""
    import rclpy.action.client as client_module
    import rclpy.action.server as server_module
    import wrapt
    from faultplane_agent import patches

    PATCHED = [(server_module.ActionServer, "_execute_goal_request"),
               (server_module.ActionServer, "_send_result_response"),
               (server_module.ActionServer, "__init__"),
               (server_module.ServerGoalHandle, "publish_feedback"),
               (client_module.ActionClient, "send_goal_async"),
               (client_module.ActionClient, "execute")]
    originals = {(cls, name): cls.__dict__[name] for cls, name in PATCHED}

    class Observer:
        def __getattr__(self, name):
            return lambda *args: None

    patches.install(Observer())
    patches.install(Observer())  # again: nothing wrapped twice
    for cls, name in PATCHED:
        wrapper = cls.__dict__[name]
        assert isinstance(wrapper, wrapt.FunctionWrapper), (cls, name)
        assert wrapper.__wrapped__ is originals[(cls, name)], (cls, name, "wrapped twice")
    patches.uninstall()
    for cls, name in PATCHED:
        assert cls.__dict__[name] is originals[(cls, name)], (cls, name, "not restored")
    patches.install(Observer())  # and back, after an uninstall
    assert all(isinstance(cls.__dict__[name], wrapt.FunctionWrapper) for cls, name in PATCHED)
    print("ok")
""")


def test_action_patches_are_idempotent_and_undone() -> None:
    done = subprocess.run([PYTHON, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-3000:]
