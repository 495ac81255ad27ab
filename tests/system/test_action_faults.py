"""reject_goals, abort_goals, drop_feedback, delay_results across real action processes.

Servers (examples/nodes/action_server.py) and clients (action_client.py) are plain rclpy
nodes on test_msgs/action/Fibonacci, each in its own process. Each test runs at the
server (it has an agent) and at the clients (a server without an agent).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from faultplane import (
    Coordinator,
    FaultLimitError,
    UnknownActionError,
    abort_goals,
    delay_results,
    drop_feedback,
    drop_requests,
    reject_goals,
)
from faultplane_agent.seeded import SeededChoice
from faultplane_agent.service_chain import request_key
from tests.helpers import PYTHON, node_script, wait_until
from tests.system.coordinator_sigkill import restored_after_sigkill
from tests.system.test_reliability import assert_nothing_installed

pytestmark = pytest.mark.system

SUCCEEDED, ABORTED = 4, 6
PLACEMENTS = pytest.mark.parametrize("server_agent", [True, False],
                                     ids=["at_server", "at_clients"])


class GoalOutcome:
    """One goal of a batch client (see action_client.py's output line)."""

    def __init__(self, line: str) -> None:
        parts = line.split(" ")
        self.n, self.answer = int(parts[0]), parts[1]
        self.status = int(parts[2]) if parts[2] != "-" else None
        self.accept_ms = float(parts[3]) if parts[3] != "-" else None
        self.result_ms = float(parts[4]) if parts[4] != "-" else None
        self.feedback = [int(i) for i in parts[5].split(",")] if parts[5] != "-" else []


class ActionGraph:
    """An action server (with or without an agent) and batch clients of its action."""

    def __init__(self, coord: Coordinator, tmp: Path, action: str, *, server_agent: bool,
                 feedback: int = 0, step_ms: float = 0.0, settle_ms: float = 0.0,
                 never_execute: bool = False, name: str = "act_server") -> None:
        self.coord, self.tmp, self.action = coord, tmp, action
        self.log = tmp / f"{name}.txt"
        coord.spawn([PYTHON, node_script("action_server.py"), "--action", action, "--name",
                     name, "--feedback", str(feedback), "--step-ms", str(step_ms),
                     "--settle-ms", str(settle_ms), "--out", str(self.log),
                     *(["--never-execute"] if never_execute else [])], agent=server_agent)
        coord.wait_for_graph([f"/{name}"], 60)
        if server_agent:
            coord.wait_for([f"/{name}"], 60)
        wait_until(lambda: action_server_known(coord, action, server_agent), 30,
                   f"{action}'s server on the graph{' and in its agent' * server_agent}")
        self.clients = 0

    def client(self, count: int, deadline_s: float) -> tuple[Path, Path]:
        """Start a batch client; its start file and its outcome file."""
        self.clients += 1
        name = f"act_client{self.clients}"
        out, start = self.tmp / f"{name}.txt", self.tmp / f"{name}.go"
        self.coord.spawn([PYTHON, node_script("action_client.py"), "--action", self.action,
                          "--name", name, "--out", str(out), "--count", str(count),
                          "--deadline-s", str(deadline_s), "--start-file", str(start)])
        self.coord.wait_for([f"/{name}"], 60)
        wait_until(Path(f"{out}.ready").exists, 30, f"{name} to see its action server")
        wait_until(lambda: any(a["action"] == self.action and a["role"] == "client"
                               for agent in self.coord.agents() for a in agent.actions),
                   30, f"{name}'s agent to announce its action client")
        return start, out

    def run(self, start: Path, out: Path, timeout: float = 90.0) -> list[GoalOutcome]:
        start.touch()
        wait_until(Path(f"{out}.done").exists, timeout, f"{out.name}: every goal's result "
                   "or its deadline")
        return [GoalOutcome(line) for line in out.read_text().splitlines()]

    def server_log(self) -> list[list[str]]:
        return [line.split(" ") for line in self.log.read_text().splitlines()] \
            if self.log.exists() else []


def action_server_known(coord: Coordinator, action: str, agent: bool) -> bool:
    """The graph lists ``action``'s server (and, with ``agent``, an agent announced it)."""
    on_graph = bool(coord.graph.action_servers(action))
    announced = any(a["action"] == action and a["role"] == "server"
                    for info in coord.agents() for a in info.actions)
    return on_graph and (announced or not agent)


def goal_key(n: int) -> tuple[str, int]:
    """The key of a batch client's n-th goal (``order=n``)."""
    from test_msgs.action import Fibonacci

    return request_key(Fibonacci.Goal(order=n), n)


@PLACEMENTS
def test_reject_goals_rejects_the_seeded_goals_exactly(
        faultplane: Coordinator, tmp_path: Path, server_agent: bool) -> None:
    """Exact per goal (the decisions from the seed, the goal and its sequence number),
    and statistically: 200 goals at rate 0.3 (seed 11) are rejected at 0.3 ± 0.1."""
    count, rate, seed = 200, 0.3, 11
    graph = ActionGraph(faultplane, tmp_path, "/rej_act", server_agent=server_agent)
    start, out = graph.client(count, deadline_s=30.0)
    with reject_goals("/rej_act", rate, seed=seed) as fault:
        assert fault.placement == ("action_server" if server_agent else "action_client")
        outcomes = graph.run(start, out)
    choice = SeededChoice(rate, seed, "/rej_act", 0, "reject_goals")
    expected = {n for n in range(1, count + 1) if choice.chooses_key(*goal_key(n))}
    rejected = {o.n for o in outcomes if o.answer == "rejected"}
    assert rejected == expected
    assert abs(len(rejected) / count - rate) <= 0.1
    assert all(o.answer == "accepted" and o.status == SUCCEEDED
               for o in outcomes if o.n not in expected)
    assert fault.counters.total["rejected"] == len(expected)
    assert fault.counters.total["seen"] == count
    # The server's goal callback never saw a rejected goal.
    seen_by_server = {int(p[1]) for p in graph.server_log() if p[0] == "goal"}
    assert seen_by_server == set(range(1, count + 1)) - expected


@PLACEMENTS
def test_abort_goals_ends_every_accepted_goal_aborted_after_ms(
        faultplane: Coordinator, tmp_path: Path, server_agent: bool) -> None:
    """Goals of 2 s end ABORTED 400 ms after acceptance (as the client measures it, from
    the goal response's arrival: at least 400 ms less the 20 ms the response may take to
    arrive when the server measures, within 1.2 s on a loaded machine); at the server the
    execute callback sees its goal inactive, a server without an agent runs its goals to
    their end."""
    graph = ActionGraph(faultplane, tmp_path, "/abort_act", server_agent=server_agent,
                        feedback=40, step_ms=50)
    start, out = graph.client(6, deadline_s=30.0)
    with abort_goals("/abort_act", after_ms=400) as fault:
        outcomes = graph.run(start, out)
        wait_until(lambda: len([p for p in graph.server_log() if p[0] == "ended"]) == 6, 30,
                   "every execute callback to end")
    assert [o.status for o in outcomes] == [ABORTED] * 6, [o.__dict__ for o in outcomes]
    for o in outcomes:
        assert o.result_ms is not None and 380 <= o.result_ms < 1200, o.__dict__
        assert len(o.feedback) < 40
    ended = {p[2] for p in graph.server_log() if p[0] == "ended"}
    assert ended == ({"inactive"} if server_agent else {"active"})
    assert fault.counters.total["aborted"] == 6
    assert fault.counters.total["seen"] == 6


def test_abort_goals_ends_a_goal_the_server_never_executed(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """A goal left ACCEPTED (the server's handle-accepted callback never executes it) is
    aborted too: rcl allows ABORT only from EXECUTING, so the fault moves it there first."""
    graph = ActionGraph(faultplane, tmp_path, "/idle_act", server_agent=True,
                        never_execute=True)
    start, out = graph.client(3, deadline_s=20.0)
    with abort_goals("/idle_act", after_ms=200) as fault:
        outcomes = graph.run(start, out)
    assert [o.status for o in outcomes] == [ABORTED] * 3, [o.__dict__ for o in outcomes]
    assert fault.counters.total["aborted"] == 3


@PLACEMENTS
def test_drop_feedback_drops_the_seeded_feedback_exactly(
        faultplane: Coordinator, tmp_path: Path, server_agent: bool) -> None:
    """30 goals of 20 feedback each at rate 0.25 (seed 5): exactly the seeded ones
    (keyed on the goal's key and the feedback's number) are lost, 0.25 ± 0.06 of 600."""
    count, per_goal, rate, seed = 30, 20, 0.25, 5
    # The result 300 ms after the last feedback: rclpy drops feedback that arrives after
    # its goal's result, and the two travel apart.
    graph = ActionGraph(faultplane, tmp_path, "/fb_act", server_agent=server_agent,
                        feedback=per_goal, step_ms=3, settle_ms=300)
    start, out = graph.client(count, deadline_s=60.0)
    with drop_feedback("/fb_act", rate, seed=seed) as fault:
        outcomes = graph.run(start, out)
    choice = SeededChoice(rate, seed, "/fb_act", 0, "drop_feedback")
    dropped = 0
    for o in sorted(outcomes, key=lambda o: o.n):
        key_text = "{}#{}".format(*goal_key(o.n))
        kept = [i for i in range(1, per_goal + 1) if not choice.chooses_key(key_text, i)]
        assert o.status == SUCCEEDED
        assert o.feedback == kept, o.n  # at a client: the n-th received (none lost)
        dropped += per_goal - len(kept)
    assert abs(dropped / (count * per_goal) - rate) <= 0.06
    assert fault.counters.total["dropped"] == dropped
    assert fault.counters.total["seen"] == count * per_goal


@PLACEMENTS
def test_delay_results_holds_each_result_ms_not_the_goal_response(
        faultplane: Coordinator, tmp_path: Path, server_agent: bool) -> None:
    """Results 300 ms late (each at least 300 ms after acceptance, the median within
    300 + 250 ms); the goal responses are not held (median under 150 ms)."""
    graph = ActionGraph(faultplane, tmp_path, "/late_act", server_agent=server_agent)
    start, out = graph.client(20, deadline_s=30.0)
    with delay_results("/late_act", 300) as fault:
        outcomes = graph.run(start, out)
    assert all(o.status == SUCCEEDED for o in outcomes), [o.__dict__ for o in outcomes]
    results = [o.result_ms for o in outcomes if o.result_ms is not None]
    assert len(results) == 20 and min(results) >= 300
    assert statistics.median(results) < 550
    accepts = [o.accept_ms for o in outcomes if o.accept_ms is not None]
    assert statistics.median(accepts) < 150
    assert fault.counters.total["delayed"] == 20


def test_nodes_narrow_an_action_fault_to_some_clients(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """At client placement (a server without an agent), ``nodes=`` picks the client
    whose goals are rejected; the other's all succeed, and are counted nowhere."""
    graph = ActionGraph(faultplane, tmp_path, "/narrow_act", server_agent=False)
    first, second = graph.client(10, deadline_s=30.0), graph.client(10, deadline_s=30.0)
    with reject_goals("/narrow_act", 1.0, nodes=["/act_client1"]) as fault:
        assert fault.placement == "action_client"
        narrowed, other = graph.run(*first), graph.run(*second)
    assert [o.answer for o in narrowed] == ["rejected"] * 10
    assert [(o.answer, o.status) for o in other] == [("accepted", SUCCEEDED)] * 10
    assert fault.counters.total["rejected"] == fault.counters.total["seen"] == 10


def test_action_faults_refuse_bad_input_with_nothing_installed(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """Every bad-input row of docs/reliability.md's action table."""
    ActionGraph(faultplane, tmp_path, "/known_act", server_agent=True)
    faultplane.spawn([PYTHON, node_script("service_server.py"), "--service", "/a_service",
                      "--name", "bad_input_server"])
    faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "/a_topic", "--name",
                      "bad_input_talker"])
    faultplane.wait_for(["/bad_input_server", "/bad_input_talker"], 60)
    at_call: list[tuple[Callable[[], object], type[BaseException], str]] = [
        (lambda: reject_goals("relative_act", 0.5), ValueError, "action name 'relative_act'"),
        (lambda: reject_goals(42, 0.5), TypeError, "action name must be a str"),  # type: ignore[arg-type]
        (lambda: reject_goals("/known_act", 1.5), ValueError, "rate must be within"),
        (lambda: drop_feedback("/known_act", -0.1), ValueError, "rate must be within"),
        (lambda: drop_feedback("/known_act", 0.5, seed="1"), TypeError, "seed must be an int"),  # type: ignore[arg-type]
        (lambda: abort_goals("/known_act", -1), ValueError, "after_ms must be within"),
        (lambda: abort_goals("/known_act", 61_000), ValueError, "after_ms must be within"),
        (lambda: abort_goals("/known_act", "5"), TypeError, "after_ms must be a number"),  # type: ignore[arg-type]
        (lambda: delay_results("/known_act", -1), ValueError, "ms must be >= 0"),
        (lambda: delay_results("/known_act", 10, jitter_ms=50), ValueError,
         "jitter_ms must be at most"),
        (lambda: delay_results("/known_act", 61_000), ValueError, "exceeds the maximum"),
        (lambda: reject_goals("/known_act", 0.5, nodes="/act_server"), TypeError, "not a str"),
        (lambda: abort_goals("/known_act", 10, pids=[]), ValueError, "pids is empty"),
    ]
    for make, error, message in at_call:
        with pytest.raises(error, match=message):
            make()
    at_entry: list[tuple[Callable[[], Any], type[BaseException], str]] = [
        (lambda: reject_goals("/no_such_act", 0.5), UnknownActionError,
         r"action '/no_such_act' is unknown.*actions: .*/known_act"),
        (lambda: abort_goals("/no_such_act", 10), LookupError, "is unknown"),
        (lambda: reject_goals("/a_service", 0.5), ValueError, "is a service, not an action"),
        (lambda: delay_results("/a_topic", 10), ValueError, "is a topic, not an action"),
        (lambda: drop_feedback("/known_act/_action/feedback", 0.5), ValueError,
         "is part of an action.*'/known_act'"),
        # A service fault given an action's name or one of its services.
        (lambda: drop_requests("/known_act", 0.5), ValueError, "is an action or part of one"),
        (lambda: drop_requests("/known_act/_action/send_goal", 0.5), ValueError,
         "is an action or part of one"),
    ]
    for make, error, message in at_entry:
        with pytest.raises(error, match=message):
            with make():
                pytest.fail("the block body must not run")
    with pytest.raises(FaultLimitError, match="5 concurrent abort_goals blocks"):
        with abort_goals("/known_act", 10), abort_goals("/known_act", 10), \
                abort_goals("/known_act", 10), abort_goals("/known_act", 10), \
                abort_goals("/known_act", 10):
            pass
    assert_nothing_installed(faultplane)


def test_coordinator_sigkilled_mid_block_restores_normal_actions(tmp_path: Path) -> None:
    """A coordinator process rejecting every goal of /fs_act is SIGKILLed: the next goal
    succeeds (within 3 s)."""
    restored_ms = restored_after_sigkill(
        tmp_path, 'reject_goals("/fs_act", 1.0)', {
            "fs_act_server": [PYTHON, node_script("action_server.py"), "--action", "/fs_act",
                              "--name", "fs_act_server"],
            "fs_act_client": [PYTHON, node_script("action_client.py"), "--action", "/fs_act",
                              "--name", "fs_act_client", "--out",
                              str(tmp_path / "goals.txt"), "--continuous",
                              "--timeout-s", "0.5"]},
        tmp_path / "goals.txt", faulted="rejected",
        settle_s=0.6)  # a goal under way at the install may still be accepted
    print(f"actions restored {restored_ms:.0f} ms after the coordinator's SIGKILL")
    assert restored_ms < 3000
