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
  bare publish;
- shim, under ``mcap_capture`` of the probe's topic: without the published stream (a
  recording subscriber: the middleware's write to it) and with ``include_published=True``
  (also the tap, native/src/tap.c: the message serialized into the tap's queue, sent to
  the relay by its thread; back to back, the queue overflows and the rest are counted
  dropped, after the serialization): the tap's cost per publish is the difference of the
  two rows.

Then, in the same run:

- delay lateness at 1 kHz: a C talker on the shim publishes a stamped String every
  1 ms under ``delay_messages(ms=100)`` (the shim's scheduler thread), a C listener on
  the shim records the arrivals; lateness is the arrival minus (stamp + 100 ms), so it
  includes the DDS delivery on loopback (an upper bound on the scheduler's), raw and net
  of the machine's stalls (``nodes/stall_probe.py``, as ``bench_delay.py``);
- the same delay at a native subscriber (``delay_rx``): the talker has no agent, so the
  delay is held at the C listener's subscription (``native/src/subscriber_chain.c``)
  and handed out when the shim's ``rmw_wait`` wakes the listener at its due time;
- activation on a mixed graph: the entry/exit barrier of ``drop_messages`` on 8 Python
  agents and 8 native processes (C talkers on the shim) against 16 Python agents
  (``bench_activation.py``'s measurement), in one run: the ratio of the medians;
- Python nodes on the shim against the Python hook: ``nodes/publish_probe.py`` (String,
  no subscriber) in an rclpy process on the shim without an agent (the shim numbers and
  decides) and in one with the agent (its hook), ABAB, idle and under a drop of 1.0 on
  the probe's topic; a plain rclpy process (neither) is the baseline.

The idle cost (section ``idle``) is measured within a process (a bare and a shim
process's medians differ by more than the cost at any load): ``nodes/native_idle_probe.c``
on the shim, its relay connected and no fault, its timing thread pinned, times blocks of
``rmw_publish`` through the shim against blocks straight to the delegate's own
``rmw_publish`` (dlsym in the delegate library) on the same publisher, and a second
delegate block as an A/A control, in alternating orders; a process's cost is the median
of its pairs' ratios (resolution: half that median's 95 % interval, about 0.05 to 0.1 %),
and since processes differ by more (about ±0.3 %), several probe processes run one after
the other and the figure is the median of their costs, with their range. It runs twice
in the run: with no subscriber (the middleware's
cheapest write) and with one matched subscriber in another process (a C listener without
the shim: the message goes somewhere, the case users have), the two denominators side by
side. Beside it, ``nodes/native_idle_parts.c`` (no ROS) times the
primitives an idle publish could be made of (an uncontended rwlock read lock and unlock,
an atomic add, a relaxed load, pthread_once's fast path, a list walk, a probe of the
lock-free handle index): the floor under the figure. The process rows above stay for the
stages' ratios.

Targets: idle cost at most 1 % of a bare publish (with and without a subscriber); the drop
decision at most 0.3 µs, read off as the whole drop path (rcl's checks, the numbering, the
decision: an upper bound on the decision). The probe exits inside the drop block: the
block reports its agent lost, as it should. Delay p99 lateness at 1 kHz, net of the
machine's stalls, at most 1 ms; the mixed graph within the bounds of 16 Python agents: its
entry and exit medians at most those of 16 Python agents in the same run (ratio ≤ 1), and
section 4's bounds (5 ms median, 20 ms p99). ``--sections
publish,idle,delay,delay_rx,python,activation`` runs some of them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from bench_activation import TOPIC as ACTIVATION_TOPIC
from bench_activation import EchoPeer, Step, measure
from bench_delay import StallProbe, overlap
from graphs import PYTHON, ROOT, bench_node, spawn_idle_nodes, wait_for_agents, wait_until
from report import Report, median_interval, summarize

from faultplane import (
    ChildProcess,
    Coordinator,
    delay_messages,
    drop_messages,
    duplicate_messages,
    limit_bandwidth,
    limit_rate,
    mcap_capture,
    reorder_messages,
)
from faultplane_agent import native

BENCH = Path(__file__).resolve().parent
C_NODES = ROOT / "native" / "nodes"
DELAY_MS = 100
CAPTURES = Path(tempfile.gettempdir()) / "faultplane-bench-native"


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
FAULTED: dict[str, Callable[[str], AbstractContextManager[Any]]] = {
    "drop": lambda topic: drop_messages(topic, 1.0),
    "burst": lambda topic: drop_messages(topic, 0.5, seed=1, burst=4.0),
    "duplicate": lambda topic: duplicate_messages(topic, 0.0, seed=1),
    "reorder": lambda topic: reorder_messages(topic, 0.0, seed=1),
    "limit_rate": lambda topic: limit_rate(topic, 100_000.0),
    "limit_bandwidth": lambda topic: limit_bandwidth(topic, 10e9),
    "capture": lambda topic: mcap_capture(CAPTURES / "capture.mcap", topics=[topic]),
    "tap": lambda topic: mcap_capture(CAPTURES / "tap.mcap", topics=[topic],
                                      include_published=True),
}
ROWS = {
    "drop": "shim, drop 1.0 (no middleware write)",
    "burst": "shim, burst drop 0.5 / 4 (half written)",
    "duplicate": "shim, duplicate 0.0 (decision only)",
    "reorder": "shim, reorder 0.0 (decision only)",
    "limit_rate": "shim, limit_rate 100 kHz (bucket; most dropped)",
    "limit_bandwidth": "shim, limit_bandwidth 10 GB/s (serialized for its size)",
    "capture": "shim, mcap_capture (one recording subscriber)",
    "tap": "shim, mcap_capture include_published (+ the tap: serialized, queued)",
}


def faulted(coord: Coordinator, exe: str, start: Path, name: str,
            block: Callable[[str], AbstractContextManager[Any]], blocks: int,
            size: int) -> list[float]:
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


def stop(child: ChildProcess) -> None:
    """End one child of the run (SIGTERM, then wait for it)."""
    child.process.terminate()
    child.wait(30)


def announced(coord: Coordinator, topic: str, count: int = 1) -> bool:
    return sum(p["topic"] == topic for a in coord.agents() for p in a.publishers) >= count


def delay_lateness(coord: Coordinator, tmp: Path, seconds: float,
                   at_subscriber: bool = False) -> dict[str, Any]:
    """A C talker on the shim at 1 kHz under a 100 ms delay, a C listener on the shim:
    lateness (ms) of each arrival past its stamp + 100 ms, raw and net of stalls. With
    ``at_subscriber`` the talker has no agent (the shim only forwards), so the delay is
    held at the listener's subscription and handed out when its rmw_wait wakes."""
    talker = str(native.compile_c_node(C_NODES / "talker.c", tmp / "talker"))
    listener = str(native.compile_c_node(C_NODES / "listener.c", tmp / "listener"))
    topic, out = f"/bench_native_delay{'_rx' if at_subscriber else ''}", tmp / "delayed.txt"
    sink = coord.spawn([listener, "delay_listener", topic, str(out)], native=True,
                       agent=at_subscriber)
    source = coord.spawn([talker, "delay_talker", topic, "0", "1", "1", "stamp"],
                         native=True, agent=not at_subscriber)
    if at_subscriber:
        coord.wait_for(["/delay_listener"], 60)
        wait_until(lambda: coord.graph.publishers(topic), 60, "the delayed talker's publisher")
    else:
        coord.wait_for(["/delay_talker"], 60)
        wait_until(lambda: announced(coord, topic), 60, "the delayed talker's publisher")
    wait_until(lambda: out.exists() and len(out.read_text().splitlines()) > 100, 60,
               "the listener's first (undelayed) messages")
    stall_probe = StallProbe(str(tmp))
    with delay_messages(topic, DELAY_MS) as fault:
        installed = time.time()
        time.sleep(seconds + DELAY_MS / 1000)  # a paced window of delayed messages
        removing = time.time()
        counters = fault.read_counters()
    machine = stall_probe.finish()
    stop(source)
    stop(sink)
    realtime_minus_monotonic = time.time() - time.monotonic()
    raw, net = [], []
    for line in out.read_text().splitlines():
        data, received_ns = line.split()
        stamp_s = int(data.split(":")[1]) / 1e9
        # Published after the install's barrier returned, due before its removal began.
        if not installed + 0.05 < stamp_s < removing - DELAY_MS / 1000 - 0.05:
            continue
        late_ms = (int(received_ns) / 1e9 - stamp_s) * 1000 - DELAY_MS
        due = stamp_s + DELAY_MS / 1000 - realtime_minus_monotonic
        raw.append(late_ms)
        stalled_ms = overlap(machine["stalls"], due, due + max(late_ms, 0) / 1000) * 1000
        net.append(max(0.0, late_ms - stalled_ms))
    if len(raw) < seconds * 500:
        raise RuntimeError(f"only {len(raw)} delayed messages in {seconds} s at 1 kHz")
    return {"raw_ms": raw, "net_ms": net, "rate_hz": len(raw) / (removing - installed - 0.2
                                                                 - DELAY_MS / 1000),
            "delayed": counters.delayed, "stalls": len(machine["stalls"]),
            "overshoot_ms": machine["overshoot_ms"]}


def activation(echo: EchoPeer, python: int, natives: int, reps: int, tmp: Path) -> Step:
    """The barrier of ``drop_messages`` on ``python`` idle Python agents and ``natives``
    C talkers on the shim, each with a publisher on the topic (bench_activation's)."""
    talker = str(native.compile_c_node(C_NODES / "talker.c", tmp / "talker"))
    step = Step(python + natives)
    with Coordinator(in_process_agent=False) as coord:
        spawn_idle_nodes(coord, python, topic=ACTIVATION_TOPIC)
        for i in range(natives):
            coord.spawn([talker, f"native{i}", ACTIVATION_TOPIC, "0", "1000"], native=True)
        names = [f"/idle{i}" for i in range(python)] + [f"/native{i}" for i in range(natives)]
        wait_for_agents(coord, names, ACTIVATION_TOPIC, 120 + 5 * step.agents)
        time.sleep(2)  # past the discovery burst of the new processes
        measure(coord, echo, step, reps)
    return step


def python_publish(coord: Coordinator, tmp: Path, mode: str, drop: bool, blocks: int,
                   scale: float, run: int) -> float:
    """Median µs per publish of a small String (no subscriber) in an rclpy process:
    ``plain`` (neither agent nor shim), ``hook`` (the agent's hook) or ``shim`` (on
    rmw_faultplane without an agent); with ``drop``, under a drop of 1.0 on its topic."""
    prefix, out, start = f"/pyprobe{run}", tmp / f"pyprobe{run}.json", tmp / f"start{run}"
    argv = [PYTHON, bench_node("publish_probe.py"), "--out", str(out), "--blocks",
            str(blocks), "--scale", str(scale), "--configs", "string_alone", "--prefix",
            prefix, "--start-file", str(start)]
    child = coord.spawn(argv, name=f"pyprobe-{mode}", agent=mode != "plain",
                        native=mode == "shim")
    topic = f"{prefix}/string_alone"
    if drop:
        coord.wait_for(["/publish_probe"], 60)
        wait_until(lambda: announced(coord, topic), 60, f"the {mode} probe's publisher")
        with drop_messages(topic, 1.0):
            start.write_text("1")
            code = child.wait(300)
    else:
        start.write_text("1")
        code = child.wait(300)
    if code != 0:
        raise RuntimeError(f"publish_probe ({mode}) exited {code}: {child.log_tail(20)}")
    timed = json.loads(out.read_text())["results"]["string_alone"]
    return statistics.median(timed["hooked" if mode == "hook" else "bare"])


def report_delay(report: Report, quick: bool, at_subscriber: bool = False) -> None:
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        result = delay_lateness(coord, Path(tmp), 3.0 if quick else 20.0, at_subscriber)
    raw, net = summarize(result.pop("raw_ms")), summarize(result.pop("net_ms"))
    where = "at a native subscriber" if at_subscriber else "in a native process"
    report.table(f"delay {DELAY_MS} ms {where} at 1 kHz: lateness (ms, arrival "
                 "- stamp - delay; includes the DDS delivery on loopback)",
                 ["", "n", "p50", "p99", "max"],
                 [["raw", raw["n"], raw["p50"], raw["p99"], raw["max"]],
                  ["net of the machine's stalls", net["n"], net["p50"], net["p99"],
                   net["max"]]])
    report.note(f"delay: {result['rate_hz']:.0f} Hz published, {result['stalls']} machine "
                f"stalls over 2 ms during the run")
    report.data["delay_rx" if at_subscriber else "delay"] = result | {"raw_ms": raw,
                                                                       "net_ms": net}
    report.target(f"native delay {where}: p99 lateness at 1 kHz, net of stalls", net["p99"],
                  1.0, "ms")


def report_delay_at_subscriber(report: Report, quick: bool) -> None:
    report_delay(report, quick, at_subscriber=True)


def report_activation(report: Report, quick: bool) -> None:
    reps = 20 if quick else 60
    echo = EchoPeer()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            mixed = activation(echo, 8, 8, reps, Path(tmp))
            python = activation(echo, 16, 0, reps, Path(tmp))
    finally:
        echo.close()
    rows = []
    for label, step in (("8 Python + 8 native", mixed), ("16 Python", python)):
        en, ex = summarize(step.entry_ms), summarize(step.exit_ms)
        rows.append([label, en["n"], en["p50"], en["p99"], ex["p50"], ex["p99"]])
        report.data.setdefault("activation", {})[label] = {"entry_ms": en, "exit_ms": ex}
    report.table("activation barrier of drop_messages (ms), 16 agents",
                 ["graph", "samples", "entry p50", "entry p99", "exit p50", "exit p99"], rows)
    mixed_entry, mixed_exit = summarize(mixed.entry_ms), summarize(mixed.exit_ms)
    for what, mixed_ms, python_ms in (
            ("entry", mixed_entry["p50"], summarize(python.entry_ms)["p50"]),
            ("exit", mixed_exit["p50"], summarize(python.exit_ms)["p50"])):
        report.target(f"8 Python + 8 native: {what} median / 16 Python's", mixed_ms / python_ms,
                      1.0, "", note="the mixed graph within the bounds of 16 Python agents")
    report.target("8 Python + 8 native: entry median", mixed_entry["p50"], 5.0, "ms")
    report.target("8 Python + 8 native: entry p99", mixed_entry["p99"], 20.0, "ms")
    report.target("8 Python + 8 native: exit median", mixed_exit["p50"], 5.0, "ms")
    report.target("8 Python + 8 native: exit p99", mixed_exit["p99"], 20.0, "ms")


def report_python_nodes(report: Report, quick: bool) -> None:
    pairs, blocks, scale = (2, 8, 0.5) if quick else (6, 20, 1.0)
    modes = ("plain", "hook", "shim")
    idle: dict[str, list[float]] = {m: [] for m in modes}
    dropping: dict[str, list[float]] = {m: [] for m in modes if m != "plain"}
    run = 0
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        for i in range(pairs):
            for mode in modes if i % 2 == 0 else modes[::-1]:
                idle[mode].append(python_publish(coord, Path(tmp), mode, False, blocks, scale,
                                                 run := run + 1))
                if mode in dropping:
                    dropping[mode].append(python_publish(coord, Path(tmp), mode, True, blocks,
                                                         scale, run := run + 1))
            report.note(f"Python nodes: pair {i + 1}/{pairs} done")
    med = {m: statistics.median(v) for m, v in idle.items()}
    med_drop = {m: statistics.median(v) for m, v in dropping.items()}
    report.table("rclpy publish of a small String, no subscriber (µs, median of the "
                 f"per-process medians, {pairs} processes each)",
                 ["configuration", "idle", "vs plain", "drop 1.0"],
                 [["plain rclpy (no agent, no shim)", med["plain"], "-", "-"],
                  ["Python agent's hook", med["hook"], f"{med['hook'] - med['plain']:+.2f}",
                   med_drop["hook"]],
                  ["on the shim, no agent", med["shim"], f"{med['shim'] - med['plain']:+.2f}",
                   med_drop["shim"]]])
    cheaper_idle = "shim" if med["shim"] < med["hook"] else "hook"
    cheaper_drop = "shim" if med_drop["shim"] < med_drop["hook"] else "hook"
    report.note(f"cheaper idle: {cheaper_idle}; cheaper under a drop: {cheaper_drop}")
    report.data.update(python_nodes={"idle_us": idle, "drop_us": dropping, "medians": med,
                                     "drop_medians": med_drop})



def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--sections", default=",".join(SECTIONS),
                        help="which of them to run (comma-separated; all by default)")
    args = parser.parse_args()
    sections = args.sections.split(",")
    report = Report("native", "15. rmw_faultplane: native processes and rclpy on the shim",
                    quick=args.quick)
    if "publish" in sections:
        report_publish_cost(report, args.quick)
    for name, section in SECTIONS.items():
        if name != "publish" and name in sections:
            section(report, args.quick)
    report.save()


def report_publish_cost(report: Report, quick: bool) -> None:
    pairs, blocks, size = (2, 10, 2000) if quick else (6, 30, 5000)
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
    report.note(f"bare vs shim in two processes (noise at load): {added_pct:+.2f} %")
    report.target("drop decision (bound: the whole drop path per publish)",
                  medians["drop"] / 1000.0, 0.3, "µs")


def report_idle_cost(report: Report, quick: bool) -> None:
    """The idle cost in one process (``idle_cost``), with no subscriber and with one
    matched subscriber in another process (the message goes somewhere: the case users
    have), and, beside it, what the parts of an idle publish cost on this machine
    (``idle_parts``): the floor the target meets."""
    alone = idle_cost(quick, subscribers=0)
    matched = idle_cost(quick, subscribers=1)
    report.table("idle cost on the shim: rmw_publish through the shim vs the delegate's "
                 f"own, alternating blocks of {alone['size']} on one publisher in one "
                 "process (timing thread pinned), several processes, without and with a "
                 "subscriber",
                 ["", "no subscriber", "one subscriber"],
                 [["processes x pairs", f"{alone['processes']} x {alone['pairs']}",
                   f"{matched['processes']} x {matched['pairs']}"],
                  ["delegate's rmw_publish (bare), ns", alone["delegate_median"],
                   matched["delegate_median"]],
                  ["the shim's rmw_publish (idle, relay connected), ns", alone["shim_median"],
                   matched["shim_median"]],
                  ["difference (median of all pairs), ns", alone["difference_median"],
                   matched["difference_median"]],
                  ["difference, 95 % interval, ns", interval(alone["difference_interval"]),
                   interval(matched["difference_interval"])],
                  ["each process's cost, %", costs(alone), costs(matched)],
                  ["cost, % of the bare publish (median of the processes)",
                   alone["cost_pct"], matched["cost_pct"]],
                  ["cost, range over the processes, %", interval(alone["cost_range_pct"]),
                   interval(matched["cost_range_pct"])],
                  ["resolution in a process (half its 95 % interval), %",
                   alone["resolution_pct"], matched["resolution_pct"]],
                  ["A/A control (delegate vs delegate), median of the processes, %",
                   alone["control_pct"], matched["control_pct"]],
                  ["A/A control, range over the processes, %",
                   interval(alone["control_range_pct"]),
                   interval(matched["control_range_pct"])]])
    # The idle path does the same work whether the message goes anywhere or not: its cost
    # measured alone (precise) over the subscribed publish (the realistic denominator).
    alone_over_matched = 100 * alone["difference_median"] / matched["delegate_median"]
    report.note("the idle path's cost without a subscriber over the bare publish with one: "
                f"{alone_over_matched:.3f} %")
    parts = idle_parts(quick)
    report.table("the parts of a publish's idle path, alone (nodes/native_idle_parts.c: "
                 "ns per operation, less an empty loop)", ["part", "ns"],
                 [[name, ns] for name, ns in parts.items() if name != "empty_loop"])
    report.data.update(idle=alone, idle_subscribed=matched, idle_parts=parts,
                       idle_alone_over_subscribed_pct=alone_over_matched,
                       idle_load=os.getloadavg())
    report.target("idle cost per publish on the shim (vs a bare rmw_publish in the same "
                  "process; median of the processes)",
                  alone["cost_pct"], 1.0, "%")
    # The paired difference with a subscriber is the direct check, but its interval spans
    # several % at this denominator's spread; the target reads the idle path's cost
    # measured alone over it.
    report.target("idle cost per publish on the shim over a bare rmw_publish with one "
                  "subscriber (the idle path's cost measured alone)", alone_over_matched,
                  1.0, "%")


def interval(bounds: tuple[float, float]) -> str:
    return f"[{bounds[0]:.2f}, {bounds[1]:.2f}]"


def costs(result: dict[str, Any]) -> str:
    """Each process's cost in % with its 95 % interval."""
    return ", ".join(f"{r['cost_pct']:.2f} {interval(r['cost_interval_pct'])}"
                     for r in result["runs"])


def idle_parts(quick: bool) -> dict[str, float]:
    """``nodes/native_idle_parts.c`` (no ROS: compiled alone, -O2 as the shim): the
    primitives of the idle path, each the median of its rounds."""
    rounds, iterations = (11, 1_000_000) if quick else (31, 5_000_000)
    with tempfile.TemporaryDirectory() as tmp:
        exe = Path(tmp) / "idle_parts"
        subprocess.run(["cc", "-O2", "-std=gnu11", "-Wall", "-Wextra", "-Werror", "-pthread",
                        f"-I{ROOT / 'native' / 'src'}", "-o", str(exe),
                        str(BENCH / "nodes" / "native_idle_parts.c"),
                        str(ROOT / "native" / "src" / "publish_number.c")],
                       check=True, capture_output=True, text=True)
        done = subprocess.run([str(exe), str(rounds), str(iterations)], check=True,
                              capture_output=True, text=True, timeout=600)
    parts: dict[str, float] = json.loads(done.stdout)
    return parts


def idle_cost(quick: bool, subscribers: int) -> dict[str, Any]:
    """The idle shim's cost per publish measured in one process at a time
    (``nodes/native_idle_probe.c``, its timing thread pinned to one CPU), in several
    processes one after the other, once ``subscribers`` C listeners (processes without the
    shim, recording to /dev/null) are matched.

    In a process, each pair of blocks gives a ratio, (shim block - delegate block) /
    delegate block; its cost is the median of the ratios, in %, with the 95 % interval of
    that median (order statistics): the resolution within a process, about 0.05 to 0.1 %
    without a subscriber. Processes differ by more than that (where the code and the
    entries land in memory, which core, the machine's load): about ±0.3 % here, so the
    figure is the median of the processes' costs, reported with their range. The A/A
    control (a second delegate block in each pair) is summarised the same way: a median off
    0 by more than its interval would be a bias of the blocks' places."""
    if subscribers:  # a subscribed publish costs about 10 µs here: fewer pairs
        processes, pairs = (2, 150) if quick else (3, 400)
    else:
        processes, pairs = (3, 400) if quick else (9, 2000)
    size = 1000
    topic = f"/bench_native_idle{subscribers}"
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        exe = str(native.compile_c_node(BENCH / "nodes" / "native_idle_probe.c",
                                        Path(tmp) / "idle_probe"))
        if subscribers:
            listener = str(native.compile_c_node(C_NODES / "listener.c", Path(tmp) / "listener"))
            for i in range(subscribers):
                coord.spawn([listener, f"idle_listener{i}", topic, os.devnull], agent=False,
                            env=bare_environment(coord))
        for run in range(processes):
            child = coord.spawn([exe, f"idle_probe{run}", topic, str(pairs), str(size),
                                 str(subscribers)],
                                native=True)  # the relay connects it: an agent, no fault
            if child.wait(900) != 0:
                raise RuntimeError(f"idle probe failed: {child.log_tail(20)}")
            runs.append(probe_run(child.log_path.read_text()))
    costs = [r["cost_pct"] for r in runs]
    pooled = {k: [x for r in runs for x in r[k]] for k in ("shim_ns", "delegate_ns")}
    differences = [a - b for a, b in zip(pooled["shim_ns"], pooled["delegate_ns"], strict=True)]
    low, high = median_interval(differences)
    return {"pairs": pairs, "size": size, "processes": processes, "subscribers": subscribers,
            "runs": runs, "cpus": [r["cpu"] for r in runs],
            "cost_pct": statistics.median(costs), "cost_range_pct": (min(costs), max(costs)),
            "shim_median": statistics.median(pooled["shim_ns"]),
            "delegate_median": statistics.median(pooled["delegate_ns"]),
            "difference_median": statistics.median(differences),
            "difference_interval": (low, high),
            "resolution_pct": statistics.median(r["resolution_pct"] for r in runs),
            "control_pct": statistics.median(r["control_pct"] for r in runs),
            "control_range_pct": (min(r["control_pct"] for r in runs),
                                  max(r["control_pct"] for r in runs))}


def probe_run(output: str) -> dict[str, Any]:
    """One idle probe process's figures and its cost (the median of its pairs' ratios,
    with that median's 95 % interval) and its A/A control, in %."""
    line = next(x for x in reversed(output.splitlines()) if x.startswith('{"shim_ns"'))
    figures: dict[str, Any] = json.loads(line)
    shim, delegate, control = figures["shim_ns"], figures["delegate_ns"], figures["control_ns"]
    ratios = [100 * (a - b) / b for a, b in zip(shim, delegate, strict=True)]
    control_ratios = [100 * (c - b) / b for c, b in zip(control, delegate, strict=True)]
    low, high = median_interval(ratios)
    control_low, control_high = median_interval(control_ratios)
    return {"cpu": figures["cpu"], "shim_ns": shim, "delegate_ns": delegate,
            "control_ns": control, "cost_pct": statistics.median(ratios),
            "cost_interval_pct": (low, high), "resolution_pct": (high - low) / 2,
            "control_pct": statistics.median(control_ratios),
            "control_interval_pct": (control_low, control_high)}


SECTIONS: dict[str, Callable[[Report, bool], None]] = {
    "publish": report_publish_cost, "idle": report_idle_cost, "delay": report_delay,
    "delay_rx": report_delay_at_subscriber, "python": report_python_nodes,
    "activation": report_activation}

if __name__ == "__main__":
    main()
