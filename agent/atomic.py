"""Whether a straight-line run of bytecode is atomic here: the per-message paths rely on it.

CPython 3.11+ with the GIL switches threads only at a call or a backward jump (its eval
breaker is checked there): bytecode between two such points runs without another Python
thread in between. The chain's counters and limit_rate's buckets are changed in such runs
without a lock; a free-threaded build (or another interpreter) takes their locks instead.
tests/test_counting.py checks the bytecode of those runs.
"""

from __future__ import annotations

import sys

STRAIGHT_LINE_ATOMIC: bool = (sys.implementation.name == "cpython"
                              and sys.version_info >= (3, 11)
                              and getattr(sys, "_is_gil_enabled", lambda: True)())
