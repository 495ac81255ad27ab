"""delay_messages: hold a topic's messages for a while, in order."""

from __future__ import annotations

from collections.abc import Iterable

from faultplane_agent.interceptors.delay import MAX_TOTAL_DELAY_MS
from faultplane_agent.protocol import FaultSpec

from ..coordinator import Coordinator
from ..names import validate_topic_name
from .arguments import finite_number, targets
from .block import FaultBlock


class DelayBlock(FaultBlock):
    def check_against(self, same_topic: list[FaultSpec]) -> None:
        total = sum(float(s.params["ms"]) + float(s.params.get("jitter_ms", 0)) / 2
                    for s in same_topic if s.kind == "delay")
        mine = float(self.spec.params["ms"]) + float(self.spec.params["jitter_ms"]) / 2
        if total + mine > MAX_TOTAL_DELAY_MS:
            raise ValueError(f"total delay on {self.spec.topic} would be {total + mine:.0f} ms "
                             f"(nested delays add): at most {MAX_TOTAL_DELAY_MS} ms")


def delay_messages(topic: str, ms: int, jitter_ms: int = 0, *,
                   nodes: Iterable[str] | None = None, pids: Iterable[int] | None = None,
                   coordinator: Coordinator | None = None) -> FaultBlock:
    """Hold every message on ``topic`` for ``ms ± jitter_ms/2`` ms, then release it.

    Per-topic FIFO order is kept even with jitter (a message is never released before
    its predecessor). At most 1024 messages are held per topic and process; the excess
    is dropped, counted (``overflowed``) and warned about once per block. Nested delays
    add. At exit, messages still held are released at once, in order: none is lost.

    Raises ValueError (``ms < 0``, ``jitter_ms < 0``, a total over 60 s, bad topic),
    TypeError, FaultLimitError (more than 8 delay blocks) at entry, nothing installed.
    """
    validate_topic_name(topic)
    ms_value = finite_number("ms", ms)
    jitter = finite_number("jitter_ms", jitter_ms)
    if ms_value < 0:
        raise ValueError(f"ms must be >= 0, got {ms!r}")
    if jitter < 0:
        raise ValueError(f"jitter_ms must be >= 0, got {jitter_ms!r}")
    if ms_value + jitter / 2 > MAX_TOTAL_DELAY_MS:
        raise ValueError(f"delay of {ms_value + jitter / 2:.0f} ms exceeds the maximum of "
                         f"{MAX_TOTAL_DELAY_MS} ms")
    node_list, pid_list = targets(nodes, pids)
    return DelayBlock("delay", topic, {"ms": ms_value, "jitter_ms": jitter},
                      coordinator=coordinator, nodes=node_list, pids=pid_list)
