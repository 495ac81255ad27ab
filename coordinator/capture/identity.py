"""What a run was made of, for its capture's ``faultplane`` metadata (the report's
*identity*): the versions of Python, rclpy and Zenoh, and the git commit of the project
under test (the working directory's repository), when there is one."""

from __future__ import annotations

import functools
import importlib.metadata
import logging
import platform
import subprocess

log = logging.getLogger("faultplane.capture")

GIT_TIMEOUT_S = 2.0


def _version(*distributions: str) -> str:
    for name in distributions:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return ""  # e.g. rclpy from a sourced ROS install, which has no package metadata


@functools.cache
def _versions() -> dict[str, str]:
    return {
        "python_version": platform.python_version(),
        "rclpy_version": _version("rclpy", "ros-jazzy-rclpy"),
        "zenoh_version": _version("eclipse-zenoh"),
    }


def git_commit() -> str:
    """The working directory's git commit (``HEAD``), ``+dirty`` if it has uncommitted
    changes to tracked files; "" outside a repository or without git."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=GIT_TIMEOUT_S, check=False)
        if head.returncode != 0:
            return ""
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--"], capture_output=True,
                               timeout=GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.SubprocessError):
        log.debug("faultplane capture: no git commit", exc_info=True)
        return ""
    return head.stdout.strip() + ("+dirty" if dirty.returncode == 1 else "")


def run_identity() -> dict[str, str]:
    """``python_version``, ``rclpy_version``, ``zenoh_version``, ``git_commit``."""
    return {**_versions(), "git_commit": git_commit()}
