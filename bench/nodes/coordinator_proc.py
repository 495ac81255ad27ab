"""A coordinator in its own process, for the fail-safe benchmark: it installs a drop and hangs.

Usage: coordinator_proc.py --run-dir D --topic T --nodes /a,/b [--rate 1.0]
Writes D/session.json (endpoint, session, secret file, domain) as every Coordinator
does, then D/ready; waits for the named nodes' agents, enters drop_messages(T, rate) and
writes D/installed; then blocks until it is killed.
"""

import argparse
import pathlib
import threading
import time

from faultplane import Coordinator, drop_messages


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run-dir", required=True)
    parser.add_argument("--topic", required=True)
    parser.add_argument("--nodes", required=True)
    parser.add_argument("--rate", type=float, default=1.0)
    args = parser.parse_args()
    run = pathlib.Path(args.run_dir)
    coord = Coordinator(run_dir=run, in_process_agent=False).start()
    (run / "ready").write_text("1")
    nodes = [n for n in args.nodes.split(",") if n]
    coord.wait_for(nodes, timeout=60)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # publishers announced: the drop sits at them
        announced = {p["node"] for a in coord.agents() for p in a.publishers
                     if p["topic"] == args.topic}
        if all(n in announced for n in nodes):
            break
        time.sleep(0.02)
    drop_messages(args.topic, args.rate, coordinator=coord).__enter__()
    (run / "installed").write_text("1")
    threading.Event().wait()


if __name__ == "__main__":
    main()
