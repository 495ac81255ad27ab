from __future__ import annotations

import pytest

from faultplane import validate_node_name, validate_topic_name


@pytest.mark.parametrize("name", ["/scan", "/ns/scan", "/a_b/c1"])
def test_valid_names(name: str) -> None:
    assert validate_topic_name(name) == name
    assert validate_node_name(name) == name


@pytest.mark.parametrize("name, problem", [
    ("scan", "relative"), ("~/scan", "relative"), ("", "empty"), ("/", "no name"),
    ("/scan/", "ends with"), ("//scan", "contains '//'"), ("/1scan", "invalid part"),
    ("/sc an", "invalid part"), ("/ns/*", "invalid part"),
])
def test_invalid_names_name_the_problem(name: str, problem: str) -> None:
    with pytest.raises(ValueError, match=problem):
        validate_topic_name(name)


def test_wrong_type() -> None:
    with pytest.raises(TypeError, match="must be a str"):
        validate_topic_name(3)
