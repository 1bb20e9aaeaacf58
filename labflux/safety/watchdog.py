"""The watchdog: the runner's progress watched from outside its loop.

The runner beats at every step and every chunk of balance readings. If no beat comes for the
deadline (a driver stuck in a blocking call, an instrument that hangs, a process that stalls),
the watchdog's own thread switches the output off over a path that does not wait on the
stalled one (``Rig.emergency_off``), records the stall in the journal and the manifest
(through a handle of its own) with the output state as confirmed ("off", or "unknown"), and
ends the process with exit status 3: the stuck call cannot be unwound from outside.
Operator steps pause it (a person may take an hour).
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Callable

from labflux.store import RunStore, utc_now
from labflux.store.records import RunStopped

#: the run's logger, by its name (``labflux.running.runlog.log``: safety does not import running)
log = logging.getLogger("labflux.run")


class Watchdog:
    def __init__(self, deadline_s: float, on_stall: Callable[[str, float], object], clock=time.monotonic):
        if not deadline_s > 0:
            raise ValueError("the watchdog's deadline must be positive")
        self.deadline_s = float(deadline_s)
        self.on_stall = on_stall
        self.clock = clock
        self.phase = "starting"
        self._last = clock()
        self._paused = False
        self._stop = threading.Event()
        self._fired = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="labflux-watchdog", daemon=True)

    @property
    def fired(self) -> bool:
        return self._fired.is_set()

    def beat(self, phase: str) -> None:
        """Progress: the runner is at ``phase`` now."""
        self.phase = phase
        self._last = self.clock()
        self._paused = False

    def pause(self, phase: str) -> None:
        """A wait with no deadline (an operator step); the next beat ends it."""
        self.phase = phase
        self._paused = True

    def start(self) -> Watchdog:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)

    def _watch(self) -> None:
        poll = min(1.0, self.deadline_s / 10)
        while not self._stop.wait(poll):
            stalled = self.clock() - self._last
            if not self._paused and stalled > self.deadline_s:
                self._fired.set()
                self.on_stall(self.phase, stalled)
                return


def stop_stalled_run(rig, run_dir, phase: str, stalled_s: float, notify=None, exit_process: bool = True) -> str:
    """What the watchdog does when it fires: output off (confirmed or not), the stall recorded,
    the person told, and (by default) the process ended with exit status 3. Returns the output
    state ("off" or "unknown")."""

    state = "unknown"
    try:
        if rig.emergency_off is not None:
            state = rig.emergency_off()
    except Exception as exc:  # noqa: BLE001 - the state stays unknown, and is said to be
        log.error("watchdog: switching the output off failed: %s", exc)
    reason = f"watchdog: no progress for {stalled_s:.0f} s while {phase} (a hung instrument or driver)"
    hand = "" if state == "off" else "; the output state is UNKNOWN: switch the amplifier off by hand"
    log.error("%s; output %s%s", reason, state, hand)
    store = RunStore(run_dir)  # a handle of its own: the stalled thread may hold the other
    try:
        store.update_manifest(status="failed", reason=reason, finished_utc=utc_now(), shaker_state=state)
        stopped = RunStopped(reason, True if state == "off" else None, state)
        store.journal(stopped.event, sync=True, **stopped.fields())
    except Exception as exc:  # noqa: BLE001 - said below; the process still ends
        log.error("watchdog: could not record the stall: %s", exc)
    finally:
        store.close()
    print(f"Run stopped by the watchdog: {reason}; output {state}{hand} ({run_dir}).", file=sys.stderr, flush=True)
    if notify is not None:
        notify("failed")
    if exit_process:
        os._exit(3)
    return state
