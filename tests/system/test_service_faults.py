"""drop_requests, delay_responses, corrupt_responses across real server and client processes.

Servers (examples/nodes/service_server.py) and clients (service_client.py) are plain
rclpy nodes in their own processes, on test_msgs/srv/BasicTypes and std_srvs/srv/SetBool.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from faultplane import (
    Coordinator,
    FaultLimitError,
    RemoteMutatorError,
    UnknownServiceError,
    corrupt_responses,
    delay_responses,
    drop_messages,
    drop_requests,
)
from faultplane_agent.seeded import SeededChoice
from faultplane_agent.service_chain import request_key
from tests.helpers import PYTHON, node_script, wait_until
from tests.system.coordinator_sigkill import restored_after_sigkill
from tests.system.test_reliability import assert_nothing_installed

pytestmark = pytest.mark.system


class Outcome:
    """One request of a batch client: its service, number, and response (None: lost)."""

    def __init__(self, line: str) -> None:
        parts = line.split(" ")
        self.service, self.n, self.ok = parts[0], int(parts[1]), parts[2] == "ok"
        self.latency_ms = float(parts[3]) if self.ok else None
        self.field = parts[4] if self.ok else None


class ServiceGraph:
    """A server (with or without an agent) and batch clients of its services."""

    def __init__(self, coord: Coordinator, tmp: Path, services: list[str], *,
                 server_agent: bool = True, kind: str = "basic", name: str = "server") -> None:
        self.coord, self.tmp, self.kind = coord, tmp, kind
        self.calls = tmp / f"{name}_calls.txt"
        argv = [PYTHON, node_script("service_server.py"), "--type", kind, "--name", name,
                "--out", str(self.calls)]
        for service in services:
            argv += ["--service", service]
        coord.spawn(argv, agent=server_agent)
        coord.wait_for_graph([f"/{name}"], 60)
        if server_agent:
            coord.wait_for([f"/{name}"], 60)
        for service in services:  # what the placement is decided from
            wait_until(lambda service=service: server_known(coord, service, server_agent), 30,
                       f"{service}'s server on the graph{' and in its agent' * server_agent}")
        self.clients = 0

    def client(self, services: list[str], count: int, deadline_s: float) -> tuple[Path, Path]:
        """Start a batch client; its start file and its outcome file."""
        self.clients += 1
        name = f"client{self.clients}"
        out, start = self.tmp / f"{name}.txt", self.tmp / f"{name}.go"
        argv = [PYTHON, node_script("service_client.py"), "--type", self.kind, "--name", name,
                "--out", str(out), "--count", str(count), "--deadline-s", str(deadline_s),
                "--start-file", str(start)]
        for service in services:
            argv += ["--service", service]
        self.coord.spawn(argv)
        self.coord.wait_for([f"/{name}"], 60)
        wait_until(Path(f"{out}.ready").exists, 30, f"{name} to see its servers")
        return start, out

    def run(self, start: Path, out: Path, timeout: float = 60.0) -> list[Outcome]:
        start.touch()
        wait_until(Path(f"{out}.done").exists, timeout, f"{out.name}: every response or "
                   "its deadline")
        return [Outcome(line) for line in out.read_text().splitlines()]

    def served(self) -> list[tuple[str, int]]:
        """(service, n) of every request that reached the server's callback."""
        if not self.calls.exists():
            return []
        return [(p[0], int(p[1])) for p in
                (line.split(" ") for line in self.calls.read_text().splitlines())]


def server_known(coord: Coordinator, service: str, agent: bool) -> bool:
    """The graph lists ``service``'s server (and, with ``agent``, an agent announced it)."""
    on_graph = bool(coord.graph.service_servers(service))
    announced = any(s["service"] == service and s["role"] == "server"
                    for a in coord.agents() for s in a.services)
    return on_graph and (announced or not agent)


