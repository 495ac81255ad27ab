"""Seeded per-message choices: which messages a drop, duplicate or reorder applies to.

Each decision is a pure function of (seed, topic, salt, stream, key): no RNG stream is
shared between threads or processes, so thread timing never changes the pattern. At a
publisher the key is the publisher's stable identity (node name and index) and its
publish sequence number; at a subscriber it is what every subscriber sees identically
for one message (its source timestamp and publication sequence number).

The uniform draw of sequence number ``n`` at a publisher is
``splitmix64(base(identity) ^ n)``; the decisions are computed 1024 at a time with numpy
and cached per publisher, so a message's decision is a lookup (0.1 µs instead of 0.5 µs
for the hash in Python integers). The cache only speeds things up: two threads that
compute the same block compute the same bits.

``BurstChoice`` chooses in bursts (the Gilbert model): a two-state chain over the
sequence numbers, driven by the same per-message draws. See its docstring.
"""

from __future__ import annotations

import hashlib
import threading
from typing import TYPE_CHECKING, Any

from .schedules import ScheduledValue

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from .protocol import FaultSpec

_MASK = (1 << 64) - 1
_ALL = 1 << 64
_GOLDEN_GAMMA = 0x9E3779B97F4A7C15
_MIX1 = 0xBF58476D1CE4E5B9
_MIX2 = 0x94D049BB133111EB

BLOCK_BITS = 10
BLOCK = 1 << BLOCK_BITS
_IN_BLOCK = BLOCK - 1
# Blocks cached per publisher, the latest computed: a multi-threaded publisher's messages
# reach the choice slightly out of order around a block's boundary, and at a subscriber
# the publication numbers of several publishers interleave.
KEPT_BLOCKS = 4
# The identity a subscriber-side burst chain runs under (publisher identities start
# with "/", so none can be this).
RECEIVED = "rx"


def mix64(x: int) -> int:
    """splitmix64's finaliser: cheap, well-distributed bits from consecutive integers."""
    x = (x + _GOLDEN_GAMMA) & _MASK
    x = ((x ^ (x >> 30)) * _MIX1) & _MASK
    x = ((x ^ (x >> 27)) * _MIX2) & _MASK
    return x ^ (x >> 31)


