"""A service's chain of active faults in this process: requests, then their responses.

A service chain sits either at this process's servers of the service (placement
``server``: the request before the server's callback, the response before it is sent) or
at its clients (placement ``client``, used when a server of the service has no agent:
the request before it is sent, the response before it completes the client's future);
the coordinator decides, so each call is faulted once.

It is a topic chain whose name is the service's: the counting, the grouping of the faults
by stage and the release line (for held responses) are the topic chain's; only the two
points it runs its stages at are its own. The stages are the registered service stages
(``faultplane_agent.interceptors.service_stages``).

The key of a call (what a drop decides on) is the digest of the request's fields and
its sequence number: rclpy's request header (Jazzy) carries the sequence
number but not the client's writer GUID, so the request's content stands for the
client. A server sees rcl's sequence number, a client counts its calls; both are the same
numbers as long as the client's calls were all sent.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Callable, Coroutine, Iterable
from typing import Any

from . import interceptors
from .interceptors import CONSUMED, RequestKey, ServiceStage
from .registry import Registry, ServiceEntry
from .topic_chain import Deferred, EventSink, InstalledFault, TopicChain, group_by_stage

log = logging.getLogger("faultplane.agent.service_chain")

Execute = Callable[[], Coroutine[Any, Any, None]]


def request_key(request: Any, seq: int) -> RequestKey:
    """A call's key: the digest of its request's fields, and its sequence number.

    The fields' ``repr`` (every rosidl message lists its fields), not the serialized
    bytes: CDR's alignment padding is uninitialised memory, different on every call.
    """
    digest = hashlib.blake2b(repr(request).encode(), digest_size=8).hexdigest()
    return f"request:{digest}", seq




async def _nothing() -> None:
    return None


class ServiceChain(TopicChain):
    """The active faults of one service at one placement (``server`` or ``client``)."""

    def __init__(self, service: str, placement: str, events: EventSink,
                 on_drained: Callable[[TopicChain], None] | None = None) -> None:
        super().__init__(service, placement, events, on_drained)
        self.service_stages: tuple[tuple[ServiceStage, tuple[InstalledFault, ...]], ...] = ()
        self.holding: tuple[InstalledFault, ...] = ()
        self.deferrals: dict[int, Deferred] = {}

    def rebuild(self) -> None:
        self.service_stages = group_by_stage(self.faults, interceptors.service_stages())
        self.stages = ()  # no topic stage runs here; the line's overflow looks at these
        self.holding = tuple(f for stage, faults in self.service_stages if stage.holds
                             for f in faults)

    def _overflowed(self) -> None:
        if self.holding:
            first = self.holding[0]
            self.count(first, "overflowed")
            if not first.overflow_warned:
                first.overflow_warned = True
                log.warning("faultplane: more than %d responses held on %s; dropping the "
                            "excess", self.line.in_flight(), self.topic)

    def _deferral(self, client: Any, node: Any) -> Deferred | None:
        """The client's way back into its node's executor (one guard condition each)."""
        if node is None:
            return None
        found = self.deferrals.get(id(client))
        if found is None:
            found = self.deferrals[id(client)] = Deferred(node)
        return found

    # -- the two points
    def on_request(self, entry: ServiceEntry, key: RequestKey, request: Any) -> Any:
        for stage, faults in self.service_stages:
            applicable = [f for f in faults if f.applies_to(entry.node)]
            if applicable:
                request = stage.on_request(self, applicable, entry, key, request)
                if request is CONSUMED:
                    return CONSUMED
        return request

    def on_response(self, entry: ServiceEntry, key: RequestKey, response: Any,
                    send: Callable[[Any], None]) -> None:
        for stage, faults in self.service_stages:
            applicable = [f for f in faults if f.applies_to(entry.node)]
            if applicable:
                response = stage.on_response(self, applicable, entry, key, response, send)
                if response is CONSUMED:
                    return
        send(response)

    # -- at a server (rclpy's Executor._take_service, with the chain in between)
    def take_request(self, entry: ServiceEntry, server: Any) -> Execute:
        from rclpy.exceptions import InvalidHandle
        from rclpy.executors import await_or_execute

        try:
            with server.handle:
                request, header = server.handle.service_take_request(server.srv_type.Request)
        except InvalidHandle:  # destroyed meanwhile: nothing to do, as rclpy does
            return _nothing

        async def execute() -> None:
            if header is None:
                return
            key = request_key(request, header.request_id.sequence_number)
            if self.on_request(entry, key, request) is CONSUMED:
                return  # never reaches the callback: the client's future never completes
            response = await await_or_execute(server.callback, request,
                                              server.srv_type.Response())
            self.on_response(entry, key, response,
                             lambda r: server.send_response(r, header))

        return execute

    # -- at a client (Client.call_async and rclpy's Executor._take_client)
    def call(self, entry: ServiceEntry, seq: int, request: Any,
             send: Callable[[Any], Any]) -> Any:
        from rclpy.task import Future

        if self.on_request(entry, request_key(request, seq), request) is CONSUMED:
            return Future()  # type: ignore[no-untyped-call]  # never sent: it never completes (the caller's timeout fires)
        return send(request)

    def take_response(self, entry: ServiceEntry, client: Any, node: Any) -> Execute:
        from rclpy.exceptions import InvalidHandle

        try:
            with client.handle:
                header, response = client.handle.take_response(client.srv_type.Response)
        except InvalidHandle:
            return _nothing
        deferred = self._deferral(client, node)
        executing: list[int] = []  # the executor thread running this response

        def complete(result: Any) -> None:
            try:
                future = client.get_pending_request(header.request_id.sequence_number)
            except KeyError:  # cancelled, or the caller's timeout gave up on it
                return
            future.set_result(result)

        def send(result: Any) -> None:
            # A held response comes back in the delay thread: it completes the future in
            # the executor's thread (through a guard condition), as rclpy does.
            if deferred is None or threading.get_ident() in executing:
                complete(result)
            else:
                deferred(lambda: complete(result))

        async def execute() -> None:
            if header is None:
                return
            executing.append(threading.get_ident())
            self.on_response(entry, (entry.identity, header.request_id.sequence_number),
                             response, send)

        return execute


def attach(registry: Registry, chain: TopicChain, role: str, active: bool) -> None:
    """Put ``chain`` on (or take it off) this process's ``role`` endpoints of its service."""
    attach_entries(registry.services(chain.topic, role), chain, active)


def attach_entries(entries: Iterable[ServiceEntry], chain: TopicChain, active: bool) -> None:
    """Put ``chain`` on (or take it off) ``entries``."""
    for entry in entries:
        if active:
            entry.interceptor = chain
        elif entry.interceptor is chain:
            entry.interceptor = None
