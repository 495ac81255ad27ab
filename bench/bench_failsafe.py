"""7. Fail-safe: from the coordinator's death (SIGKILL) or hang (SIGSTOP) to the stream's return.

Each repetition starts a coordinator in its own process (``nodes/coordinator_proc.py``),
three talkers with agents (1 kHz, stamped, one prefix each) and one listener without an
agent, all on one topic. The coordinator installs ``drop_messages(rate=1.0)``; once the
listener has heard nothing for a while, this process SIGKILLs (or SIGSTOPs) the
coordinator. Each talker's agent must notice the coordinator's liveliness token vanish
and remove its fault on its own. Per talker (agent):

- removed: the publish stamp of its first message the listener receives after the
  signal, minus the signal's time (when the agent's removal took effect, to within one
  publish period of 1 ms);
- received: that message's receive time minus the signal's time.

Targets: p99 ≤ 100 ms after SIGKILL and ≤ 1.5 s after SIGSTOP. The agents' Zenoh lease
is 1 s (``faultplane_agent.zenoh_link.LEASE_MS``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from graphs import PYTHON, bench_node, example_node, wait_until
from report import Report, summarize

import faultplane_agent
from faultplane_agent import protocol
from faultplane_agent.zenoh_link import LEASE_MS

TOPIC = "/failsafe"
TALKERS = 3
RATE_HZ = 1000.0


def read(path: Path) -> list[tuple[str, int, int]]:
    """(talker prefix, publish ns, receive ns) of every message the listener recorded."""
    out = []
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        parts = line.split(" ")
        if len(parts) != 2 or parts[0].count(":") != 2:
            continue
        prefix, _seq, stamp = parts[0].split(":")
        out.append((prefix, int(stamp), int(parts[1])))
    return out


def node_env(session: dict, agent: bool) -> dict[str, str]:
    env = dict(os.environ)
    for key in (protocol.ENV_ENDPOINT, protocol.ENV_SESSION, protocol.ENV_SECRET,
                protocol.ENV_SECRET_FILE):
        env.pop(key, None)
    env.update({"ROS_DOMAIN_ID": str(session["domain_id"]),
                "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"})
    if agent:
        env.update({protocol.ENV_ENDPOINT: session["endpoint"],
                    protocol.ENV_SESSION: session["session"],
                    protocol.ENV_SECRET_FILE: session["secret_file"],
                    "PYTHONPATH": faultplane_agent.bootstrap_dir()})
    return env


def one_rep(tmp: Path, sig: signal.Signals, rep: int) -> dict[str, list[float]]:
    """One coordinator, killed or stopped once: per talker, ms from the signal."""
    run_dir = tmp / f"{sig.name}-{rep}"
    out = run_dir / "listener.txt"
    names = [f"fs_talker{i}" for i in range(TALKERS)]
    coord = subprocess.Popen([PYTHON, bench_node("coordinator_proc.py"), "--run-dir",
                              str(run_dir), "--topic", TOPIC,
                              "--nodes", ",".join(f"/{n}" for n in names)],
                             start_new_session=True)
    nodes: list[subprocess.Popen[bytes]] = []
    try:
        wait_until((run_dir / "ready").exists, 60, "the coordinator process")
        session = json.loads((run_dir / "session.json").read_text())
        nodes.append(subprocess.Popen(
            [PYTHON, example_node("listener.py"), "--out", str(out), "--topic", TOPIC,
             "--name", "fs_listener"], env=node_env(session, agent=False),
            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        for i, name in enumerate(names):
            nodes.append(subprocess.Popen(
                [PYTHON, example_node("talker.py"), "--rate", str(RATE_HZ), "--topic", TOPIC,
                 "--name", name, "--prefix", f"t{i}", "--stamp"],
                env=node_env(session, agent=True), start_new_session=True,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        wait_until((run_dir / "installed").exists, 90, "the drop to be installed")

        def quiet() -> bool:  # no message for 0.3 s: every talker is faulted
            before = len(read(out))
            time.sleep(0.3)
            return len(read(out)) == before
        wait_until(quiet, 30, "the stream to fall silent")
        signalled_ns = time.time_ns()
        coord.send_signal(sig)

        def resumed() -> bool:
            seen = {p for p, stamp, _ in read(out) if stamp > signalled_ns}
            return len(seen) == TALKERS
        wait_until(resumed, 30, f"every talker's stream back after {sig.name}", interval=0.05)
        result: dict[str, list[float]] = {"removed_ms": [], "received_ms": []}
        messages = read(out)
        for i in range(TALKERS):
            first = min((m for m in messages if m[0] == f"t{i}" and m[1] > signalled_ns),
                        key=lambda m: m[1])
            result["removed_ms"].append((first[1] - signalled_ns) / 1e6)
            result["received_ms"].append((first[2] - signalled_ns) / 1e6)
        return result
    finally:
        if sig == signal.SIGSTOP:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(coord.pid, signal.SIGCONT)
        for proc in [coord, *nodes]:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    reps = 1 if args.quick else 8
    report = Report("failsafe", "7. Fail-safe after the coordinator dies or hangs",
                    quick=args.quick)
    results: dict[str, dict[str, list[float]]] = {
        s.name: {"removed_ms": [], "received_ms": []} for s in (signal.SIGKILL, signal.SIGSTOP)}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(reps):
            order = (signal.SIGKILL, signal.SIGSTOP) if rep % 2 == 0 else (
                signal.SIGSTOP, signal.SIGKILL)
            for sig in order:
                r = one_rep(Path(tmp), sig, rep)
                for key, values in r.items():
                    results[sig.name][key].extend(values)
            report.note(f"repetition {rep + 1}/{reps} done")
    rows = []
    for name, r in results.items():
        for key in ("removed_ms", "received_ms"):
            s = summarize(r[key])
            rows.append([f"{name}: {key.split('_')[0]}", s["n"], s["min"], s["p50"], s["p99"],
                         s["max"]])
    report.table(f"ms from the signal to each agent's fault being gone ({reps} coordinators per "
                 f"signal x {TALKERS} agents; lease {LEASE_MS} ms)",
                 ["signal: event", "n", "min", "p50", "p99", "max"], rows)
    report.data.update(results=results, reps=reps, talkers=TALKERS, lease_ms=LEASE_MS)
    report.target("SIGKILL: fault removed, p99",
                  summarize(results["SIGKILL"]["removed_ms"])["p99"], 100.0, "ms")
    report.target("SIGSTOP: fault removed, p99",
                  summarize(results["SIGSTOP"]["removed_ms"])["p99"], 1500.0, "ms")
    report.save()


if __name__ == "__main__":
    main()
