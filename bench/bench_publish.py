"""1. Publish-path overhead with no fault active: a process without the agent vs with it.

Child processes (``nodes/publish_probe.py``) time ``publish`` of a small std_msgs/String
and of a 100 KiB sensor_msgs/PointCloud2, on a topic without subscribers and on one with
a subscriber in another process. Children with and without an agent are started
alternately (ABAB). Two figures per configuration:

- process A/B: median µs per publish in processes without the agent vs with it (what a
  node pays, everything included: the hook, the agent's threads, its imports);
- in-process A/B: in the processes with an agent, the hooked ``publish`` vs the class's
  ``publish`` on the same publisher, block by block (no subscriber) or call by call
  (paced, with a subscriber): the hook's own cost, with far less noise than between
  processes.

Targets: at most 0.3 µs added per publish of a small String with no subscriber, and at
most 3 % added with one subscriber in another process.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from graphs import PYTHON, bench_node, wait_until
from report import Report, summarize

from faultplane import Coordinator

CONFIGS = ("string_alone", "string_sub", "cloud_alone", "cloud_sub")
LABELS = {"string_alone": "String, no subscriber", "string_sub": "String, 1 subscriber",
          "cloud_alone": "PointCloud2 100 KiB, no subscriber",
          "cloud_sub": "PointCloud2 100 KiB, 1 subscriber"}


def run_probe(coord: Coordinator, out: Path, agent: bool, blocks: int, scale: float,
              seconds: float) -> dict:
    child = coord.spawn([PYTHON, bench_node("publish_probe.py"), "--out", str(out),
                         "--blocks", str(blocks), "--scale", str(scale),
                         "--seconds", str(seconds)],
                        name="probe-agent" if agent else "probe-bare", agent=agent)
    code = child.wait(300)
    if code != 0:
        raise RuntimeError(f"publish_probe exited {code}:\n{child.log_tail(30)}")
    result: dict = json.loads(out.read_text())
    if result["agent"] != agent:
        raise RuntimeError(f"probe agent={result['agent']}, expected {agent}")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    pairs, blocks, scale, seconds = (2, 8, 0.5, 1.0) if args.quick else (6, 20, 1.0, 4.0)
    report = Report("publish", "1. Publish-path overhead, no fault active", quick=args.quick)

    # Per configuration: per-process medians (process A/B) and per-block pairs (in-process).
    proc: dict[str, dict[str, list[float]]] = {c: {"without": [], "with": []} for c in CONFIGS}
    inproc: dict[str, dict[str, list[float]]] = {c: {"bare": [], "hooked": []} for c in CONFIGS}
    with tempfile.TemporaryDirectory() as tmp, Coordinator(in_process_agent=False) as coord:
        for config in ("string_sub", "cloud_sub"):
            kind = config.split("_")[0]
            coord.spawn([PYTHON, bench_node("sink.py"), "--name", f"sink_{kind}", "--topic",
                         f"/probe/{config}", "--type", kind], name=f"sink-{kind}", agent=False)
        coord.wait_for_graph(["/sink_string", "/sink_cloud"], 60)
        wait_until(lambda: all(coord.graph.subscriptions(f"/probe/{c}")
                               for c in ("string_sub", "cloud_sub")), 60,
                   "the sinks' subscriptions")
        for i in range(pairs):
            order = (False, True) if i % 2 == 0 else (True, False)
            for agent in order:
                res = run_probe(coord, Path(tmp) / f"probe{i}-{agent}.json", agent, blocks, scale,
                                seconds)
                for config in CONFIGS:
                    r = res["results"][config]
                    if agent:
                        proc[config]["with"].append(statistics.median(r["hooked"]))
                        inproc[config]["bare"].extend(r["bare"])
                        inproc[config]["hooked"].extend(r["hooked"])
                    else:
                        proc[config]["without"].append(statistics.median(r["bare"]))
            report.note(f"pair {i + 1}/{pairs} done")

    rows = []
    summary: dict[str, dict[str, float]] = {}
    for config in CONFIGS:
        without = statistics.median(proc[config]["without"])
        with_agent = statistics.median(proc[config]["with"])
        bare, hooked = inproc[config]["bare"], inproc[config]["hooked"]
        if config.endswith("_alone"):
            # Blocks are adjacent in time: the per-block difference cancels slow drift.
            hook_added = statistics.median([h - b for h, b in zip(hooked, bare, strict=True)])
        else:  # single paced calls, alternating: compare the medians per call
            hook_added = statistics.median(hooked) - statistics.median(bare)
        summary[config] = {
            "without_agent_us": without, "with_agent_us": with_agent,
            "process_added_us": with_agent - without,
            "process_added_pct": 100 * (with_agent - without) / without,
            "inprocess_bare_us": statistics.median(bare),
            "inprocess_hooked_us": statistics.median(hooked),
            "hook_added_us": hook_added,
            "hook_added_pct": 100 * hook_added / statistics.median(bare),
        }
        s = summary[config]
        rows.append([LABELS[config], without, with_agent, s["process_added_us"],
                     f"{s['process_added_pct']:+.1f} %", s["inprocess_bare_us"],
                     s["inprocess_hooked_us"], hook_added, f"{s['hook_added_pct']:+.1f} %"])
    report.table("µs per publish (medians; process A/B over "
                 f"{pairs}+{pairs} processes; in-process A/B over {pairs * blocks} block pairs "
                 "without subscriber, single paced calls with one)",
                 ["configuration", "no agent", "agent", "added", "added %", "bare (in-proc)",
                  "hooked (in-proc)", "hook added", "hook %"], rows)
    spread = [[LABELS[c], *[summarize(proc[c][k])[q] for k in ("without", "with")
                            for q in ("min", "max")]] for c in CONFIGS]
    report.table("spread of the per-process medians (µs)",
                 ["configuration", "no agent min", "no agent max", "agent min", "agent max"],
                 spread)
    report.data.update(summary=summary, per_process=proc, per_block=inproc,
                       pairs=pairs, blocks=blocks, scale=scale)

    s = summary["string_alone"]
    report.target("String, no subscriber: added per publish (process A/B)",
                  s["process_added_us"], 0.3, "µs")
    report.target("String, no subscriber: hook's own cost (in-process A/B)",
                  s["hook_added_us"], 0.3, "µs")
    for config in ("string_sub", "cloud_sub"):
        report.target(f"{LABELS[config]}: added (process A/B)",
                      summary[config]["process_added_pct"], 3.0, "%")
        report.target(f"{LABELS[config]}: hook's own cost (in-process A/B)",
                      summary[config]["hook_added_pct"], 3.0, "%")
    report.boxes({f"{c}\n{k}": proc[c][k] for c in ("string_alone", "string_sub")
                  for k in ("without", "with")},
                 ylabel="µs per publish (per-process median)",
                 title="String publish: processes without vs with the agent", suffix="_string")
    report.save()


if __name__ == "__main__":
    main()
