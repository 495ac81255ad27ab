"""What the action faults do to ``rclpy.action``'s objects, in one place (rclpy of Jazzy).

rclpy's ``ActionServer`` and ``ActionClient`` keep their goals, result futures and
pending requests in private attributes and offer no public way to reject a goal already
taken, to end one from outside its execute callback, or to answer a pending result
request: the few reads and writes of those attributes that the action faults need are
here, so that a change in rclpy touches this module only.
"""
# ruff: noqa: SLF001  (this module is the one place that reads rclpy.action's privates)

from __future__ import annotations

import uuid
from typing import Any

# action_msgs/msg/GoalStatus.STATUS_ABORTED (imported lazily with rclpy).
STATUS_ABORTED = 6


def new_goal_uuid() -> Any:
    """A random goal id, as ``ActionClient.send_goal_async`` makes one."""
    from unique_identifier_msgs.msg import UUID

    return UUID(uuid=list(uuid.uuid4().bytes))


def uuid_of(goal_id: Any) -> bytes:
    return bytes(goal_id.uuid)


def reject_goal(server: Any, header: Any) -> None:
    """Answer the goal request of ``header`` with a rejection (never seen by the goal
    callback)."""
    response = server.action_type.Impl.SendGoalService.Response()
    response.accepted = False
    server._handle.send_goal_response(header, response)


def accepted_goal(server: Any, goal_id: Any) -> Any:
    """The server's goal handle of ``goal_id`` once its goal callback accepted it, or None."""
    return server._goal_handles.get(uuid_of(goal_id))


def node_of(endpoint: Any) -> Any:
    """The node an action server or client belongs to."""
    return endpoint._node


def server_of(goal_handle: Any) -> Any:
    """The action server a ``ServerGoalHandle`` belongs to."""
    return goal_handle._action_server


def _result_sent(result: Any) -> Any:
    """What stands in a server's result futures for a goal the fault aborted: done, with
    the aborted result (a later result request gets it), deaf to the execute callback's
    own result when it returns (its result was sent already)."""
    from rclpy.task import Future

    class ResultSent(Future):  # type: ignore[misc]
        def set_result(self, value: Any) -> None:
            if not self.done():  # type: ignore[no-untyped-call]
                super().set_result(value)  # type: ignore[no-untyped-call]

    sent = ResultSent()  # type: ignore[no-untyped-call]
    sent.set_result(result)
    return sent


def abort_at_server(server: Any, goal_handle: Any) -> None:
    """End an active goal ABORTED at its server: the status, and its result (empty) to
    every result request, now and later.

    The goal's execute callback is not interrupted; see ``interceptors.abort_goals``.
    """
    from rclpy.action.server import GoalEvent

    if goal_handle.status == 1:  # ACCEPTED, not executing yet: ABORT needs EXECUTING
        goal_handle._update_state(GoalEvent.EXECUTE)
    goal_handle.abort()
    key = uuid_of(goal_handle.goal_id)
    response = server.action_type.Impl.GetResultService.Response()
    response.status = STATUS_ABORTED
    pending = server._result_futures.get(key)
    if pending is not None:
        sent = server._result_futures[key] = _result_sent(response)
        server.add_future(sent)  # the goal's expiry removes it from the waitable
        server.remove_future(pending)
        pending.set_result(response)


def pending_goal_id(client: Any, seq: int) -> Any:
    """The goal id of the client's goal request ``seq`` still waiting for its response."""
    return client._goal_sequence_number_to_goal_id.get(seq)


def client_goal_active(client: Any, goal_uuid: bytes) -> bool:
    """Whether the client still tracks the goal (no terminal status received)."""
    return goal_uuid in client._goal_handles


def result_goal_uuid(client: Any, seq: int) -> bytes | None:
    """The goal whose result the client's pending result request ``seq`` asks for."""
    goal_id = client._result_sequence_number_to_goal_id.get(seq)
    return uuid_of(goal_id) if goal_id is not None else None


def rejected_future(client: Any, goal_id: Any) -> Any:
    """A completed future of a rejected goal, as ``send_goal_async`` returns one."""
    from rclpy.action.client import ClientGoalHandle
    from rclpy.task import Future

    response = client._action_type.Impl.SendGoalService.Response()
    response.accepted = False
    future = Future()  # type: ignore[no-untyped-call]
    future.set_result(ClientGoalHandle(client, goal_id, response))  # type: ignore[no-untyped-call]
    return future


def abort_at_client(client: Any, goal_uuid: bytes) -> list[int]:
    """The client's goal ends ABORTED: its handle's status, and its pending result
    requests answered (ABORTED, empty result); their sequence numbers."""
    weak = client._goal_handles.get(goal_uuid)
    handle = weak() if weak is not None else None
    if handle is not None:
        handle._status = STATUS_ABORTED
        client._goal_handles.pop(goal_uuid, None)
    answered = []
    for seq, goal_id in list(client._result_sequence_number_to_goal_id.items()):
        future = client._pending_result_requests.get(seq)
        if uuid_of(goal_id) == goal_uuid and future is not None:
            future.set_result(aborted_result(client))
            answered.append(seq)
    return answered


def aborted_result(client: Any) -> Any:
    """A result response saying ABORTED, with an empty result."""
    response = client._action_type.Impl.GetResultService.Response()
    response.status = STATUS_ABORTED
    return response


def complete_result(client: Any, seq: int, response: Any) -> None:
    """Complete the client's pending result request ``seq`` (a held result released)."""
    future = client._pending_result_requests.get(seq)
    if future is not None:
        future.set_result(response)
