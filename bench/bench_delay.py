"""3. Delay scheduler accuracy and cost, against a ``threading.Timer``-per-message baseline.

Exercises ``faultplane_agent.interceptors.delay.DelayLine`` (the heap-scheduler design the
agent uses) and, as the baseline, the former design written out here: one
``threading.Timer`` per held message. A producer thread holds messages at a paced rate
(100 Hz, 1 kHz, 2 kHz, 5 kHz), delay 100 ms, jitter 0 or 50 ms.

- Lateness: release time minus the intended due time. For the DelayLine that is the due
  time it computed (with jitter, no earlier than its predecessor's: a topic is never
  reordered), read from its ``lateness`` record; for the baseline, the hold time plus the
  drawn offset.
- CPU: the design's CPU seconds per 10k messages: the producer thread's CPU inside
  ``hold`` (thread CPU clock around each call) plus every other thread of the process
  (process CPU minus the producer's and the stall probe thread's), minus the same
  measured for a design that holds nothing (``no-op``: the timing and the release
  callback themselves). The
  producer's pacing, which depends on how the machine schedules it, is left out.
- Stalls: this shared 2-core VM sometimes does not run a process for tens of ms. Two
  probes sleep 1 ms in a loop during the runs and record when they woke late: one in
  another process (``nodes/stall_probe.py``, threshold 2 ms: the machine stalled) and one
  thread in this process (threshold 8 ms, above the GIL's 5 ms switch interval: this
  process was not run). Lateness is reported raw, and net of the stalls inside each
  message's [due, release] window: net of the machine's, and net of both (the
  scheduler's own share; it cannot release while its process does not run).

Targets: p99 lateness ≤ 2 ms at 1 kHz and ≤ 5 ms at 5 kHz, and at least 10x less CPU per
message than the baseline.
"""

from __future__ import annotations

import argparse
import json
import random
import subprocess
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from graphs import PYTHON, bench_node
from report import Report, fmt, summarize

from faultplane_agent.interceptors.delay import DelayLine

DELAY_MS = 100.0


@dataclass
class Run:
    design: str
    rate_hz: float
    jitter_ms: float
    messages: int
    lateness_ms: list[float] = field(default_factory=list)
    net_lateness_ms: list[float] = field(default_factory=list)  # minus machine stalls
    own_lateness_ms: list[float] = field(default_factory=list)  # minus process stalls too
    dues: list[float] = field(default_factory=list)  # monotonic s, aligned with lateness_ms
    effective_ms: list[float] = field(default_factory=list)  # release minus hold
    cpu_s: float = 0.0  # the design's: inside hold + every other thread
    wall_s: float = 0.0
    released: int = 0
    overflowed: int = 0
    machine: dict = field(default_factory=dict)  # the stall probe's view of the run
    t0: float = 0.0  # monotonic start and end of the run
    t1: float = 0.0


class TimerPerMessage:
    """The baseline: every held message gets its own ``threading.Timer``."""

    def __init__(self, seed: int) -> None:
        self._rng = random.Random(seed)
        self.dues: list[float] = []  # in hold order

    def hold(self, ms: float, jitter_ms: float, release: Callable[[], None]) -> bool:
        offset = ms + (self._rng.uniform(-jitter_ms / 2, jitter_ms / 2) if jitter_ms else 0.0)
        self.dues.append(time.monotonic() + max(offset, 0.0) / 1000.0)
        timer = threading.Timer(max(offset, 0.0) / 1000.0, release)
        timer.daemon = True
        timer.start()
        return True


class NoOp:
    """Holds nothing: the producer's own CPU, subtracted from the designs' figures."""

    def hold(self, ms: float, jitter_ms: float, release: Callable[[], None]) -> bool:
        release()
        return True


class ThreadStallProbe:
    """Stalls of this process, seen by a thread of it that sleeps 1 ms in a loop."""

    def __init__(self, threshold_ms: float = 8.0) -> None:
        self.threshold_ms = threshold_ms
        self.stalls: list[list[float]] = []
        self.cpu_s = 0.0  # its own CPU so far (subtracted from the designs' CPU)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stall-probe", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        threshold = self.threshold_ms / 1000
        start = time.thread_time()
        while not self._stop.is_set():
            t0 = time.monotonic()
            time.sleep(0.001)
            t1 = time.monotonic()
            if t1 - t0 - 0.001 > threshold:
                self.stalls.append([t0 + 0.001, t1])
            self.cpu_s = time.thread_time() - start

    def finish(self) -> list[list[float]]:
        self._stop.set()
        self._thread.join(5)
        return self.stalls


