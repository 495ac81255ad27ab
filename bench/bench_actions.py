"""13. Action faults: the added cost per goal, and the accuracy of delayed results.

An action server and a client process, both with agents (``examples/nodes/
action_server.py --feedback 2`` and ``action_client.py --continuous``,
test_msgs/action/Fibonacci), the client sending one goal at a time (goal, two feedback
messages, result); this process cycles the phases: no fault (the baseline),
``reject_goals`` at rate 0.0 (every goal through the decision, none rejected),
``drop_feedback`` at rate 0.0, ``abort_goals`` with a timer that never fires in time
(60 s: every accepted goal gets one), ``delay_results`` 0 ms (the hold path) and
``delay_results`` 50 ms. The faults sit at the server (its process has an agent).

Reported per phase: the client's time per goal from its send to its result (p50, p99),
the server process's CPU per goal (every thread) and, against the baseline of the same
run, the added cost per goal: CPU µs, and p50 time (which carries the round trips' noise
on a loaded machine). For the 50 ms delay, the lateness of each result: its time minus
50 ms minus the baseline's p50, p50 and p99.

The agent's own work per goal is also timed in this process, without DDS: an
``ActionChain`` with each seeded fault runs ``on_goal`` (with the goal's key), two
``on_feedback`` and ``on_result`` for 20 000 Fibonacci goals, against the chain with no
fault.

Targets: the reject decision adds at most 20 µs per goal (in-process chain); p99
lateness of a delayed result at most 5 ms.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

from graphs import (
    PYTHON,
    added_over_baseline,
    answered_in,
    example_node,
    served_phase_samples,
    wait_until,
    with_one_fault,
)
from report import Report, summarize

from faultplane import Coordinator, abort_goals, delay_results, drop_feedback, reject_goals

ACTION = "/bench_act"
DELAY_MS = 50.0

PHASES: dict[str, Callable[[], Any] | None] = {
    "none": None,
    "reject_goals 0.0": lambda: reject_goals(ACTION, 0.0, seed=1),
    "drop_feedback 0.0": lambda: drop_feedback(ACTION, 0.0, seed=1),
    "abort_goals 60 s": lambda: abort_goals(ACTION, 60_000),
    "delay_results 0": lambda: delay_results(ACTION, 0),
    f"delay_results {DELAY_MS:.0f}": lambda: delay_results(ACTION, DELAY_MS),
}


def chain_cost_us(kind: str | None, params: dict[str, Any], n: int) -> float:
    """µs per goal of the agent's chain work for one fault of ``kind`` (None: none)."""
    from test_msgs.action import Fibonacci

    from faultplane_agent.action_chain import ActionChain
    from faultplane_agent.registry import ActionEntry
    from faultplane_agent.service_chain import request_key

    chain = with_one_fault(ActionChain(ACTION, "action_server", lambda event: None), kind,
                           params)
    entry = ActionEntry("/bench_server", ACTION, "test_msgs/action/Fibonacci", 0, "server",
                        weakref.ref(chain))
    goal, feedback = Fibonacci.Goal(order=5), Fibonacci.Feedback(sequence=[1])
    result = Fibonacci.Result(sequence=[5])
    sent: list[Any] = []
    started = time.perf_counter()
    for seq in range(1, n + 1):
        goal_uuid = seq.to_bytes(16, "little")
        if chain.on_goal(entry, request_key(goal, seq), goal):
            chain.on_feedback(entry, goal_uuid, feedback)
            chain.on_feedback(entry, goal_uuid, feedback)
            chain.on_result(entry, result, sent.append)
    elapsed = time.perf_counter() - started
    chain.line.close(0)
    return elapsed / n * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    cycles, phase_s = (1, 1.0) if args.quick else (4, 3.0)
    report = Report("actions", "13. Action faults: cost per goal, result delay accuracy",
                    quick=args.quick)
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        log = Path(tmp) / "goals.txt"
        server = coord.spawn([PYTHON, example_node("action_server.py"), "--action", ACTION,
                              "--feedback", "2", "--name", "bench_act_server"],
                             name="bench-act-server")
        coord.spawn([PYTHON, example_node("action_client.py"), "--action", ACTION,
                     "--name", "bench_act_client", "--continuous", "--timeout-s", "1.0",
                     "--out", str(log)], name="bench-act-client")
        coord.wait_for(["/bench_act_server", "/bench_act_client"], 60)
        wait_until(lambda: coord.graph.action_servers(ACTION) and any(
            a["action"] == ACTION and a["role"] == "server"
            for agent in coord.agents() for a in agent.actions), 30,
            "the server on the graph and in its agent (the placement is decided from both)")
        wait_until(lambda: len(answered_in(log, 0, time.time_ns())) >= 20, 30, "goals succeeded")
        times, cpu = served_phase_samples(PHASES, "action_server", server.pid,
                                           lambda t0, t1: answered_in(log, t0, t1), cycles, phase_s)

    base = summarize(times["none"])
    rows, summary = added_over_baseline(times, cpu)
    report.table("per goal: client's send to result (ms), server CPU (µs), added over the "
                 "unfaulted baseline (µs)",
                 ["phase", "goals", "p50 ms", "p99 ms", "server CPU µs", "added CPU µs",
                  "added p50 µs"], rows)
    delayed = times[f"delay_results {DELAY_MS:.0f}"]
    lateness = summarize([v - DELAY_MS - base["p50"] for v in delayed])
    report.table(f"delay_results {DELAY_MS:.0f} ms: lateness past the due time (ms)",
                 ["n", "p50", "p99", "max"],
                 [[lateness["n"], lateness["p50"], lateness["p99"], lateness["max"]]])
    n = 5_000 if args.quick else 20_000
    micro = {"none": chain_cost_us(None, {}, n),
             "reject_goals 0.0": chain_cost_us("reject_goals", {"rate": 0.0, "seed": 1}, n),
             "drop_feedback 0.0": chain_cost_us("drop_feedback", {"rate": 0.0, "seed": 1}, n)}
    report.table("the agent's chain per goal (goal, 2 feedback, result), in this process "
                 "(µs; added over none)", ["fault", "µs per goal", "added µs"],
                 [[k, v, v - micro["none"]] for k, v in micro.items()])
    report.data.update(summary=summary, lateness=lateness, cycles=cycles, phase_s=phase_s,
                       chain_us=micro)
    report.target("reject_goals 0.0: added per goal (in-process chain)",
                  micro["reject_goals 0.0"] - micro["none"], 20.0, "µs")
    report.target(f"delay_results {DELAY_MS:.0f} ms: p99 lateness", lateness["p99"], 5.0,
                  "ms")
    report.save()


if __name__ == "__main__":
    main()
