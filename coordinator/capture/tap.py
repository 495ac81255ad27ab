"""The capture's published stream (``include_published=True``): every agent forwards what
its process publishes, before any fault, as signed binary frames; written on parallel
``/faultplane/published/<topic>`` channels."""

from __future__ import annotations

import contextlib
import logging
import secrets
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from faultplane_agent import protocol

from ..events import CaptureTap, Event
from ..msgdefs import DefinitionNotFound, message_definition, schema_name
from .handle import Capture
from .recorder import hidden_topic

if TYPE_CHECKING:
    from ..coordinator import Coordinator

log = logging.getLogger("faultplane.capture")

PUBLISHED_PREFIX = "/faultplane/published"


class TapReceiver:
    """Switches the agents' taps on (``start``, and for each agent that joins meanwhile:
    ``add_agent``) and off (``stop``), and queues the frames they send (``put``); a
    topic without a message definition is ``skip``-ped."""

    def __init__(self, coord: Coordinator, capture: Capture, *, topics: list[str] | None,
                 put: Callable[[tuple[Any, ...]], None], record: Callable[[Event], None],
                 skip: Callable[[str, str], None], stop: threading.Event) -> None:
        self._coord = coord
        self._capture = capture
        self._topics = topics
        self._put = put
        self._record = record
        self._skip = skip
        self._stop = stop
        self._tap_id = secrets.token_hex(8)
        self._subscriber: Any = None
        self._thread: threading.Thread | None = None
        self._frames: dict[str, int] = {}  # agent -> last frame number (replay guard)
        self._channels: set[str] = set()
        self._last = 0.0
        self._joiners: list[threading.Thread] = []

    def _body(self, enable: bool) -> dict[str, Any]:
        return {"tap_id": self._tap_id, "enable": enable, "topics": self._topics}

    def start(self) -> None:
        """Ask every agent to forward what it publishes (before the faults) to us."""
        import zenoh

        coord = self._coord
        self._subscriber = coord.control.declare_subscriber(
            protocol.agent_tap_key(coord.session_id), zenoh.handlers.FifoChannel(8192))
        self._thread = threading.Thread(target=self._receive_loop,
                                        name="faultplane-capture-tap", daemon=True)
        self._thread.start()
        self._send(True, coord.control.agent_ids())

    def add_agent(self, agent_id: str) -> None:
        """Tap an agent that joined during the capture (off the caller's thread: the
        control plane's, which must not wait for its own answers)."""
        joiner = threading.Thread(target=self._join, args=(agent_id,),
                                  name="faultplane-capture-tap-join", daemon=True)
        self._joiners.append(joiner)
        joiner.start()

    def _send(self, enable: bool, agents: set[str]) -> None:
        coord = self._coord
        result = coord.control.command(protocol.CMD_TAP, self._body(enable), agents,
                                       coord.ack_timeout)
        refused = sorted(a for a, ack in result.acks.items() if not ack.get("ok", False))
        dropped = {a: int(ack["dropped"]) for a, ack in result.acks.items()
                   if int(ack.get("dropped", 0)) > 0}
        self._record(CaptureTap(enable=enable,
                                agents=sorted(a for a in result.acks if a not in refused),
                                missing=sorted(result.missing), refused=refused,
                                dropped=dropped))
        if enable and (refused or result.missing):
            log.warning("faultplane capture: no published stream from agents %s",
                        ", ".join(refused + sorted(result.missing)))
        if dropped:
            log.warning("faultplane capture: the published stream misses messages the tap "
                        "could not queue: %s", ", ".join(f"{n} of agent {a}"
                                                        for a, n in sorted(dropped.items())))

    def _join(self, agent_id: str) -> None:
        if self._stop.is_set() or not self._coord.started:
            return
        try:
            self._send(True, {agent_id})
        except Exception:
            log.debug("faultplane capture: tap for %s failed", agent_id, exc_info=True)

    def _receive_loop(self) -> None:
        control = self._coord.control
        receiver = self._subscriber
        warned = False
        while True:
            try:
                sample = receiver.recv()
            except Exception:  # undeclared: the capture is over
                return
            try:
                header, data = control.verify_frame(sample.payload.to_bytes())
                agent, number = str(header["agent"]), int(header["n"])
                if number <= self._frames.get(agent, 0):
                    raise protocol.ProtocolError(f"replayed frame {number} of {agent}")
                self._frames[agent] = number
                self._last = time.monotonic()
                self._message(header, data)
            except Exception as exc:
                if not warned:
                    warned = True
                    log.warning("faultplane capture: tapped message refused: %s", exc)

    def _message(self, header: dict[str, Any], data: bytes) -> None:
        topic, type_name = str(header["topic"]), str(header["type"])
        if self._topics is None and (hidden_topic(topic) or topic.startswith("/faultplane/")):
            return
        channel = PUBLISHED_PREFIX + topic
        if channel not in self._channels:
            try:
                definition = message_definition(type_name)
            except (DefinitionNotFound, ValueError) as exc:
                self._channels.add(channel)
                self._skip(channel, f"{type_name}: {exc}")
                return
            self._channels.add(channel)
            self._put(("channel", channel, schema_name(type_name), definition, None))
        if self._capture.is_skipped(channel):
            return
        # The agent's clock: on the coordinator's, as every timestamp of the capture.
        shift = self._coord.control.to_coordinator_time(str(header["agent"]), 0.0)
        stamp = int(header["time_ns"]) + round(shift * 1e9)
        self._put(("msg", channel, data, stamp, stamp, int(header["seq"]) & 0xFFFFFFFF))

    def stop(self) -> None:
        """Switch every tap off, let what is in flight arrive, stop receiving."""
        coord = self._coord
        if self._subscriber is None:
            return
        try:
            for joiner in list(self._joiners):  # none may enable after the disable
                joiner.join(coord.ack_timeout + 1.0)
            if coord.started:
                self._send(False, coord.control.agent_ids())
                # The agents flushed before acking; let what is in flight arrive.
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline and \
                        time.monotonic() - self._last < 0.1:
                    self._stop.wait(0.02)
        finally:
            subscriber, self._subscriber = self._subscriber, None
            with contextlib.suppress(Exception):
                subscriber.undeclare()
            if self._thread is not None:
                self._thread.join(2.0)
