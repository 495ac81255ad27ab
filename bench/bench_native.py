"""15. rmw_faultplane: the cost of a native process's publish on the shim.

A C probe (``nodes/native_publish_probe.c``, compiled here with the system compiler)
times blocks of ``rcl_publish`` of a small std_msgs/String without subscribers, in
processes started alternately (ABAB):

- bare: the ROS libraries and libpython, no shim (what a C node costs today);
- shim, idle: on rmw_faultplane with the relay (an agent of the run), no fault;
- shim, drop 1.0: every message dropped by the shim, so the publish is rcl, the
  numbering and the drop decision, without the middleware's write (an upper bound of
  the decision's cost);
- shim, each traffic stage of issue 16 in C, set so that it decides on every message
  and the middleware still writes most of them: a burst drop (rate 0.5, burst 4: half
  dropped, so below bare), duplicate and reorder at rate 0 (the seeded decision, nothing
  copied or held), limit_rate at its top rate (the bucket; most messages dropped at this
  publish rate), limit_bandwidth at 10 GB/s (the link, after serializing the message
  for its length; all pass). Each row's ratio to bare is its per-message cost beside a
  bare publish.

Targets: idle cost at most 1 % of a bare publish; the drop decision at most 0.3 µs,
read off as the whole drop path (rcl's checks, the numbering, the decision: an upper
bound on the decision). The probe exits inside the drop block: the block reports its
agent lost, as it should.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path

from graphs import wait_until
from report import Report

from faultplane import (
    Coordinator,
    drop_messages,
    duplicate_messages,
    limit_bandwidth,
    limit_rate,
    reorder_messages,
)
from faultplane.faults.block import FaultBlock
from faultplane_agent import native

BENCH = Path(__file__).resolve().parent


def bare_environment(coord: Coordinator) -> dict[str, str]:
    """A native child's environment without the shim (the ROS libraries and libpython)."""
    env = coord.env(agent=False)
    shim = str(native.library_path())
    runtime = native.runtime_environment(env)
    env["LD_LIBRARY_PATH"] = runtime["LD_LIBRARY_PATH"]
    env["LD_PRELOAD"] = " ".join(p for p in runtime["LD_PRELOAD"].split() if p != shim)
    return env


def figures(output: str) -> list[float]:
    """The probe's JSON line among what it printed (Fast DDS writes on stdout too)."""
    for line in reversed(output.splitlines()):
        if line.startswith('{"ns_per_publish"'):
            values: list[float] = json.loads(line)["ns_per_publish"]
            return values
    raise RuntimeError(f"the probe printed no figures: {output[-2000:]}")


def probe(argv: list[str], env: dict[str, str]) -> list[float]:
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300,
                          check=False)
    if done.returncode != 0:
        raise RuntimeError(f"probe exited {done.returncode}: {done.stderr[-2000:]}")
    return figures(done.stdout)


# The faulted configurations: the fault each runs under (on the probe's topic).
FAULTED: dict[str, Callable[[str], FaultBlock]] = {
    "drop": lambda topic: drop_messages(topic, 1.0),
    "burst": lambda topic: drop_messages(topic, 0.5, seed=1, burst=4.0),
    "duplicate": lambda topic: duplicate_messages(topic, 0.0, seed=1),
    "reorder": lambda topic: reorder_messages(topic, 0.0, seed=1),
    "limit_rate": lambda topic: limit_rate(topic, 100_000.0),
    "limit_bandwidth": lambda topic: limit_bandwidth(topic, 10e9),
}
ROWS = {
    "drop": "shim, drop 1.0 (no middleware write)",
    "burst": "shim, burst drop 0.5 / 4 (half written)",
    "duplicate": "shim, duplicate 0.0 (decision only)",
    "reorder": "shim, reorder 0.0 (decision only)",
    "limit_rate": "shim, limit_rate 100 kHz (bucket; most dropped)",
    "limit_bandwidth": "shim, limit_bandwidth 10 GB/s (serialized for its size)",
}


def faulted(coord: Coordinator, exe: str, start: Path, name: str,
            block: Callable[[str], FaultBlock], blocks: int, size: int) -> list[float]:
    """The probe's figures publishing under ``block`` (the probe waits for ``start``,
    written once the fault is installed, and exits inside the block)."""
    topic = f"/bench_native_{name}"
    child = coord.spawn([exe, f"probe_{name}", topic, str(blocks), str(size), str(start)],
                        native=True)
    coord.wait_for([f"/probe_{name}"], 60)
    wait_until(lambda: any(p["topic"] == topic for a in coord.agents() for p in a.publishers),
               60, "the probe's publisher")
    with block(topic):
        start.write_text("1")
        if child.wait(300) != 0:
            raise RuntimeError(f"{name} probe failed: {child.log_tail(20)}")
    return figures(child.log_path.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    pairs, blocks, size = (2, 10, 2000) if args.quick else (6, 30, 5000)
    report = Report("native", "15. rmw_faultplane: publish cost in a native process",
                    quick=args.quick)
    samples: dict[str, list[float]] = {"bare": [], "shim": [], **{k: [] for k in FAULTED}}
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        exe = str(native.compile_c_node(BENCH / "nodes" / "native_publish_probe.c",
                                        Path(tmp) / "probe"))
        bare, shim = bare_environment(coord), coord.env(native=True)
        for i in range(pairs):
            order = ("bare", "shim") if i % 2 == 0 else ("shim", "bare")
            for name in order:
                argv = [exe, f"probe_{name}", "/bench_native", str(blocks), str(size)]
                samples[name] += probe(argv, bare if name == "bare" else shim)
            for name, block in FAULTED.items():
                samples[name] += faulted(coord, exe, Path(tmp) / f"start_{name}{i}", name,
                                         block, blocks, size)
            report.note(f"pair {i + 1}/{pairs} done")
    medians = {k: statistics.median(v) for k, v in samples.items()}
    def vs_bare(name: str) -> float:
        return 100 * (medians[name] - medians["bare"]) / medians["bare"]

    added_pct = vs_bare("shim")
    report.table("ns per rcl_publish of a small String, no subscriber (medians over "
                 f"{pairs * blocks} blocks of {size})",
                 ["configuration", "ns/publish", "vs bare"],
                 [["bare (no shim)", medians["bare"], "-"],
                  ["shim, relay connected, no fault", medians["shim"], f"{added_pct:+.2f} %"],
                  *([ROWS[k], medians[k], f"{vs_bare(k):+.1f} %"] for k in FAULTED)])
    report.data.update(samples=samples, medians=medians, pairs=pairs, blocks=blocks,
                       size=size, load=os.getloadavg())
    report.target("idle cost per publish on the shim (vs bare)", added_pct, 1.0, "%")
    report.target("drop decision (bound: the whole drop path per publish)",
                  medians["drop"] / 1000.0, 0.3, "µs")
    report.save()


if __name__ == "__main__":
    main()
