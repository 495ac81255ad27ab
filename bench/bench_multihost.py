"""18. Several hosts: activation over three hosts against one, and the clock offset's accuracy.

In the multi-host rig (tests/rig.py: network namespaces on a bridge, so root): the
coordinator on "base", and four idle agent processes (one publisher each on the faulted
topic) either all on "base" or two on "robot1" and two on "robot2" (started by their host
agents). Entry and exit of ``drop_messages`` are timed as in section 4; the figure is the
ratio of the medians, spread over one host. The hosts share one kernel and one clock, so
the link is a veth pair (no wire latency: the ratio shows what the spread itself costs).

Offset accuracy: the rig's hosts have one clock, so the true offset is 0 and what
``coord.hosts.clock(host, refresh=True)`` (the tightest of 5 round trips) and the node
agents' offsets (from their acks) report is their error; it must be within the stated
uncertainty (half the round trip).

Targets: spread/one-host median ratio ≤ 2 (entry); |offset| ≤ uncertainty every time.
Without root (no rig) the benchmark reports that and records nothing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH.parent))  # tests.rig

AGENTS = 4
PORT = 7447
TOPIC = "/bench"


def inside(args: argparse.Namespace) -> None:
    """On base: the coordinator, both layouts, the clock probes; results to --out."""
    from graphs import PYTHON, bench_node, spawn_idle_nodes, wait_until

    from faultplane import Coordinator, drop_messages

    reps = 10 if args.quick else 60
    result: dict[str, Any] = {}
    directory = Path(args.dir)
    with Coordinator(listen=args.listen, discovery_range="SUBNET", in_process_agent=False,
                     run_dir=directory / "run") as coord:
        wait_until(lambda: {"robot1", "robot2"} <= set(coord.hosts.names()), 60,
                   "the host agents")
        for layout in ("one host", "three hosts"):
            children: list[Any] = []
            if layout == "one host":
                children = spawn_idle_nodes(coord, AGENTS, topic=TOPIC)
            else:
                for i in range(AGENTS):
                    host = "robot1" if i % 2 == 0 else "robot2"
                    children.append(coord.spawn([PYTHON, bench_node("idle_node.py"), "--name",
                                                 f"spread{i}", "--topic", TOPIC], host=host))
            wait_until(lambda: sum(1 for a in coord.agents()
                                   if any(p["topic"] == TOPIC for p in a.publishers))
                       >= AGENTS, 90, f"{AGENTS} agents ({layout})")
            entry, exit_ = [], []
            for _ in range(reps):
                block = drop_messages(TOPIC, 1.0, coordinator=coord)
                t0 = time.perf_counter()
                block.__enter__()
                t1 = time.perf_counter()
                block.__exit__(None, None, None)
                t2 = time.perf_counter()
                entry.append((t1 - t0) * 1000)
                exit_.append((t2 - t1) * 1000)
                time.sleep(0.02)
            result[layout] = {"entry_ms": entry, "exit_ms": exit_}
            offsets = [(a.host, a.clock_offset, a.clock_uncertainty) for a in coord.agents()]
            result[layout]["agent_offsets"] = offsets
            if layout == "one host":
                coord.launcher.stop_all()
                wait_until(lambda: not coord.agents(), 30, "the one-host agents to leave")
        probes = []
        for _ in range(reps):
            for host in ("robot1", "robot2"):
                clock = coord.hosts.clock(host, refresh=True)
                probes.append((host, clock.offset, clock.uncertainty))
        result["host_offsets"] = probes
    Path(args.out).write_text(json.dumps(result))


def outside(args: argparse.Namespace) -> None:
    from report import Report, summarize

    from tests.helpers import FAULTPLANE, PYTHON, shell_env
    from tests.rig import Rig, RigUnavailable, unavailable_reason

    report = Report("multihost", "18. Several hosts", quick=args.quick)
    reason = unavailable_reason()
    if reason is not None:
        report.note(f"not run: {reason}")
        report.save()
        return
    with TemporaryDirectory() as tmp:
        directory = Path(tmp)
        try:
            rig = Rig(["base", "robot1", "robot2"], directory)
        except RigUnavailable as exc:
            report.note(f"not run: {exc}")
            report.save()
            return
        with rig:
            out = directory / "result.json"
            argv = [PYTHON, str(BENCH / "bench_multihost.py"), "--inside", "--dir", tmp,
                    "--listen", rig["base"].endpoint(PORT), "--out", str(out)]
            proc = rig["base"].popen(argv + (["--quick"] if args.quick else []),
                                     env=shell_env(), log=directory / "inside.log")
            session = directory / "run" / "session.json"
            deadline = time.monotonic() + 60
            while not session.exists() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            for host in ("robot1", "robot2"):
                rig[host].popen([FAULTPLANE, "host", "--session-file", str(session)],
                                env=shell_env(), log=directory / f"host-{host}.log")
            try:
                code = proc.wait(600)
            except subprocess.TimeoutExpired:
                code = -1
            if code != 0:
                print((directory / "inside.log").read_text()[-4000:])
                raise SystemExit(f"the benchmark inside the rig failed ({code})")
            result = json.loads(out.read_text())
    one, spread = result["one host"], result["three hosts"]
    rows = []
    for name, data in (("one host", one), ("three hosts", spread)):
        en, ex = summarize(data["entry_ms"]), summarize(data["exit_ms"])
        rows.append([name, en["n"], en["p50"], en["p99"], ex["p50"], ex["p99"]])
    report.table(f"ms per barrier, {AGENTS} agents", ["layout", "n", "entry p50", "entry p99",
                                                      "exit p50", "exit p99"], rows)
    ratio = summarize(spread["entry_ms"])["p50"] / summarize(one["entry_ms"])["p50"]
    report.target("entry median, three hosts / one host", ratio, 2.0, "x")
    probes = result["host_offsets"]
    errors = [abs(offset) * 1e6 for _, offset, _ in probes]
    bounds = [u * 1e6 for _, _, u in probes]
    within = sum(1 for e, b in zip(errors, bounds, strict=True) if e <= b)
    report.table("host agents' clock offset (true offset 0: one kernel clock), µs",
                 ["measure", "n", "p50", "p99", "max"],
                 [["|offset|", *(summarize(errors)[k] for k in ("n", "p50", "p99", "max"))],
                  ["uncertainty (RTT/2)",
                   *(summarize(bounds)[k] for k in ("n", "p50", "p99", "max"))]])
    agent_errors = [abs(o) * 1e6 for _, o, _ in spread["agent_offsets"] if o is not None]
    if agent_errors:
        report.note(f"node agents' offsets from their acks: |offset| max "
                    f"{max(agent_errors):.0f} µs over {len(agent_errors)} agents")
    report.target("probes with |offset| within the uncertainty", within / len(probes), 1.0,
                  "fraction", op=">=")
    report.data.update(result=result, ratio=ratio)
    report.save()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--dir", help=argparse.SUPPRESS)
    parser.add_argument("--listen", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.inside:
        inside(args)
    else:
        outside(args)


if __name__ == "__main__":
    main()
