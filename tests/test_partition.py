"""partition(): bad input is refused before anything is sent (no coordinator needed)."""

from __future__ import annotations

from typing import Any

import pytest

from faultplane import partition
from faultplane_agent import rules


@pytest.mark.parametrize(("args", "kwargs", "error", "says"), [
    (([], ["/b"]), {}, ValueError, "side_a is empty"),
    ((["/a"], []), {}, ValueError, "side_b is empty"),
    ((["/a", "/b"], ["/b", "/c"]), {}, ValueError, "/b on both sides of the partition"),
    ((["/a"], ["/b"]), {"direction": "sideways"}, ValueError,
     "direction must be one of 'both', 'a_to_b', 'b_to_a'"),
    ((["/a"], ["/b"]), {"direction": 1}, TypeError, "direction must be a str, got int"),
    ((3, ["/b"]), {}, TypeError, "side_a must be a node name or a list of node names"),
    ((["/a"], [7]), {}, TypeError, "node name must be a str"),
    ((["a"], ["/b"]), {}, ValueError, "is relative: give the fully-qualified name"),
    ((["/a", "/a"], ["/b"]), {}, ValueError, "side_a names a node twice"),
    (([f"/n{i}" for i in range(rules.MAX_PARTITION_SIDE + 1)], ["/b"]), {}, ValueError,
     f"side_a names {rules.MAX_PARTITION_SIDE + 1} nodes: at most"),
])
def test_bad_input_is_refused_at_the_call(args: tuple[Any, Any], kwargs: dict[str, Any],
                                          error: type[Exception], says: str) -> None:
    with pytest.raises(error) as raised:
        partition(*args, **kwargs)
    assert says in str(raised.value)


def test_the_rulebook_refuses_what_an_agent_is_sent_the_same_way() -> None:
    good = {"side_a": ["/a"], "side_b": ["/b"], "direction": "a_to_b"}
    rules.check_params("partition", good)
    assert rules.partition_receivers(good) == ["/b"]
    assert rules.partition_receivers(dict(good, direction="both")) == ["/b", "/a"]
    for bad in (dict(good, side_a=[]), dict(good, side_b=["/a"]), dict(good, direction=None),
                dict(good, side_a="/a")):
        with pytest.raises(ValueError):
            rules.check_params("partition", bad)
