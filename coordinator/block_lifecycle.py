"""What every ``with`` block of a run shares: entered once, on one coordinator, listening.

``FaultBlock`` and ``NodeProcessBlock`` (``kill_node``'s and ``pause_node``'s base) derive
from :class:`RunBlock`: the entry calls
:meth:`RunBlock.enter_once` (the given coordinator, else the current one), the block
hears the run's events through :meth:`RunBlock.on_event` between :meth:`listen` and
:meth:`stop_listening`.
"""

from __future__ import annotations

from typing import Any

from .coordinator import Coordinator, resolve_coordinator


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
    def coordinator(self) -> Coordinator:
        """The coordinator the entry resolved (RuntimeError before the entry)."""
        if self._coordinator is None:
            raise RuntimeError(f"the {self.what} block was not entered")
        return self._coordinator

    def listen(self) -> None:
        self.coordinator.add_event_listener(self.on_event)

    def stop_listening(self) -> None:
        self.coordinator.remove_event_listener(self.on_event)

    def on_event(self, event: dict[str, Any]) -> None:
        """One event of the run while the block listens (nothing by default)."""
