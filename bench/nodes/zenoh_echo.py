"""A Zenoh peer that answers every query on ``bench/echo`` at once (the round-trip baseline).

Usage: zenoh_echo.py --listen tcp/127.0.0.1:PORT
Configured like faultplane's sessions (peer mode, no scouting, 1 s lease), served the
same way (a FIFO channel drained by a thread of ours). Runs until killed.
"""

import argparse

import zenoh

from faultplane_agent.zenoh_link import peer_config


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--listen", required=True)
    args = parser.parse_args()
    session = zenoh.open(peer_config(listen=[args.listen]))
    queryable = session.declare_queryable("bench/echo", zenoh.handlers.FifoChannel(256))
    while True:
        query = queryable.recv()
        query.reply("bench/echo", b"ok")
        query.drop()


if __name__ == "__main__":
    main()
