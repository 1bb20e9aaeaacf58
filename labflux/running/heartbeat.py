"""The run's heartbeat: every step and every chunk of balance readings beats it. A beat tells
the watchdog the run is alive (at which phase), and the shaker's guardian too (a process of its
own, reading the run's pulse file: ``labflux.safety.guardian``), and is where a stop asked from
another process (``labflux stop``, ``instrument shaker off``) is honoured, as Ctrl-C would be."""

from __future__ import annotations

import logging
from collections.abc import Callable

from labflux.safety.stop_request import StopRequested

log = logging.getLogger("labflux.run")


class Heartbeat:
    def __init__(self, watchdog=None, guardian=None):
        """``watchdog``: a ``Watchdog`` (started and stopped with the run), or None; ``guardian``:
        the guardian's handle (its pulse beaten and paused here), or None."""
        self.watchdog = watchdog
        self.guardian = guardian
        #: a stop asked from another process (the request: who and why), honoured at the next beat
        self.stop_request: dict | None = None
        self._stop_raised = False
        #: told at every beat (e.g. the notice of an operator step due); one that fails is logged, never raised
        self.listeners: list[Callable[[], None]] = []

    def start(self) -> None:
        if self.watchdog is not None:
            self.watchdog.start()

    def stop(self) -> None:
        if self.watchdog is not None:
            self.watchdog.stop()

    def request_stop(self, request: dict) -> None:
        """Stop at the next beat, as Ctrl-C would (called from the stop listener's thread)."""
        self.stop_request = request

    def beat(self, phase: str, stoppable: bool = True) -> None:
        if self.watchdog is not None:
            self.watchdog.beat(phase)
        if self.guardian is not None:
            self.guardian.beat(phase)
        for listener in self.listeners:
            try:
                listener()
            except Exception as exc:  # noqa: BLE001 - a listener never stops the run
                log.warning("a heartbeat listener failed: %s: %s", type(exc).__name__, exc)
        if stoppable:
            self.stop_if_asked()

    def pause(self, phase: str) -> None:
        """A wait with no deadline of the watchdog's (a person at the rig); the next beat ends it."""
        if self.watchdog is not None:
            self.watchdog.pause(phase)
        if self.guardian is not None:
            self.guardian.pause(phase)

    def stop_if_asked(self) -> None:
        """Raise ``StopRequested`` once, when a stop was asked."""
        if self.stop_request is not None and not self._stop_raised:
            self._stop_raised = True
            raise StopRequested(f"stop requested by process {self.stop_request.get('from_pid')}")
