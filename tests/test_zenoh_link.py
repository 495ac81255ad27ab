"""Pure logic of the Zenoh plumbing and the agent directory (no sessions)."""

from __future__ import annotations

import os

from faultplane.control import AgentInfo
from faultplane_agent import zenoh_link


def test_runtime_environment_gives_one_worker_unless_chosen_or_zenoh_middleware() -> None:
    assert zenoh_link.runtime_environment({}) == {
        "ZENOH_RUNTIME": zenoh_link.ONE_WORKER_RUNTIME}
    assert zenoh_link.runtime_environment({"ZENOH_RUNTIME": "(app: (worker_threads: 3))"}) == {}
    assert zenoh_link.runtime_environment({"RMW_IMPLEMENTATION": "rmw_zenoh_cpp"}) == {}
    assert zenoh_link.runtime_environment({"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}) != {}


def test_one_worker_runtime_restores_the_environment() -> None:
    before = os.environ.get("ZENOH_RUNTIME")
    with zenoh_link.one_worker_runtime():
        assert os.environ.get("ZENOH_RUNTIME") == (before or zenoh_link.ONE_WORKER_RUNTIME)
    assert os.environ.get("ZENOH_RUNTIME") == before


def test_agent_directory_keeps_the_newest_fault_description() -> None:
    info = AgentInfo("a1")
    ack = {"faults": [{"fault_id": "f1"}], "faults_revision": 3}
    info.update_faults(ack)
    # A state publication computed before the command arrives after its ack: ignored.
    info.update({"pid": 7, "nodes": ["/n"], "faults": [], "faults_revision": 2})
    assert info.faults == [{"fault_id": "f1"}] and info.pid == 7
    info.update({"faults": [], "faults_revision": 4})
    assert info.faults == [] and info.faults_revision == 4
    info.update_faults({"ok": False})  # a refusal describes nothing
    assert info.faults_revision == 4