def union(*interval_lists: list[list[float]]) -> list[list[float]]:
    """The union of several lists of [start, end] intervals, merged and sorted."""
    merged: list[list[float]] = []
    for s, e in sorted(i for lst in interval_lists for i in lst):
        if merged and s <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], e)
        else:
            merged.append([s, e])
    return merged


class StallProbe:
    """The machine's stalls during a run, seen from another process."""

    def __init__(self, tmp: str) -> None:
        self._out = f"{tmp}/stalls.json"
        self._stop = f"{tmp}/stop"
        self._proc = subprocess.Popen([PYTHON, bench_node("stall_probe.py"), "--out",
                                       self._out, "--stop-file", self._stop])
        time.sleep(0.2)  # let it start sleeping

    def finish(self) -> dict:
        open(self._stop, "w").close()
        self._proc.wait(30)
        with open(self._out) as fh:
            result: dict = json.load(fh)
        return result


def overlap(stalls: list[list[float]], start: float, end: float) -> float:
    """Seconds of ``stalls`` inside [start, end]."""
    total = 0.0
    for s, e in stalls:
        if s < end and e > start:
            total += min(e, end) - max(s, start)
    return total


def account_stalls(run: Run, machine: list[list[float]], process: list[list[float]]) -> None:
    """The probes' stalls during ``run``, and its lateness net of them."""
    def during(stalls: list[list[float]]) -> tuple[int, float]:
        inside = [(s, e) for s, e in stalls if s < run.t1 and e > run.t0]
        return len(inside), sum(min(e, run.t1) - max(s, run.t0) for s, e in inside) * 1000

    both = union(machine, process)
    run.machine = {"stalls": during(machine)[0], "stalled_ms": during(machine)[1],
                   "process_stalls": during(process)[0],
                   "process_stalled_ms": during(process)[1]}
    pairs = list(zip(run.dues, run.lateness_ms, strict=True))
    run.net_lateness_ms = [max(0.0, late - overlap(machine, due, due + late / 1000) * 1000)
                           for due, late in pairs]
    run.own_lateness_ms = [max(0.0, late - overlap(both, due, due + late / 1000) * 1000)
                           for due, late in pairs]


def run_once(design: str, rate_hz: float, jitter_ms: float, messages: int,
             probe: ThreadStallProbe | None = None) -> Run:
    run = Run(design, rate_hz, jitter_ms, messages)
    line: DelayLine | TimerPerMessage | NoOp
    if design == "DelayLine":
        line = DelayLine(f"/bench/{rate_hz:g}/{jitter_ms:g}")
        line.lateness = deque()  # keep every sample (the agent keeps the last 4096)
    elif design == "Timer":
        line = TimerPerMessage(seed=1)
    else:
        line = NoOp()
    holds = [0.0] * messages
    releases = [0.0] * messages
    done = threading.Event()
    count = [0]
    lock = threading.Lock()

    def release_of(i: int) -> Callable[[], None]:
        def release() -> None:
            releases[i] = time.monotonic()
            with lock:
                count[0] += 1
                if count[0] == messages:
                    done.set()
        return release

    period = 1.0 / rate_hz
    hold_cpu = 0.0
    thread_time = time.thread_time
    probe0 = probe.cpu_s if probe is not None else 0.0
    cpu0, main0, wall0 = time.process_time(), thread_time(), time.monotonic()
    start = run.t0 = time.monotonic()
    for i in range(messages):
        pause = start + i * period - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        holds[i] = time.monotonic()
        c0 = thread_time()
        held = line.hold(DELAY_MS, jitter_ms, release_of(i))
        hold_cpu += thread_time() - c0
        if not held:
            run.overflowed += 1  # never released
            with lock:
                count[0] += 1
                if count[0] == messages:
                    done.set()
    main_cpu = thread_time() - main0
    done.wait(DELAY_MS / 1000 + jitter_ms / 1000 + 30)
    probe_cpu = (probe.cpu_s if probe is not None else 0.0) - probe0
    run.cpu_s = (time.process_time() - cpu0) - main_cpu - probe_cpu + hold_cpu
    run.t1 = time.monotonic()
    run.wall_s = run.t1 - wall0
    run.released = count[0] - run.overflowed
    released = [r for r in releases if r]
    if isinstance(line, DelayLine):
        # FIFO: the line's lateness record is in hold order, like ``released``.
        late_s = list(line.lateness)
        dues = [r - late for r, late in zip(released, late_s, strict=False)]
    elif isinstance(line, TimerPerMessage):
        dues = [d for d, r in zip(line.dues, releases, strict=True) if r]
        late_s = [r - d for r, d in zip(released, dues, strict=True)]
    else:
        dues, late_s = [], []
    run.lateness_ms = [x * 1000.0 for x in late_s]
    run.dues = dues[:len(run.lateness_ms)]
    run.lateness_ms = run.lateness_ms[:len(run.dues)]
    run.effective_ms = [(r - h) * 1000.0 for h, r in zip(holds, releases, strict=True) if r]
    return run


