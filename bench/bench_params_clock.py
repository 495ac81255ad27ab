"""16. Faults on nodes: the added cost per parameter call, and of ``now()`` under skew.

Parameters, end to end: a parameter node in its own process with an agent
(``examples/nodes/param_node.py``) and a SetParameters client in this process (what
``ros2 param set`` sends), one call at a time; the phases cycle: no fault (the
baseline), ``reject_parameters`` on another name (every call judged, then set as
usual: the cost of a fault that lets the call through) and ``reject_parameters`` on the
name set (every call refused). Reported: the round trip (p50, p99) and, against the
baseline, the added p50 (the round trip's noise on a loaded machine is larger than the
agent's work).

In this process, without DDS: the node stage's own work, timed on an rclpy node here:
``set_parameters_atomically`` of one parameter (no fault / a fault passing it / a
fault rejecting it), and ``node.get_clock().now()`` (no fault / ``skew_clock`` with an
offset and a rate), N calls each.

Targets: a parameter call through a passing fault adds at most 20 µs (in-process); a
skewed ``now()`` adds at most 10 µs (it reads the real clock through rclpy's ``now()``,
then builds a second ``Time`` and counts the reading: about 2 µs on a quiet core).
"""

from __future__ import annotations

import argparse
import itertools
import time
from collections.abc import Callable
from typing import Any

from graphs import PYTHON, example_node, wait_until
from report import Report, summarize

from faultplane import Coordinator, reject_parameters

NODE = "/bench_params"


def stage_on(node: Any, kind: str, params: dict[str, Any]) -> Callable[[], None]:
    """Put one fault of ``kind`` on ``node`` through its node stage; what removes it."""
    from faultplane_agent import interceptors
    from faultplane_agent.node_chain import NodeChain
    from faultplane_agent.protocol import FaultSpec
    from faultplane_agent.topic_chain import InstalledFault

    name = node.get_fully_qualified_name()
    chain = NodeChain(name, "node", lambda event: None)
    spec = FaultSpec("bench", kind, name, params, placement="node", target_nodes=[name])
    stage = interceptors.stage_for(kind)
    fault = InstalledFault(spec, state=stage.build(spec, None))
    chain.faults.append(fault)
    chain.rebuild()
    node_stage = interceptors.node_stages()[[s.kind for s in interceptors.node_stages()]
                                            .index(kind)]
    node_stage.on_node(chain, [fault], name, node)
    return lambda: node_stage.on_node(chain, [], name, node)


def per_call_us(call: Callable[[], Any], n: int) -> float:
    started = time.perf_counter()
    for _ in range(n):
        call()
    return (time.perf_counter() - started) / n * 1e6


def in_process(n_params: int, n_now: int) -> dict[str, float]:
    """µs per call of the stages' work on a node of this process."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bench_local", context=context)
    try:
        node.declare_parameter("max_speed", 0.5)
        values = itertools.cycle([0.5, 0.6])

        def set_one() -> Any:
            return node.set_parameters_atomically([Parameter("max_speed", value=next(values))])

        results = {"set: none": per_call_us(set_one, n_params)}
        remove = stage_on(node, "reject_parameters", {"names": ["other"], "reason": "r"})
        results["set: fault passing"] = per_call_us(set_one, n_params)
        remove()
        remove = stage_on(node, "reject_parameters", {"names": ["max_speed"], "reason": "r"})
        results["set: fault rejecting"] = per_call_us(set_one, n_params)
        remove()
        clock = node.get_clock()
        results["now: none"] = per_call_us(clock.now, n_now)
        remove = stage_on(node, "skew_clock", {"offset_s": 5.0, "rate": 1.5})
        results["now: skewed"] = per_call_us(clock.now, n_now)
        remove()
        return results
    finally:
        node.destroy_node()
        context.try_shutdown()


PHASES: dict[str, Callable[[], Any] | None] = {
    "none": None,
    "reject_parameters (another name)": lambda: reject_parameters(NODE, ["other"]),
    "reject_parameters (this name)": lambda: reject_parameters(NODE, ["max_speed"]),
}


def round_trips(coord: Coordinator, phase_s: float, cycles: int) -> dict[str, list[float]]:
    """Round-trip latencies (ms) of SetParameters calls from this process, per phase."""
    import rclpy
    from rcl_interfaces.srv import SetParameters
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    context = Context()
    rclpy.init(context=context, domain_id=coord.domain_id)
    node = rclpy.create_node("bench_param_client", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    client = node.create_client(SetParameters, f"{NODE}/set_parameters")
    latencies: dict[str, list[float]] = {phase: [] for phase in PHASES}
    try:
        if not client.wait_for_service(timeout_sec=30):
            raise RuntimeError(f"{NODE}'s parameter services never appeared")

        def call() -> float:
            request = SetParameters.Request()
            request.parameters = [Parameter("max_speed", value=0.7).to_parameter_msg()]
            started = time.perf_counter()
            future = client.call_async(request)
            executor.spin_until_future_complete(future, timeout_sec=5)
            if not future.done():
                raise RuntimeError("a SetParameters call was not answered in 5 s")
            return (time.perf_counter() - started) * 1000

        def measure(phase: str) -> None:
            end = time.monotonic() + phase_s
            while time.monotonic() < end:
                latencies[phase].append(call())

        names = list(PHASES)
        for cycle in range(cycles):
            for phase in names if cycle % 2 == 0 else names[::-1]:
                make = PHASES[phase]
                if make is None:
                    measure(phase)
                    continue
                with make():
                    measure(phase)
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        context.try_shutdown()
    return latencies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    cycles, phase_s = (1, 1.0) if args.quick else (4, 3.0)
    report = Report("params_clock", "16. Faults on nodes: parameter calls, now() under skew",
                    quick=args.quick)
    with Coordinator(in_process_agent=False) as coord:
        coord.spawn([PYTHON, example_node("param_node.py"), "--name", NODE[1:]],
                    name="bench-params")
        coord.wait_for([NODE], 60)
        wait_until(lambda: NODE in coord.graph.node_names(), 30, f"{NODE} on the graph")
        latencies = round_trips(coord, phase_s, cycles)
    base = summarize(latencies["none"])
    rows, summary = [], {}
    for phase, values in latencies.items():
        stats = summarize(values)
        summary[phase] = dict(stats, added_latency_us=(stats["p50"] - base["p50"]) * 1000)
        rows.append([phase, stats["n"], stats["p50"], stats["p99"],
                     summary[phase]["added_latency_us"]])
    report.table("SetParameters round trip from another process (ms; added p50 over none, µs)",
                 ["phase", "calls", "p50 ms", "p99 ms", "added p50 µs"], rows)
    n_params, n_now = (2_000, 50_000) if args.quick else (10_000, 200_000)
    micro = in_process(n_params, n_now)
    added = {"set: fault passing": micro["set: fault passing"] - micro["set: none"],
             "set: fault rejecting": micro["set: fault rejecting"] - micro["set: none"],
             "now: skewed": micro["now: skewed"] - micro["now: none"]}
    report.table("the node stages' work per call, in this process (µs; added over none)",
                 ["call", "µs per call", "added µs"],
                 [[k, v, added.get(k, 0.0)] for k, v in micro.items()])
    report.data.update(summary=summary, in_process_us=micro, cycles=cycles, phase_s=phase_s)
    report.target("set_parameters through a passing reject_parameters: added per call",
                  added["set: fault passing"], 20.0, "µs")
    report.target("now() under skew_clock: added per call", added["now: skewed"], 10.0, "µs")
    report.save()


if __name__ == "__main__":
    main()
