"""11. Service faults: the added cost per request, and the accuracy of delayed responses.

A server process and a client process, both with agents (``examples/nodes/
service_server.py`` and ``service_client.py --continuous``, std_srvs SetBool), the
client calling one request at a time; this process cycles the phases: no fault (the
baseline), ``drop_requests`` at rate 0.0 (every request through the decision, none
dropped), ``corrupt_responses`` with an identity mutator, ``delay_responses`` 0 ms (the
hold path, nothing held long) and ``delay_responses`` 50 ms. The faults sit at the
server (its process has an agent).

Reported per phase: the client's round-trip latency (p50, p99), the server process's CPU
per request (every thread: a held response is sent from the delay thread) and, against
the baseline of the same run, the added cost per request: CPU µs, and p50 latency
(which carries the round trip's noise on a loaded machine). For the
50 ms delay, the lateness of each response: its latency minus 50 ms minus the baseline's
p50 (what the delay thread added past the due time), p50 and p99.

The agent's own work per request is also timed in this process, without DDS: a
``ServiceChain`` with each fault runs ``on_request`` (with ``request_key``) and
``on_response`` for 20 000 SetBool requests (a delay of 0 ms releases through the delay
thread), against the same loop with no fault.

Targets: the drop decision adds at most 20 µs per request (in-process chain); p99
lateness of a delayed response at most 5 ms.
"""

from __future__ import annotations

import argparse
import tempfile
import time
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

from faultplane import Coordinator, corrupt_responses, delay_responses, drop_requests

SERVICE = "/bench_svc"
DELAY_MS = 50.0


def _identity(response: Any) -> Any:
    return response


PHASES: dict[str, Callable[[], Any] | None] = {
    "none": None,
    "drop_requests 0.0": lambda: drop_requests(SERVICE, 0.0, seed=1),
    "corrupt_responses identity": lambda: corrupt_responses(SERVICE, _identity),
    "delay_responses 0": lambda: delay_responses(SERVICE, 0),
    f"delay_responses {DELAY_MS:.0f}": lambda: delay_responses(SERVICE, DELAY_MS),
}


def chain_cost_us(kind: str | None, params: dict[str, Any], n: int) -> float:
    """µs per request of the agent's chain work for one fault of ``kind`` (None: none)."""
    import base64
    import weakref

    import cloudpickle
    from std_srvs.srv import SetBool

    from faultplane_agent import interceptors
    from faultplane_agent.registry import ServiceEntry
    from faultplane_agent.service_chain import ServiceChain, request_key

    blob = base64.b64encode(cloudpickle.dumps(_identity)).decode()
    chain = with_one_fault(ServiceChain(SERVICE, "server", lambda event: None), kind, params,
                           blob)
    entry = ServiceEntry("/bench_server", SERVICE, "std_srvs/srv/SetBool", 0, "server",
                         weakref.ref(chain))
    request, response = SetBool.Request(data=True), SetBool.Response(success=True)
    sent: list[Any] = []
    started = time.perf_counter()
    for seq in range(1, n + 1):
        if kind is None:  # rclpy's own path: nothing between take and send
            sent.append(response)
            continue
        key = request_key(request, seq)
        if chain.on_request(entry, key, request) is not interceptors.CONSUMED:
            chain.on_response(entry, key, response, sent.append)
    elapsed = time.perf_counter() - started
    chain.line.close(0)
    return elapsed / n * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    cycles, phase_s = (1, 1.0) if args.quick else (4, 3.0)
    report = Report("services", "11. Service faults: cost per request, delay accuracy",
                    quick=args.quick)
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        log = Path(tmp) / "calls.txt"
        server = coord.spawn([PYTHON, example_node("service_server.py"), "--service", SERVICE,
                              "--type", "setbool", "--name", "bench_server"],
                             name="bench-server")
        coord.spawn([PYTHON, example_node("service_client.py"), "--service", SERVICE,
                     "--type", "setbool", "--name", "bench_client", "--continuous",
                     "--timeout-s", "1.0", "--out", str(log)], name="bench-client")
        coord.wait_for(["/bench_server", "/bench_client"], 60)
        wait_until(lambda: coord.graph.service_servers(SERVICE) and any(
            s["service"] == SERVICE and s["role"] == "server"
            for a in coord.agents() for s in a.services), 30,
            "the server on the graph and in its agent (the placement is decided from both)")
        wait_until(lambda: len(answered_in(log, 0, time.time_ns())) >= 20, 30, "calls answered")
        latencies, cpu = served_phase_samples(PHASES, "server", server.pid,
                                           lambda t0, t1: answered_in(log, t0, t1), cycles, phase_s)

    base = summarize(latencies["none"])
    rows, summary = added_over_baseline(latencies, cpu)
    report.table("per request: client round trip (ms), server CPU (µs), added over the "
                 "unfaulted baseline (µs)",
                 ["phase", "calls", "p50 ms", "p99 ms", "server CPU µs", "added CPU µs",
                  "added p50 µs"], rows)
    delayed = latencies[f"delay_responses {DELAY_MS:.0f}"]
    lateness = summarize([v - DELAY_MS - base["p50"] for v in delayed])
    report.table(f"delay_responses {DELAY_MS:.0f} ms: lateness past the due time (ms)",
                 ["n", "p50", "p99", "max"],
                 [[lateness["n"], lateness["p50"], lateness["p99"], lateness["max"]]])
    n = 5_000 if args.quick else 20_000
    micro = {"none": chain_cost_us(None, {}, n),
             "drop_requests 0.0": chain_cost_us("drop_requests", {"rate": 0.0, "seed": 1}, n),
             "corrupt_responses identity": chain_cost_us("corrupt_responses",
                                                         {"on_error": "drop"}, n),
             "delay_responses 0": chain_cost_us("delay_responses", {"ms": 0.0}, n)}
    report.table("the agent's chain per request, in this process (µs; added over none)",
                 ["fault", "µs per request", "added µs"],
                 [[k, v, v - micro["none"]] for k, v in micro.items()])
    report.data.update(summary=summary, lateness=lateness, cycles=cycles, phase_s=phase_s,
                       chain_us=micro)
    report.target("drop_requests 0.0: added per request (in-process chain)",
                  micro["drop_requests 0.0"] - micro["none"], 20.0, "µs")
    report.target(f"delay_responses {DELAY_MS:.0f} ms: p99 lateness", lateness["p99"], 5.0,
                  "ms")
    report.save()


if __name__ == "__main__":
    main()
