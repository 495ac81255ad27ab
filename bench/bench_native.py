"""15. rmw_faultplane: the cost of a native process's publish on the shim.

A C probe (``nodes/native_publish_probe.c``, compiled here with the system compiler)
times blocks of ``rcl_publish`` of a small std_msgs/String without subscribers, in
processes started alternately (ABAB):

- bare: the ROS libraries and libpython, no shim (what a C node costs today);
- shim, idle: on rmw_faultplane with the relay (an agent of the run), no fault;
- shim, drop 1.0: every message dropped by the shim, so the publish is rcl, the
  numbering and the drop decision, without the middleware's write (an upper bound of
  the decision's cost).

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
from pathlib import Path

from graphs import wait_until
from report import Report

from faultplane import Coordinator, drop_messages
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    pairs, blocks, size = (2, 10, 2000) if args.quick else (6, 30, 5000)
    report = Report("native", "15. rmw_faultplane: publish cost in a native process",
                    quick=args.quick)
    samples: dict[str, list[float]] = {"bare": [], "shim": [], "drop": []}
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        exe = str(native.compile_c_node(BENCH / "nodes" / "native_publish_probe.c",
                                        Path(tmp) / "probe"))
        bare, shim = bare_environment(coord), coord.env(native=True)
        for i in range(pairs):
            order = ("bare", "shim") if i % 2 == 0 else ("shim", "bare")
            for name in order:
                argv = [exe, f"probe_{name}", "/bench_native", str(blocks), str(size)]
                samples[name] += probe(argv, bare if name == "bare" else shim)
            start = Path(tmp) / f"start{i}"
            child = coord.spawn([exe, "probe_drop", "/bench_native_drop", str(blocks),
                                 str(size), str(start)], native=True)
            coord.wait_for(["/probe_drop"], 60)
            wait_until(lambda: any(p["topic"] == "/bench_native_drop"
                                   for a in coord.agents() for p in a.publishers), 60,
                       "the probe's publisher")
            with drop_messages("/bench_native_drop", 1.0):
                start.write_text("1")
                if child.wait(300) != 0:
                    raise RuntimeError(f"drop probe failed: {child.log_tail(20)}")
            samples["drop"] += figures(child.log_path.read_text())
            report.note(f"pair {i + 1}/{pairs} done")
    medians = {k: statistics.median(v) for k, v in samples.items()}
    added_pct = 100 * (medians["shim"] - medians["bare"]) / medians["bare"]
    report.table("ns per rcl_publish of a small String, no subscriber (medians over "
                 f"{pairs * blocks} blocks of {size})",
                 ["configuration", "ns/publish", "vs bare"],
                 [["bare (no shim)", medians["bare"], "-"],
                  ["shim, relay connected, no fault", medians["shim"], f"{added_pct:+.2f} %"],
                  ["shim, drop 1.0 (no middleware write)", medians["drop"],
                   f"{100 * (medians['drop'] - medians['bare']) / medians['bare']:+.1f} %"]])
    report.data.update(samples=samples, medians=medians, pairs=pairs, blocks=blocks,
                       size=size, load=os.getloadavg())
    report.target("idle cost per publish on the shim (vs bare)", added_pct, 1.0, "%")
    report.target("drop decision (bound: the whole drop path per publish)",
                  medians["drop"] / 1000.0, 0.3, "µs")
    report.save()


if __name__ == "__main__":
    main()