def expected_drops(service: str, rate: float, seed: int, count: int) -> set[int]:
    """The requests 1..count a drop_requests block decides to drop (salt 0)."""
    from test_msgs.srv import BasicTypes

    choice = SeededChoice(rate, seed, service)
    drops = set()
    for n in range(1, count + 1):
        request = BasicTypes.Request(int32_value=n)
        if choice.chooses_key(*request_key(request, n)):
            drops.add(n)
    return drops


@pytest.mark.parametrize("server_agent", [True, False], ids=["at_server", "at_clients"])
def test_drop_requests_drops_the_seeded_requests_exactly(
        faultplane: Coordinator, tmp_path: Path, server_agent: bool) -> None:
    """Exact per request (the decisions from the seed, the request and its sequence
    number), and statistically: 400 requests at rate 0.3 (seed 11) lose 0.3 ± 0.08."""
    count, rate, seed = 400, 0.3, 11
    graph = ServiceGraph(faultplane, tmp_path, ["/drop_svc"], server_agent=server_agent)
    start, out = graph.client(["/drop_svc"], count, deadline_s=4.0)
    with drop_requests("/drop_svc", rate, seed=seed) as fault:
        assert fault.placement == ("server" if server_agent else "client")
        outcomes = graph.run(start, out)
    lost = {o.n for o in outcomes if not o.ok}
    assert lost == expected_drops("/drop_svc", rate, seed, count)
    assert abs(len(lost) / count - rate) <= 0.08, f"{len(lost)} of {count} lost"
    # A dropped request never reached the server's callback; the others all did, once.
    served = sorted(n for _, n in graph.served())
    assert served == sorted(set(range(1, count + 1)) - lost)
    counters = fault.counters.total
    assert (counters["seen"], counters["dropped"]) == (count, len(lost)), (
        counters, fault.events)
    # Answered requests got their own response.
    assert all(o.field == f"{o.n}|/drop_svc:{o.n}" for o in outcomes if o.ok)


