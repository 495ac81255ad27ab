"""skew_clock (and jump_clock): the ROS clock of the targeted nodes runs offset and scaled.

The seam is the node's clock object (``node.get_clock()``): its ``now`` is shadowed on
that one object (``instance_override``) by a reading ``origin + offset + rate * (real -
origin)``, ``origin`` being the clock's reading when the fault reached the node. So
every reading through ``now()`` is skewed: the node's own, the stamps it writes from it,
``Time`` comparisons between them, rclpy code that reads the node's clock (an action
server's goal stamps, ``Clock.sleep_until``'s test). What reads the clock in rcl (C) is
not: rcl timers (``create_timer``, ``Rate``), the waits of ``sleep_for`` /
``sleep_until``, and neither are ``time.time()``, ``time.monotonic()`` nor the DDS source
timestamps. A ``use_sim_time`` node's clock reads /clock's time: that reading is skewed
the same way (its timers follow /clock unskewed).

Each step of the clock (the offset at entry, the way back to real time at exit: minus
the deviation then, offset plus drift) runs the clock's jump callbacks that it passes
(``clock_jumps.step``), in the agent's thread, before the barrier returns. A rate alone
drifts: no callback. Counters: ``skewed`` (readings), ``jumps`` (callbacks run at entry;
the exit's come after the final counters).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from .. import clock_jumps
from ..instance_override import original, override, restore
from . import BaseNodeStage, register

if TYPE_CHECKING:
    from ..node_chain import NodeChain
    from ..protocol import FaultSpec
    from ..topic_chain import InstalledFault


@dataclass(frozen=True)
class Skew:
    """A clock's transformation: ``origin + offset + rate * (real - origin)`` (ns)."""

    offset_ns: int
    rate: float

    def reading(self, origin_ns: int, real_ns: int) -> int:
        return max(0, origin_ns + self.offset_ns + round(self.rate * (real_ns - origin_ns)))


@dataclass(eq=False)
class _Skewed:
    """What one node's clock runs under now."""

    clock: Any
    fault: InstalledFault
    origin_ns: int


class SkewClockStage(BaseNodeStage):
    kind: ClassVar[str] = "skew_clock"
    order: ClassVar[int] = 50

    def build(self, spec: FaultSpec, mutator_blob: str | None) -> Skew:
        return Skew(round(float(spec.params.get("offset_s", 0.0)) * 1e9),
                    float(spec.params.get("rate", 1.0)))

    def on_node(self, chain: NodeChain, faults: Sequence[InstalledFault], name: str,
                node: Any) -> None:
        key = (self.kind, name)
        current: _Skewed | None = chain.state.get(key)
        fault = faults[0] if faults else None  # one skew per node (the rulebook's rule)
        if current is not None and current.fault is fault:
            return
        clock = node.get_clock() if node is not None else (current.clock if current else None)
        if clock is None:
            chain.state.pop(key, None)
            return
        real_now = original(clock, "now")
        real_ns = int(real_now().nanoseconds)
        before = (current.fault.state.reading(current.origin_ns, real_ns)
                  if current is not None else real_ns)
        replacement: Callable[[], Any] | None = None  # None: the real clock again
        after = real_ns
        if fault is None:
            chain.state.pop(key, None)
        else:
            skewed = chain.state[key] = _Skewed(clock, fault, real_ns)
            replacement = _skewed_now(chain, skewed, real_now)
            after = fault.state.reading(real_ns, real_ns)

        def change() -> None:  # between the jump callbacks
            if replacement is None:
                restore(clock, "now")
            else:
                override(clock, "now", replacement)

        ran = clock_jumps.step(clock, after - before, change)
        if fault is not None and ran:
            for _ in range(ran):
                chain.count(fault, "jumps")


def _skewed_now(chain: NodeChain, skewed: _Skewed, real_now: Callable[[], Any]) -> Any:
    from rclpy.time import Time

    fault, origin, skew = skewed.fault, skewed.origin_ns, skewed.fault.state

    def now() -> Any:
        real = real_now()
        chain.count(fault, "skewed")
        return Time(nanoseconds=skew.reading(origin, real.nanoseconds),
                    clock_type=real.clock_type)

    now.__doc__ = real_now.__doc__
    return now


register(SkewClockStage())
