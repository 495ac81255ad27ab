"""An action's chain of active faults in this process: goals, feedback and results.

An action is three services (send_goal, cancel_goal, get_result) and two topics
(feedback, status) that rclpy's ``ActionServer`` and ``ActionClient`` drive through rcl's
action functions, not through rclpy's ``Service``/``Client``: the chain sits on the
action objects themselves (``patches.py`` routes their traffic here, and
``rclpy_actions`` holds what it does to their internals).

Placement ``action_server`` (every node serving the action has an agent): a goal before
the server's goal callback, its acceptance once the goal response is sent, the feedback
the goal publishes, the result before it is sent. Placement ``action_client`` (a server
without an agent): a goal before the client sends it, its acceptance when the response
arrives, feedback and results as the client's waitable took them. The coordinator
decides, so each goal is faulted once.

Keys (what seeded decisions are made on), the same at both placements: a goal's is the
digest of its goal message's fields and its sequence number (the server's goal request
number; a client counts the goals it sends, the same numbers as long as all were sent);
the n-th feedback of a goal (from 1) is keyed on the goal's key and n. A goal the chain
did not see sent or accepted (it began before the fault) is keyed on its goal id.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

from . import interceptors, rclpy_actions
from .interceptors import CONSUMED, Abort, ActionStage, RequestKey
from .registry import ActionEntry, Registry
from .service_chain import ServiceChain, attach_entries, request_key
from .topic_chain import Deferred, EventSink, InstalledFault, TopicChain, group_by_stage

log = logging.getLogger("faultplane.agent.action_chain")

# Goals remembered per chain (their keys and feedback counts); the oldest are forgotten.
MAX_GOALS = 4096


@dataclass
class GoalState:
    """What the chain knows of one goal: its key, and the feedback numbered so far."""

    key: RequestKey
    feedback: int = 0

    def next_feedback_key(self) -> RequestKey:
        self.feedback += 1
        return f"{self.key[0]}#{self.key[1]}", self.feedback


class ActionChain(ServiceChain):
    """The active faults of one action at one placement (``action_server`` or
    ``action_client``); a service chain's counting, line and deferral into the executor."""

    def __init__(self, action: str, placement: str, events: EventSink,
                 on_drained: Callable[[TopicChain], None] | None = None) -> None:
        super().__init__(action, placement, events, on_drained)
        self.action_stages: tuple[tuple[ActionStage, tuple[InstalledFault, ...]], ...] = ()
        self.goals: OrderedDict[bytes, GoalState] = OrderedDict()
        # At a client: goals the fault aborted, and result requests it answered for them.
        self.aborted: set[bytes] = set()
        self.answered: set[int] = set()

    def rebuild(self) -> None:
        self.action_stages = group_by_stage(self.faults, interceptors.action_stages())
        self.service_stages = ()
        self.stages = ()
        self.holding = tuple(f for stage, faults in self.action_stages if stage.holds
                             for f in faults)

    def _applicable(self, entry: ActionEntry) -> list[tuple[ActionStage,
                                                            list[InstalledFault]]]:
        found = []
        for stage, faults in self.action_stages:
            applicable = [f for f in faults if f.applies_to(entry.node)]
            if applicable:
                found.append((stage, applicable))
        return found

    def _goal(self, goal_uuid: bytes, key: RequestKey | None = None) -> GoalState:
        state = self.goals.get(goal_uuid)
        if state is None:
            state = GoalState(key or (f"goal:{goal_uuid.hex()}", 0))
            self.goals[goal_uuid] = state
            while len(self.goals) > MAX_GOALS:
                self.goals.popitem(last=False)
        return state

    # -- the four points
    def on_goal(self, entry: ActionEntry, key: RequestKey, goal: Any) -> bool:
        """True if the goal goes on (False: a stage rejected it)."""
        for stage, faults in self._applicable(entry):
            if stage.on_goal(self, faults, entry, key, goal) is CONSUMED:
                return False
        return True

    def on_accepted(self, entry: ActionEntry, key: RequestKey, abort: Abort) -> None:
        for stage, faults in self._applicable(entry):
            stage.on_accepted(self, faults, entry, key, abort)

    def on_feedback(self, entry: ActionEntry, goal_uuid: bytes, feedback: Any) -> bool:
        """True if the feedback goes on (False: dropped)."""
        key = self._goal(goal_uuid).next_feedback_key()
        for stage, faults in self._applicable(entry):
            if stage.on_feedback(self, faults, entry, key, feedback) is CONSUMED:
                return False
        return True

    def on_result(self, entry: ActionEntry, result: Any, send: Callable[[Any], None]) -> None:
        for stage, faults in self._applicable(entry):
            result = stage.on_result(self, faults, entry, result, send)
            if result is CONSUMED:
                return
        send(result)

    # -- at a server
    async def goal_request(self, entry: ActionEntry, server: Any, taken: Any,
                           original: Callable[[Any], Coroutine[Any, Any, None]],
                           node: Any) -> None:
        header, request = taken
        key = request_key(request.goal, header.sequence_number)
        if not self.on_goal(entry, key, request.goal):
            rclpy_actions.reject_goal(server, header)
            return
        await original(taken)
        goal_handle = rclpy_actions.accepted_goal(server, request.goal_id)
        if goal_handle is None:
            return
        self._goal(rclpy_actions.uuid_of(request.goal_id), key)

        def abort_now(go: Callable[[], bool]) -> None:
            if goal_handle.is_active and go():
                rclpy_actions.abort_at_server(server, goal_handle)
        self.on_accepted(entry, key, self._in_executor(server, node, abort_now))

    def _in_executor(self, endpoint: Any, node: Any,
                     abort_now: Callable[[Callable[[], bool]], None]) -> Abort:
        """``abort_now`` run in the endpoint's executor thread (rclpy's objects are not
        thread-safe), from wherever the stage's timer fires."""
        deferred = self._deferral(endpoint, node)

        def abort(go: Callable[[], bool]) -> None:
            if deferred is None:
                abort_now(go)
            else:
                deferred(lambda: abort_now(go))
        return abort

    def feedback(self, entry: ActionEntry, goal_handle: Any, feedback: Any) -> bool:
        """True if the server's feedback is dropped."""
        return not self.on_feedback(entry, rclpy_actions.uuid_of(goal_handle.goal_id), feedback)

    def result_response(self, entry: ActionEntry, header: Any, future: Any,
                        original: Callable[[Any, Any], None]) -> None:
        self.on_result(entry, future, lambda held: original(header, held))

    # -- at a client
    def send_goal(self, entry: ActionEntry, seq: int, client: Any, goal: Any,
                  kwargs: dict[str, Any], original: Callable[..., Any]) -> Any:
        key = request_key(goal, seq)
        goal_id = kwargs.get("goal_uuid") or rclpy_actions.new_goal_uuid()
        if not self.on_goal(entry, key, goal):
            return rclpy_actions.rejected_future(client, goal_id)
        self._goal(rclpy_actions.uuid_of(goal_id), key)
        return original(goal, feedback_callback=kwargs.get("feedback_callback"),
                        goal_uuid=goal_id)

    async def client_execute(self, entry: ActionEntry, client: Any, taken: dict[str, Any],
                             original: Callable[[Any], Coroutine[Any, Any, None]],
                             node: Any) -> None:
        self._client_feedback(entry, taken)
        for status in taken["status"].status_list if "status" in taken else ():
            if rclpy_actions.uuid_of(status.goal_info.goal_id) in self.aborted:
                status.status = rclpy_actions.STATUS_ABORTED
        if "result" in taken:
            self._client_result(entry, client, taken, self._deferral(client, node))
        accepted = None
        if "goal" in taken:
            seq, response = taken["goal"]
            goal_id = rclpy_actions.pending_goal_id(client, seq)
            accepted = goal_id if response.accepted and goal_id is not None else None
        await original(taken)
        if accepted is not None:
            goal_uuid = rclpy_actions.uuid_of(accepted)

            def abort_now(go: Callable[[], bool]) -> None:
                if rclpy_actions.client_goal_active(client, goal_uuid) and go():
                    self.aborted.add(goal_uuid)
                    self.answered.update(rclpy_actions.abort_at_client(client, goal_uuid))
            self.on_accepted(entry, self._goal(goal_uuid).key,
                             self._in_executor(client, node, abort_now))

    def _client_feedback(self, entry: ActionEntry, taken: dict[str, Any]) -> None:
        if "feedback" not in taken:
            return
        message = taken["feedback"]
        goal_uuid = rclpy_actions.uuid_of(message.goal_id)
        if goal_uuid in self.aborted or not self.on_feedback(entry, goal_uuid,
                                                            message.feedback):
            del taken["feedback"]

    def _client_result(self, entry: ActionEntry, client: Any, taken: dict[str, Any],
                       in_executor: Deferred | None) -> None:
        seq, response = taken.pop("result")
        if seq in self.answered:  # the fault answered it with ABORTED already
            self.answered.discard(seq)
            return
        if rclpy_actions.result_goal_uuid(client, seq) in self.aborted:
            response = rclpy_actions.aborted_result(client)
        executing = threading.get_ident()

        def complete(result: Any) -> None:
            # A held result comes back in the delay thread: into the executor's.
            if in_executor is None or threading.get_ident() == executing:
                rclpy_actions.complete_result(client, seq, result)
            else:
                in_executor(lambda: rclpy_actions.complete_result(client, seq, result))
        self.on_result(entry, response, complete)


def attach(registry: Registry, chain: TopicChain, role: str, active: bool) -> None:
    """Put ``chain`` on (or take it off) this process's ``role`` endpoints of its action."""
    attach_entries(registry.actions(chain.topic, role), chain, active)