def test_delayed_responses_do_not_hold_the_server_or_its_other_clients(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """Ten requests at once to a delayed service are all answered ~600 ms later (not one
    after the other), and the same server answers another service's client meanwhile."""
    graph = ServiceGraph(faultplane, tmp_path, ["/slow_svc", "/fast_svc"])
    slow_start, slow_out = graph.client(["/slow_svc"], 10, deadline_s=10.0)
    fast_start, fast_out = graph.client(["/fast_svc"], 10, deadline_s=10.0)
    with delay_responses("/slow_svc", 600) as fault:
        slow_start.touch()
        fast = graph.run(fast_start, fast_out)
        slow = graph.run(slow_start, slow_out)
        assert fault.placement == "server"
    assert all(o.ok for o in slow + fast), [o.n for o in slow + fast if not o.ok]
    slow_ms = [o.latency_ms or 0.0 for o in slow]
    fast_ms = [o.latency_ms or 0.0 for o in fast]
    print("slow latencies (ms):", slow_ms, "fast:", fast_ms)
    assert min(slow_ms) >= 590, slow_ms
    # Held one after the other they would take 10 x 600 ms; held side by side, ~600 ms.
    assert max(slow_ms) < 2000, slow_ms
    assert max(fast_ms) < 590, f"the other client waited for the held responses: {fast_ms}"
    assert fault.counters.total["delayed"] == 10


def test_corrupt_responses_edits_what_the_client_sees_and_reports_errors(
        faultplane: Coordinator, tmp_path: Path) -> None:
    graph = ServiceGraph(faultplane, tmp_path, ["/corrupt_svc"])
    start, out = graph.client(["/corrupt_svc"], 5, deadline_s=5.0)

    def stale(response):  # type: ignore[no-untyped-def]
        response.int32_value = -response.int32_value
        response.string_value = "stale"
        return response

    with corrupt_responses("/corrupt_svc", stale) as fault:
        outcomes = graph.run(start, out)
    assert [o.field for o in outcomes] == [f"{-n}|stale" for n in range(1, 6)]
    assert fault.counters.total["mutated"] == 5

    start, out = graph.client(["/corrupt_svc"], 3, deadline_s=2.0)

    def broken(response):  # type: ignore[no-untyped-def]
        raise RuntimeError("mutator bug")

    with pytest.raises(RemoteMutatorError, match="corrupt_responses mutator on /corrupt_svc"):
        with corrupt_responses("/corrupt_svc", broken):
            outcomes = graph.run(start, out)
    # on_error="drop": no response was sent, the client's deadline fired.
    assert not any(o.ok for o in outcomes)


def test_at_the_clients_responses_are_delayed_and_corrupted_in_the_client(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """A server without an agent: the faults sit at its client, which completes its
    futures later (in its executor, from the delay thread) or with the edited response."""
    graph = ServiceGraph(faultplane, tmp_path, ["/bare_svc"], server_agent=False)
    start, out = graph.client(["/bare_svc"], 5, deadline_s=10.0)
    with delay_responses("/bare_svc", 400) as delayed:
        assert delayed.placement == "client"
        outcomes = graph.run(start, out)
    latencies = [o.latency_ms or 0.0 for o in outcomes]
    assert all(o.ok for o in outcomes) and min(latencies) >= 395, latencies
    assert max(latencies) < 1500, latencies  # held side by side, not one after the other
    assert delayed.counters.total["delayed"] == 5

    start, out = graph.client(["/bare_svc"], 3, deadline_s=5.0)

    def doubled(response):  # type: ignore[no-untyped-def]
        response.int32_value *= 2
        return response

    with corrupt_responses("/bare_svc", doubled) as corrupted:
        assert corrupted.placement == "client"
        outcomes = graph.run(start, out)
    assert [o.field for o in outcomes] == [f"{2 * n}|/bare_svc:{n}" for n in (1, 2, 3)]
    # The server itself was never faulted: every request reached its callback.
    assert sorted(n for _, n in graph.served()) == [1, 1, 2, 2, 3, 3, 4, 5]


def test_nodes_and_pids_narrow_a_service_fault_to_some_clients(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """At client placement, ``nodes=`` / ``pids=`` pick the calling clients."""
    graph = ServiceGraph(faultplane, tmp_path, ["/narrow_svc"], server_agent=False)
    first_start, first_out = graph.client(["/narrow_svc"], 5, deadline_s=1.5)
    second_start, second_out = graph.client(["/narrow_svc"], 5, deadline_s=1.5)
    with drop_requests("/narrow_svc", 1.0, nodes=["/client1"]) as fault:
        second_start.touch()
        first, second = graph.run(first_start, first_out), graph.run(second_start, second_out)
    assert not any(o.ok for o in first), "a request of /client1 got through"
    assert all(o.ok for o in second), "a request of /client2 was dropped"
    assert fault.counters.total["dropped"] == 5

    third_start, third_out = graph.client(["/narrow_svc"], 5, deadline_s=1.5)
    third = next(c for c in faultplane.agents() if "/client3" in c.nodes)
    with drop_requests("/narrow_svc", 1.0, pids=[third.pid]):
        assert not any(o.ok for o in graph.run(third_start, third_out))


def _holds_a_lock(response):  # type: ignore[no-untyped-def]
    return response


_holds_a_lock.lock = threading.Lock()  # type: ignore[attr-defined]


def test_service_faults_refuse_bad_input_with_nothing_installed(
        faultplane: Coordinator, tmp_path: Path) -> None:
    """Every bad-input row of docs/reliability.md's service table."""
    ServiceGraph(faultplane, tmp_path, ["/known_svc"])
    faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "/a_topic", "--name",
                      "bad_input_talker"])
    faultplane.wait_for(["/bad_input_talker"], 60)
    at_call: list[tuple[Callable[[], object], type[BaseException], str]] = [
        (lambda: drop_requests("relative_svc", 0.5), ValueError, "service name 'relative_svc'"),
        (lambda: drop_requests(42, 0.5), TypeError, "service name must be a str"),  # type: ignore[arg-type]
        (lambda: drop_requests("/known_svc", 1.5), ValueError, "rate must be within"),
        (lambda: drop_requests("/known_svc", "0.5"), TypeError, "rate must be a number"),  # type: ignore[arg-type]
        (lambda: drop_requests("/known_svc", 0.5, seed=1.5), TypeError, "seed must be an int"),  # type: ignore[arg-type]
        (lambda: delay_responses("/known_svc", -1), ValueError, "ms must be >= 0"),
        (lambda: delay_responses("/known_svc", 10, jitter_ms=50), ValueError,
         "jitter_ms must be at most"),
        (lambda: delay_responses("/known_svc", 61_000), ValueError, "exceeds the maximum"),
        (lambda: delay_responses("/known_svc", 10, max_drain_ms=9000), ValueError,
         "max_drain_ms must be within"),
        (lambda: corrupt_responses("/known_svc", "f"), TypeError, "mutator must be callable"),  # type: ignore[arg-type]
        (lambda: corrupt_responses("/known_svc", _holds_a_lock), TypeError,
         "cannot be shipped"),
        (lambda: corrupt_responses("/known_svc", _holds_a_lock, on_error="ignore"), ValueError,
         "on_error must be one of"),
        (lambda: drop_requests("/known_svc", 0.5, nodes="/server"), TypeError,
         "not a str"),
        (lambda: delay_responses("/known_svc", 10, pids=[]), ValueError, "pids is empty"),
    ]
    for make, error, message in at_call:
        with pytest.raises(error, match=message):
            make()
    at_entry: list[tuple[Callable[[], Any], type[BaseException], str]] = [
        (lambda: drop_requests("/no_such_svc", 0.5), UnknownServiceError,
         r"service '/no_such_svc' is unknown.*services: .*/known_svc"),
        (lambda: delay_responses("/no_such_svc", 10), LookupError, "is unknown"),
        (lambda: corrupt_responses("/no_such_svc", _holds_a_lock.__call__), ValueError,
         "is unknown"),
        (lambda: drop_requests("/a_topic", 0.5), ValueError, "is a topic, not a service"),
        # A topic fault given a service's name: no topic of that name.
        (lambda: drop_messages("/known_svc", 0.5), ValueError, "topic '/known_svc' is unknown"),
    ]
    for make, error, message in at_entry:
        with pytest.raises(error, match=message):
            with make():
                pytest.fail("the block body must not run")
    with contextlib.ExitStack() as stack:
        for _ in range(8):
            stack.enter_context(drop_requests("/known_svc", 0.0))
        with pytest.raises(FaultLimitError, match="9 concurrent drop_requests blocks"):
            with drop_requests("/known_svc", 0.0):
                pass
    assert_nothing_installed(faultplane)


def test_coordinator_sigkilled_mid_block_restores_normal_service(tmp_path: Path) -> None:
    """A coordinator process dropping every request to /fs_svc is SIGKILLed: the next call
    is answered (within 2.5 s)."""
    calls = tmp_path / "fs_client.txt"
    restored_ms = restored_after_sigkill(
        tmp_path, 'drop_requests("/fs_svc", 1.0)', {
            "fs_server": [PYTHON, node_script("service_server.py"), "--service", "/fs_svc",
                          "--type", "setbool", "--name", "fs_server"],
            "fs_client": [PYTHON, node_script("service_client.py"), "--service", "/fs_svc",
                          "--type", "setbool", "--name", "fs_client", "--out", str(calls),
                          "--continuous", "--timeout-s", "0.3"]},
        calls, faulted="lost", settle_s=0.4)  # a call under way at the install may be answered
    print(f"service restored {restored_ms:.0f} ms after the coordinator's SIGKILL")
    assert restored_ms < 2500
