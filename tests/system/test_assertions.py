"""The SDK-style assertions against nodes in other processes, with no node of the test's.

examples/nodes/talker.py (a topic), service_server.py (test_msgs/srv/BasicTypes) and
fibonacci_server.py (test_msgs/action/Fibonacci, the parameter ``max_order``).
"""

from __future__ import annotations

from typing import Any

import pytest
from std_msgs.msg import Int32, String
from test_msgs.action import Fibonacci
from test_msgs.srv import BasicTypes

from faultplane import (
    AssertionTimeout,
    Coordinator,
    assert_action_result,
    assert_param_equals,
    assert_service_response,
    assert_topic_published,
    drop_requests,
)
from tests.helpers import PYTHON, node_script

pytestmark = pytest.mark.system


@pytest.fixture
def graph(faultplane: Coordinator) -> Coordinator:
    faultplane.spawn([PYTHON, node_script("talker.py"), "--topic", "/chatter"])
    faultplane.spawn([PYTHON, node_script("service_server.py"), "--service", "/echo"])
    faultplane.spawn([PYTHON, node_script("fibonacci_server.py")])
    faultplane.wait_for(["/talker", "/server", "/fibonacci"], timeout=30)
    return faultplane


def test_assert_topic_published_returns_the_first_matching_message(graph: Coordinator) -> None:
    msg = assert_topic_published("/chatter", String, within=10,
                                 predicate=lambda m: int(m.data.split(":")[0]) % 5 == 0)
    assert int(msg.data.split(":")[0]) % 5 == 0
    assert isinstance(assert_topic_published("/chatter"), String)  # type from the graph
    with pytest.raises(TypeError, match="carries std_msgs/msg/String, not std_msgs/msg/Int32"):
        assert_topic_published("/chatter", Int32)
    with pytest.raises(AssertionTimeout, match=r"no message satisfying .* within 0.500 s"):
        assert_topic_published("/chatter", within=0.5, predicate=lambda m: m.data == "never")
    with pytest.raises(AssertionTimeout, match="'/nothing' is unknown"):
        assert_topic_published("/nothing", within=1.5)


def test_assert_service_response_calls_a_server_in_another_process(graph: Coordinator) -> None:
    response = assert_service_response("/echo", BasicTypes,
                                       BasicTypes.Request(int32_value=7), within=10)
    assert response.int32_value == 7 and response.string_value == "/echo:7"
    assert assert_service_response("/echo", request=BasicTypes.Request(int32_value=8),
                                   predicate=lambda r: r.int32_value == 8).int32_value == 8
    with pytest.raises(AssertionError, match="does not satisfy"):
        assert_service_response("/echo", predicate=lambda r: r.int32_value == 99)
    with pytest.raises(AssertionTimeout, match="'/nope' is not on the ROS graph"):
        assert_service_response("/nope", within=0.5)
    # A client the in-process agent faults: drop_requests placed at the clients loses it.
    with drop_requests("/echo", 1.0), pytest.raises(AssertionTimeout, match="no response"):
        assert_service_response("/echo", within=1.0, faulted=True)


def test_assert_action_result_sends_a_goal_and_reads_the_result(graph: Coordinator) -> None:
    feedback: list[Any] = []
    result = assert_action_result("/fibonacci", Fibonacci, Fibonacci.Goal(order=5),
                                  within=10, feedback_cb=feedback.append)
    assert list(result.sequence) == [0, 1, 1, 2, 3, 5]
    # Feedback is a volatile topic: what came is each a beginning of the result.
    assert feedback and all(list(f.sequence) == list(result.sequence[:len(f.sequence)])
                            for f in feedback)
    # The type from the graph; a rejected goal (over max_order) and an aborted one.
    assert list(assert_action_result("/fibonacci", goal=Fibonacci.Goal(order=1)).sequence) \
        == [0, 1]
    with pytest.raises(AssertionError, match="goal rejected"):
        assert_action_result("/fibonacci", Fibonacci, Fibonacci.Goal(order=50))
    with pytest.raises(AssertionError, match="ended STATUS_ABORTED"):
        assert_action_result("/fibonacci", Fibonacci, Fibonacci.Goal(order=-1))
    with pytest.raises(AssertionTimeout, match="not on the ROS graph"):
        assert_action_result("/nope", within=0.5)


def test_assert_param_equals_reads_another_process_parameters(graph: Coordinator) -> None:
    assert assert_param_equals("/fibonacci", "max_order", 20) == 20
    with pytest.raises(AssertionTimeout, match="max_order of /fibonacci is 20, not 21"):
        assert_param_equals("/fibonacci", "max_order", 21, within=0.5)
    with pytest.raises(AssertionTimeout, match="is not set"):
        assert_param_equals("/fibonacci", "no_such", 1, within=0.5)
    with pytest.raises(AssertionTimeout, match="not served"):
        assert_param_equals("/nobody", "x", 1, within=0.5)
    with pytest.raises(ValueError, match="within"):
        assert_param_equals("/fibonacci", "max_order", 20, within=-1)
