"""Exceptions of the faultplane API (besides ValueError/TypeError for bad arguments)."""

from __future__ import annotations

from faultplane_agent.rules import FaultLimitError, MutatorError

__all__ = ["BarrierTimeout", "ChildExitedError", "FaultInstallError", "FaultLimitError",
           "MutatorError", "RemoteMutatorError"]


class BarrierTimeout(TimeoutError):
    """Some agents did not acknowledge an install or removal in time."""

    def __init__(self, message: str, missing: list[str]) -> None:
        super().__init__(message)
        self.missing = missing


class ChildExitedError(RuntimeError):
    """A child exited with an error before the nodes a wait was for came up.

    ``child`` is the :class:`ChildProcess`, ``returncode`` its exit code (negative: the
    signal that ended it); the message has its log tail.
    """

    def __init__(self, message: str, child: object, returncode: int) -> None:
        super().__init__(message)
        self.child = child
        self.returncode = returncode


class FaultInstallError(RuntimeError):
    """An agent refused to install a fault; nothing was left installed."""


class RemoteMutatorError(RuntimeError):
    """A corrupt_topic mutator raised inside a node process.

    ``remote_traceback`` is the traceback as the agent formatted it; ``pid`` the process.
    """

    def __init__(self, message: str, remote_traceback: str, pid: int) -> None:
        super().__init__(f"{message}\n--- remote traceback (pid {pid}) ---\n{remote_traceback}")
        self.remote_traceback = remote_traceback
        self.pid = pid
