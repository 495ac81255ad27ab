"""15b. rmw_faultplane on services: the cost of a service fault at a native server.

A C batch client (``native/nodes/service_client.c``) sends N test_msgs/srv/BasicTypes
requests at once to a C server (``service_server.c``), both on the shim, and records each
response's latency; the batch's time is its largest latency. Batches alternate (ABAB)
between:

- idle: no fault (the shim's registry and counting only);
- drop_requests 0.0: every request keyed at the server (the request's repr from the C
  introspection type support, its blake2b digest, the seeded decision) and none dropped:
  the per-request cost of the key and decision;
- delay_responses 0 ms: every response copied (serialized, deserialized) and sent from
  the shim's delay thread: the cost of holding a response.

Reported: the batch's median time per condition, and per request the difference to idle
(µs). No target: the figures say what a service fault costs beside a call's round trip.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any

from graphs import ROOT, wait_until
from report import Report

from faultplane import Coordinator, delay_responses, drop_requests
from faultplane_agent import native

C_NODES = ROOT / "native" / "nodes"
SERVICE = "/bench_svc"

CONDITIONS: dict[str, Callable[[], AbstractContextManager[Any]]] = {
    "idle": nullcontext,
    "drop_requests 0.0": lambda: drop_requests(SERVICE, 0.0, seed=1),
    "delay_responses 0 ms": lambda: delay_responses(SERVICE, 0),
}


def batch_ms(coord: Coordinator, client: Path, tmp: Path, n: int, count: int,
             condition: Callable[[], AbstractContextManager[Any]]) -> float:
    """One batch of ``count`` requests from a new C client (started before the block, so
    its start-up is not timed) under ``condition``: its largest latency (ms)."""
    out, start = tmp / f"client{n}.txt", tmp / f"client{n}.go"
    # Left running (the run ends it): a client ended here leaves the server's reply
    # writer a dead reader, which stalls the next batches by seconds.
    coord.spawn([str(client), f"bench_client{n}", SERVICE, str(out), str(count),
                         "20000", str(start)], native=True)
    wait_until(Path(f"{out}.ready").exists, 60, f"client {n} to see the server")
    with condition():
        start.touch()
        wait_until(Path(f"{out}.done").exists, 60, f"client {n}'s batch")
    rows = [line.split(" ") for line in out.read_text().splitlines()]
    lost = [r for r in rows if r[2] != "ok"]
    assert not lost, f"{len(lost)} requests lost"
    return max(float(r[3]) for r in rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    # Small batches, many of them: a burst that overruns a reader waits for a retransmit
    # (seconds), which the median leaves out.
    reps, count = (4, 50) if args.quick else (15, 50)
    report = Report("native_services", "15b. rmw_faultplane: service faults at a native server",
                    quick=args.quick)
    times: dict[str, list[float]] = {name: [] for name in CONDITIONS}
    with tempfile.TemporaryDirectory() as tmp_name, Coordinator(in_process_agent=False) as coord:
        tmp = Path(tmp_name)
        server = native.compile_c_node(C_NODES / "service_server.c", tmp / "server",
                                       ("test_msgs",))
        client = native.compile_c_node(C_NODES / "service_client.c", tmp / "client",
                                       ("test_msgs",))
        coord.spawn([str(server), "bench_server", SERVICE, str(tmp / "calls.txt")],
                    native=True)
        wait_until(lambda: bool(coord.graph.service_servers(SERVICE)), 60, "the C server")
        n = 0
        for _ in range(reps):
            for name, condition in CONDITIONS.items():
                n += 1
                times[name].append(batch_ms(coord, client, tmp, n, count, condition))
    idle = statistics.median(times["idle"])
    rows = [[name, count, round(statistics.median(values), 2),
             round((statistics.median(values) - idle) * 1000 / count, 2)]
            for name, values in times.items()]
    report.table(f"a batch of {count} requests, C client -> C server on the shim "
                 f"(median of {reps})", ["", "requests", "batch ms", "µs per request over idle"],
                 rows)
    report.data.update(batch_ms=times, count=count)
    report.save()


if __name__ == "__main__":
    main()
