"""faultplane_agent: the part of faultplane that runs inside every node process.

It imports nothing heavy (no rclpy, zenoh, pytest, psutil or mcap) until started. The
bootstrap (``faultplane_agent/bootstrap/sitecustomize.py``) starts it from the
environment; the coordinator starts one in the test process with :func:`start`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from .runtime import Agent

__all__ = ["__version__", "bootstrap_dir", "current", "start", "stop"]


def bootstrap_dir() -> str:
    """The directory to prepend to a child's PYTHONPATH so its interpreter gets an agent."""
    import os

    return os.path.join(os.path.dirname(os.path.abspath(__file__)), "bootstrap")


def start(endpoint: str, session_id: str, secret: bytes, *, in_process: bool = False,
          tls: dict[str, Any] | None = None) -> Agent:
    """Start this process's agent (idempotent); ``tls``: Zenoh ``transport.link.tls``."""
    from .runtime import start as _start

    return _start(endpoint, session_id, secret, in_process=in_process, tls=tls)


def stop() -> None:
    """Stop this process's agent and restore everything it patched."""
    from .runtime import stop as _stop

    _stop()


def current() -> Agent | None:
    """This process's agent, or None."""
    from .runtime import current as _current

    return _current()