def _base(*parts: object) -> int:
    digest = hashlib.blake2b("\x1f".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


def threshold(probability: float) -> int:
    """``probability`` as a bound on a 64-bit draw (a draw below it is chosen)."""
    return int(probability * _ALL)


def uniforms(base: int, start: int, count: int) -> npt.NDArray[np.uint64]:
    """The draws of sequence numbers ``start .. start + count - 1`` (``mix64(base ^ n)``)."""
    import numpy as np

    x = np.arange(start, start + count, dtype=np.uint64) ^ np.uint64(base)
    # uint64 arrays wrap on overflow, as the Python version's ``& _MASK``.
    x = x + np.uint64(_GOLDEN_GAMMA)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(_MIX1)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(_MIX2)
    return x ^ (x >> np.uint64(31))


def below(draws: npt.NDArray[np.uint64], bound: int) -> npt.NDArray[np.bool_]:
    """``draws < bound`` for a bound in [0, 2**64] (2**64 does not fit a uint64)."""
    import numpy as np

    if bound >= _ALL:
        return np.ones(draws.shape, dtype=np.bool_)
    return draws < np.uint64(bound)


class SeededChoice:
    """Chooses each message independently with probability ``rate``.

    ``stream`` tells apart kinds that share a seed (a drop and a duplicate with one seed
    must not choose the same messages); drop's stream is empty, which keeps its
    decisions those of the first release.
    """

    def __init__(self, rate: float, seed: int, topic: str, salt: int = 0,
                 stream: str = "") -> None:
        self.rate = rate
        self._threshold = threshold(rate)
        self._parts: tuple[object, ...] = (seed, topic, salt, *((stream,) if stream else ()))
        self._bases: dict[str, int] = {}
        # identity -> {block number: one byte per sequence number, 1 if chosen}; replaced,
        # never changed in place, so the lookup needs no lock.
        self._blocks: dict[str, dict[int, bytes]] = {}
        self._lock = threading.Lock()

    def identity_base(self, identity: str) -> int:
        base = self._bases.get(identity)
        if base is None:
            base = self._bases[identity] = _base(*self._parts, identity)
        return base

    def chooses_published(self, identity: str, seq: int) -> int:
        """1 if message ``seq`` (from 1) of publisher ``identity`` (``/node#index``) is chosen."""
        blocks = self._blocks.get(identity)
        if blocks is not None:
            bits = blocks.get(seq >> BLOCK_BITS)
            if bits is not None:
                return bits[seq & _IN_BLOCK]
        return self._block_of(identity, seq >> BLOCK_BITS)[seq & _IN_BLOCK]

    def fast_form(self, identity: str) -> tuple[int, ...] | None:
        """This choice at publisher ``identity`` as the C plan holds it: (base, threshold)."""
        return (self.identity_base(identity), self._threshold)

    def chooses_key(self, key: str, seq: int) -> bool:
        """A one-off decision for (``key``, ``seq``), nothing cached: for keys that seldom
        repeat (a service request's digest), where a cache per key would only grow."""
        if self._threshold >= _ALL:
            return True
        return mix64(_base(*self._parts, key) ^ seq) < self._threshold

    def chooses_received(self, source_timestamp_ns: int, publication_seq: int) -> bool:
        """Decision at a subscriber, from what every subscriber sees of the message."""
        if self._threshold >= _ALL:
            return True
        key = mix64(self.identity_base(RECEIVED) ^ (source_timestamp_ns & _MASK))
        return mix64(key ^ publication_seq) < self._threshold

    def _block_of(self, identity: str, number: int) -> bytes:
        with self._lock:
            blocks = self._blocks.get(identity, {})
            bits = blocks.get(number)
            if bits is None:
                bits = self.compute_block(identity, number, blocks)
                kept = dict(blocks)
                kept[number] = bits
                while len(kept) > KEPT_BLOCKS:
                    del kept[next(iter(kept))]  # the one computed first
                self._blocks[identity] = kept
            return bits

    def compute_block(self, identity: str, number: int, cached: dict[int, bytes]) -> bytes:
        """The decisions of block ``number`` (``cached``: the identity's cached blocks)."""
        draws = uniforms(self.identity_base(identity), number * BLOCK, BLOCK)
        return below(draws, self._threshold).tobytes()


class BurstChoice(SeededChoice):
    """Chooses in bursts: the Gilbert model, long-run rate ``rate``, burst ratio ``burst``.

    A two-state chain over a publisher's sequence numbers: in the bad state a message is
    chosen, in the good state not. The chain enters the bad state with probability
    ``rate / burst`` per message and stays in it with ``rate + (1 - rate)(1 - 1/burst)``:
    the long-run fraction chosen is ``rate``, the mean run of consecutive chosen
    messages is ``burst / (1 - rate)``, ``burst`` times that of independent choices at
    the same rate (``burst`` is ITU-T G.107's burst ratio, BurstR). At ``burst`` 1.0
    both probabilities are ``rate``: independent choices, the very ones of
    ``SeededChoice``.

    Message ``n``'s state is decided by its draw ``u_n`` (the same draw as for
    independent choices): ``u_n`` below the entry probability forces the bad state, at
    or above the staying one forces the good state, and in between the state is that of
    message ``n - 1``; message 1 is in the bad state if ``u_1 < rate`` (the chain's
    stationary start). So a message's state is that of the last forcing draw at or
    before it: a pure function of the seed and the sequence number, whenever the fault
    was installed and in whatever order threads publish. Finding it looks back
    ``burst`` messages on average, only when a block is computed without the block
    before it.
    """

    def __init__(self, rate: float, burst: float, seed: int, topic: str, salt: int = 0,
                 stream: str = "") -> None:
        super().__init__(rate, seed, topic, salt, stream)
        self.burst = burst
        self._enter = threshold(rate / burst)
        self._stay = threshold(rate + (1.0 - rate) * (1.0 - 1.0 / burst))

    def fast_form(self, identity: str) -> tuple[int, ...] | None:
        """(base, threshold, entry threshold, staying threshold): the chain in C."""
        return (self.identity_base(identity), self._threshold, self._enter, self._stay)

    def chooses_received(self, source_timestamp_ns: int, publication_seq: int) -> bool:
        """At a subscriber the chain runs over the publication sequence numbers.

        Every subscriber sees the same numbers, so all agree; a middleware that does not
        number publications (0) gets independent choices.
        """
        if publication_seq <= 0:
            return super().chooses_received(source_timestamp_ns, publication_seq)
        return self.chooses_published(RECEIVED, publication_seq) == 1

    def compute_block(self, identity: str, number: int, cached: dict[int, bytes]) -> bytes:
        import numpy as np

        if self._threshold >= _ALL:
            return b"\x01" * BLOCK
        base = self.identity_base(identity)
        start = number * BLOCK
        forced = self._forced(base, start, BLOCK)
        before = cached.get(number - 1)
        carry = before[-1] if before is not None else self._state_before(base, start)
        positions = np.where(forced >= 0, np.arange(BLOCK), -1)
        np.maximum.accumulate(positions, out=positions)
        states = np.where(positions >= 0, forced[np.maximum(positions, 0)], carry)
        return states.astype(np.uint8).tobytes()

    def _forced(self, base: int, start: int, count: int) -> npt.NDArray[np.int8]:
        """Per sequence number: 1 forced chosen, 0 forced not, -1 as the one before."""
        import numpy as np

        draws = uniforms(base, start, count)
        forced = np.full(count, -1, dtype=np.int8)
        forced[~below(draws, self._stay)] = 0
        forced[below(draws, self._enter)] = 1
        if start <= 1 < start + count:  # message 1: the stationary start
            forced[1 - start] = 1 if int(draws[1 - start]) < self._threshold else 0
        if start == 0:
            forced[0] = 0  # there is no message 0
        return forced

    def _state_before(self, base: int, start: int) -> int:
        """The state of message ``start - 1``: that of the last forcing draw before it."""
        import numpy as np

        end = start
        while end > 1:
            low = max(1, end - BLOCK)
            forced = self._forced(base, low, end - low)
            hits = np.flatnonzero(forced >= 0)
            if hits.size:
                return int(forced[hits[-1]])
            end = low
        return 0


class ScheduledChoice(SeededChoice):
    """Chooses independently at the rate a schedule has in force, read per message: the
    draws of ``SeededChoice`` (the same message keys), against the threshold of the
    moment, so nothing is cached."""

    def __init__(self, rate: ScheduledValue, seed: int, topic: str, salt: int = 0,
                 stream: str = "") -> None:
        super().__init__(rate.now(), seed, topic, salt, stream)
        self._rate = rate

    def chooses_published(self, identity: str, seq: int) -> int:
        return int(mix64(self.identity_base(identity) ^ seq) < threshold(self._rate.now()))

    def fast_form(self, identity: str) -> tuple[int, ...] | None:
        return None  # the threshold changes with time: decided in Python

    def chooses_received(self, source_timestamp_ns: int, publication_seq: int) -> bool:
        bound = threshold(self._rate.now())
        if bound >= _ALL:
            return True
        key = mix64(self.identity_base(RECEIVED) ^ (source_timestamp_ns & _MASK))
        return mix64(key ^ publication_seq) < bound


def choice_for(spec: FaultSpec, stream: str = "") -> SeededChoice:
    """The choice a fault spec asks for (``rate``, a number or a schedule; ``seed``,
    ``salt``, ``burst``)."""
    params: dict[str, Any] = spec.params
    seed, salt = int(params["seed"]), int(params.get("salt", 0))
    scheduled = ScheduledValue(params, "rate")
    if scheduled.scheduled:  # the rulebook allows no burst with it
        return ScheduledChoice(scheduled, seed, spec.topic, salt, stream)
    rate = float(params["rate"])
    burst = float(params.get("burst", 1.0))
    if burst == 1.0:
        return SeededChoice(rate, seed, spec.topic, salt, stream)
    return BurstChoice(rate, burst, seed, spec.topic, salt, stream)
