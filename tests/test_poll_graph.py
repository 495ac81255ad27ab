"""graph.poll_graph, the one wait on the ROS graph cache (no ROS needed)."""

from __future__ import annotations

import time

from faultplane.graph import poll_graph


def test_returns_as_soon_as_done() -> None:
    reads = iter([set(), {"/a"}, {"/a", "/b"}])
    assert poll_graph(lambda: next(reads), lambda names: "/a" in names,
                      time.monotonic() + 30) == {"/a"}


def test_returns_the_last_value_at_the_deadline() -> None:
    calls: list[float] = []

    def read() -> set[str]:
        calls.append(time.monotonic())
        return set()

    assert poll_graph(read, lambda names: bool(names), time.monotonic() + 0.2) == set()
    assert len(calls) >= 2, "the graph was read only once"
