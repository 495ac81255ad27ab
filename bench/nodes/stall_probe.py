"""Records this machine's scheduling stalls: how late a 1 ms sleep wakes up, in its own process.

Usage: stall_probe.py --out F --stop-file S [--threshold-ms 2]
Sleeps 1 ms in a loop until S exists. Writes JSON: the number of wake-ups, overshoot
percentiles, and every stall (a wake-up more than the threshold late) as
[start, end] in time.monotonic() seconds (CLOCK_MONOTONIC, shared by every process on
the machine), so a benchmark can tell its own latency from the machine's.
"""

import argparse
import json
import os
import time


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", required=True)
    parser.add_argument("--stop-file", required=True)
    parser.add_argument("--threshold-ms", type=float, default=2.0)
    args = parser.parse_args()
    threshold = args.threshold_ms / 1000.0
    period = 0.001
    overshoots: list[float] = []
    stalls: list[list[float]] = []
    last_check = time.monotonic()
    while True:
        t0 = time.monotonic()
        time.sleep(period)
        t1 = time.monotonic()
        late = t1 - t0 - period
        overshoots.append(late)
        if late > threshold:
            stalls.append([t0 + period, t1])
        if t1 - last_check > 0.05:
            last_check = t1
            if os.path.exists(args.stop_file):
                break
    overshoots.sort()
    n = len(overshoots)
    with open(args.out, "w") as fh:
        json.dump({"wakeups": n,
                   "overshoot_ms": {"p50": overshoots[n // 2] * 1000,
                                    "p99": overshoots[int(n * 0.99)] * 1000,
                                    "max": overshoots[-1] * 1000},
                   "threshold_ms": args.threshold_ms, "stalls": stalls}, fh)


if __name__ == "__main__":
    main()
