"""Processes that host ROS nodes: node -> pid lookup, command-line remaps, exits, respawns.

This is the process side of :func:`faultplane.kill_node` and :func:`faultplane.pause_node`:

- :func:`node_names_from_cmdline` reads the node names a command line gives its process
  (``--ros-args -r __node:=NAME``, ``--remap``, node-specific ``old:__node:=NAME``,
  ``__ns:=``, the legacy bare ``__node:=``, and the executable name as a last resort).
- :func:`find_node_process` maps a fully-qualified node name to the one live process
  that hosts it: the agent registry first, then the coordinator's children, then a
  psutil scan of this host's processes (same ROS domain) whose command line names the
  node, then (no candidate here) the same scan on the host agents' hosts. More than one
  live process is an :class:`AmbiguousNodeError`, never a guess.
- :func:`wait_for_exit` waits for that process to exit (the coordinator's children are
  reaped by the launcher's supervisor; the test's own children are never reaped, so their
  owner keeps their exit status; foreign processes are polled with psutil, a zombie counts
  as exited).
- :class:`RespawnWatch` watches, after a kill, for a new process hosting the same node:
  a new agent, a new run of a spawned child, or a psutil hit. The ROS graph is never
  evidence of life (a SIGKILLed node stays listed for about 20 s, the DDS participant
  lease); it only confirms that the node is visible again when the new process has no
  agent: the node's Fast DDS GIDs name the new process (:func:`graph_pids`), or, when
  they cannot tell, the graph lists one more instance of the name than the fewest seen
  since the exit. A new process whose agent (or GIDs) says it hosts other nodes is not
  the node back.

- :func:`stop_process` / :func:`continue_process` (``pause_node``): SIGSTOP and wait
  until every thread is stopped, SIGCONT.

The package's modules: ``cmdline`` (command-line parsing), ``lookup`` (node -> process,
psutil scans, graph pids), ``exits`` (exit waiting), ``respawn`` (the respawn watch),
``stops`` (stop and continue), ``start_times`` (a process's start on ``time.time()``'s
clock).
"""

from __future__ import annotations

from .cmdline import CmdlineNames, Remap, executable_name, node_names_from_cmdline, ros_remaps
from .exits import ExitInfo, describe_state, wait_for_exit
from .lookup import (
    AmbiguousNodeError,
    CmdlineMatch,
    HostProcess,
    drop_ancestors,
    find_node_process,
    graph_pids,
    process_domain,
    scan_processes,
)
from .respawn import Respawn, RespawnWatch
from .stops import continue_if_stopped, continue_process, stop_process, threads_stopped

__all__ = [
    "AmbiguousNodeError", "CmdlineMatch", "CmdlineNames", "ExitInfo", "HostProcess", "Remap",
    "Respawn", "RespawnWatch", "continue_if_stopped", "continue_process", "describe_state",
    "drop_ancestors", "executable_name",
    "find_node_process", "graph_pids", "node_names_from_cmdline", "process_domain",
    "ros_remaps", "scan_processes", "stop_process", "threads_stopped", "wait_for_exit",
]
