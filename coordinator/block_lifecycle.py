"""What every ``with`` block of a run shares: entered once, on one coordinator, listening.

``FaultBlock``, ``CaptureBlock`` and ``NodeProcessBlock`` (``kill_node``'s and
``pause_node``'s base) derive from :class:`RunBlock`: the entry calls
:meth:`RunBlock.enter_once` (the given coordinator, else the current one), the block
hears the run's typed events (:mod:`faultplane.events`) through :meth:`RunBlock.on_event`
between :meth:`listen` and :meth:`stop_listening`.
"""

from __future__ import annotations

from .coordinator import Coordinator, resolve_coordinator
from .events import Event


class RunBlock:
    """Base of a run's ``with`` blocks; ``what`` names the block in errors."""

    what = "block"

    def __init__(self, coordinator: Coordinator | None) -> None:
        self._requested_coordinator = coordinator
        self._coordinator: Coordinator | None = None
        self._entered = False

    def enter_once(self) -> Coordinator:
        """The block's coordinator, resolved now; RuntimeError on a second entry."""
        if self._entered:
            raise RuntimeError(f"a {self.what} block can be entered only once")
        self._entered = True
        self._coordinator = resolve_coordinator(self._requested_coordinator)
        return self._coordinator

    @property
    def entered(self) -> bool:
        """True once the entry resolved a coordinator."""
        return self._coordinator is not None

    @property
    def coordinator(self) -> Coordinator:
        """The coordinator the entry resolved (RuntimeError before the entry)."""
        if self._coordinator is None:
            raise RuntimeError(f"the {self.what} block was not entered")
        return self._coordinator

    def listen(self) -> None:
        self.coordinator.events.subscribe(self.on_event)

    def stop_listening(self) -> None:
        self.coordinator.events.unsubscribe(self.on_event)

    def on_event(self, event: Event) -> None:
        """One event of the run while the block listens (nothing by default)."""