def merge(parts: list[Run]) -> Run:
    """Runs of one design and configuration as one: samples pooled, the lower CPU."""
    first = parts[0]
    run = Run(first.design, first.rate_hz, first.jitter_ms, sum(r.messages for r in parts))
    for r in parts:
        run.lateness_ms += r.lateness_ms
        run.net_lateness_ms += r.net_lateness_ms
        run.own_lateness_ms += r.own_lateness_ms
        run.effective_ms += r.effective_ms
        run.released += r.released
        run.overflowed += r.overflowed
        run.wall_s += r.wall_s
    run.cpu_s = min(r.cpu_s / r.messages for r in parts) * run.messages
    run.machine = {
        "stalls": sum(r.machine["stalls"] for r in parts),
        "stalled_ms": sum(r.machine["stalled_ms"] for r in parts),
        "process_stalls": sum(r.machine["process_stalls"] for r in parts),
        "process_stalled_ms": sum(r.machine["process_stalled_ms"] for r in parts),
        "runs_cpu_s_per_10k": [r.cpu_s / r.messages * 10_000 for r in parts],
    }
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    # messages per run at each rate; every design runs twice (ABBA), the no-op reference
    # once with a quarter of the messages
    plan = ({100.0: 100, 1000.0: 1000, 5000.0: 2500} if args.quick else
            {100.0: 500, 1000.0: 5000, 2000.0: 5000, 5000.0: 10000})
    report = Report("delay", "3. Delay scheduler accuracy and cost", quick=args.quick)
    raw: list[list[Run]] = []  # per configuration and design: its runs
    with tempfile.TemporaryDirectory() as tmp:
        probe, thread_probe = StallProbe(tmp), ThreadStallProbe()
        try:
            for k, (rate, messages) in enumerate(plan.items()):
                for jitter in (0.0, 50.0):
                    first, second = (("DelayLine", "Timer") if (k + int(jitter > 0)) % 2 == 0
                                     else ("Timer", "DelayLine"))
                    raw.append([run_once("no-op", rate, jitter, max(100, messages // 4),
                                         thread_probe)])
                    parts: dict[str, list[Run]] = {first: [], second: []}
                    for design in (first, second, second, first):
                        parts[design].append(run_once(design, rate, jitter, messages,
                                                     thread_probe))
                        time.sleep(0.1)  # let stray timer threads finish
                    raw.extend(parts.values())
                    report.note(f"{rate:g} Hz, jitter {jitter:g} ms done")
        finally:
            machine = probe.finish()
            process_stalls = thread_probe.finish()
    for group in raw:
        for r in group:
            account_stalls(r, machine["stalls"], process_stalls)
    runs = [merge(group) for group in raw]
    report.note(f"stall probe (1 ms sleeps in another process): {machine['wakeups']} wake-ups, "
                f"overshoot p50 {machine['overshoot_ms']['p50']:.2f} ms, p99 "
                f"{machine['overshoot_ms']['p99']:.2f} ms, max "
                f"{machine['overshoot_ms']['max']:.1f} ms, {len(machine['stalls'])} stalls "
                f"over {machine['threshold_ms']:g} ms; in-process probe thread: "
                f"{len(process_stalls)} stalls over {thread_probe.threshold_ms:g} ms")
    report.note("CPU: the lower of the two runs of each design (a VM's CPU clock also counts "
                "the time its vCPU was preempted, which only ever adds)")

    rows = []
    summary = []
    noop_cpu = {(r.rate_hz, r.jitter_ms): r.cpu_s / r.messages for r in runs
                if r.design == "no-op"}
    for r in runs:
        if r.design == "no-op":
            continue
        late = summarize(r.lateness_ms)
        net = summarize(r.net_lateness_ms)
        own = summarize(r.own_lateness_ms)
        eff = summarize(r.effective_ms)
        net_cpu = (r.cpu_s / r.messages - noop_cpu[(r.rate_hz, r.jitter_ms)]) * 10_000
        entry = {"design": r.design, "rate_hz": r.rate_hz, "jitter_ms": r.jitter_ms,
                 "messages": r.messages, "released": r.released, "overflowed": r.overflowed,
                 "lateness_ms": late, "net_lateness_ms": net, "own_lateness_ms": own,
                 "effective_delay_ms": eff,
                 "cpu_s_per_10k": net_cpu,
                 "machine": r.machine}
        summary.append(entry)
        rows.append([r.design, f"{r.rate_hz:g}", f"{r.jitter_ms:g}", r.released, r.overflowed,
                     late["p50"], late["p99"], late["max"], net["p99"], own["p99"], own["max"],
                     eff["p50"], eff["max"], net_cpu, r.machine["stalled_ms"],
                     r.machine["process_stalled_ms"]])
    report.table(f"lateness (ms, release - due; net: minus the machine's stalls; own: minus "
                 f"the machine's and the process's), effective delay (ms, release - hold), "
                 f"CPU s per 10k messages, stalled ms seen by the probes; delay {DELAY_MS:g} ms",
                 ["design", "Hz", "jitter", "released", "overflow", "late p50",
                  "late p99", "late max", "net p99", "own p99", "own max", "eff. p50",
                  "eff. max", "CPU", "machine stalled", "process stalled"], rows)

    def find(design: str, rate: float, jitter: float) -> dict:
        return next(e for e in summary if e["design"] == design and e["rate_hz"] == rate
                    and e["jitter_ms"] == jitter)

    ratio_rows = []
    for rate in plan:
        for jitter in (0.0, 50.0):
            ours, timer = find("DelayLine", rate, jitter), find("Timer", rate, jitter)
            ratio = (timer["cpu_s_per_10k"] / ours["cpu_s_per_10k"]
                     if ours["cpu_s_per_10k"] > 0 else float("inf"))
            ratio_rows.append([f"{rate:g}", f"{jitter:g}", ours["cpu_s_per_10k"],
                               timer["cpu_s_per_10k"], f"{fmt(ratio, 1)}x"])
            for e in (ours, timer):
                e["cpu_ratio_timer_over_delayline"] = ratio
    report.table("the design's CPU seconds per 10k messages: DelayLine vs Timer",
                 ["rate Hz", "jitter ms", "DelayLine", "Timer", "Timer / DelayLine"], ratio_rows)
    machine["stalls"] = len(machine["stalls"])
    report.data.update(runs=summary, plan={str(k): v for k, v in plan.items()},
                       delay_ms=DELAY_MS, stall_probe=machine)

    for rate, bound in ((1000.0, 2.0), (5000.0, 5.0)):
        for jitter in (0.0, 50.0):
            e = find("DelayLine", rate, jitter)
            report.target(f"DelayLine p99 lateness at {rate:g} Hz, jitter {jitter:g} ms",
                          e["lateness_ms"]["p99"], bound, "ms")
            report.target("  same, net of the machine's stalls",
                          e["net_lateness_ms"]["p99"], bound, "ms")
            report.target("  same, net of the machine's and the process's stalls",
                          e["own_lateness_ms"]["p99"], bound, "ms")
    for rate in (1000.0, 5000.0):
        for jitter in (0.0, 50.0):
            report.target(f"CPU per message, Timer / DelayLine, {rate:g} Hz jitter {jitter:g}",
                          find("DelayLine", rate, jitter)["cpu_ratio_timer_over_delayline"],
                          10.0, "x", op=">=")
    for rate in (1000.0, 5000.0):
        report.histogram({f"{r.design}, jitter {r.jitter_ms:g} ms": r.lateness_ms for r in runs
                          if r.design != "no-op" and r.rate_hz == rate},
                         xlabel="lateness (ms): release - due", suffix=f"_lateness_{rate:g}hz",
                         title=f"Release lateness at {rate:g} Hz, delay {DELAY_MS:g} ms")
    rates = list(plan)
    report.lines(rates, {f"{d} p99, jitter {j:g}": [find(d, r, j)["lateness_ms"]["p99"]
                                                   for r in rates]
                         for d in ("DelayLine", "Timer") for j in (0.0, 50.0)},
                 xlabel="rate (Hz)", ylabel="p99 lateness (ms)", log_y=True, suffix="_p99",
                 title=f"p99 release lateness against rate, delay {DELAY_MS:g} ms")
    report.save()


if __name__ == "__main__":
    main()
