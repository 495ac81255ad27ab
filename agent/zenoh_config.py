"""Zenoh session configurations, the one place both sides build them.

Peer mode everywhere: a peer that connects retries in the background (client mode cannot:
its ``open()`` fails or blocks), so a node that starts before the coordinator listens still
joins. Multicast and gossip scouting are off, so runs never find each other by accident.
"""

from __future__ import annotations

import json
from typing import Any

# A 1 s lease: a hung or SIGSTOPped peer is noticed in about a second (a SIGKILLed one in
# milliseconds, when its socket closes).
LEASE_MS = 1000


def peer_config(listen: list[str] | None = None, connect: list[str] | None = None) -> Any:
    """A ``zenoh.Config`` for a peer that listens on ``listen`` and dials ``connect``."""
    import zenoh

    conf = {
        "mode": "peer",
        "listen": {"endpoints": list(listen or [])},
        "connect": {
            "endpoints": list(connect or []),
            "timeout_ms": -1,
            "exit_on_failure": False,
            "retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2},
        },
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}, "delay": 0},
        "transport": {"link": {"tx": {"lease": LEASE_MS}}},
    }
    return zenoh.Config.from_json5(json.dumps(conf))
