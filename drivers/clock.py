"""The hardware rig's clock: monotonic seconds, optionally sped up.

A real rig runs at ``time_scale = 1``. Emulated instruments (``labflux emulate``) may run
their simulated world ``time_scale`` times faster than the wall clock; the driver side then
uses the same scale, so protocol durations keep their meaning and a rehearsal is short.
"""

from __future__ import annotations

import threading
import time

from labflux.drivers.errors import DriverError, ProtocolError


class MonotonicClock:
    """``now()``: scaled seconds since ``epoch`` (a ``time.monotonic`` value)."""

    def __init__(self, time_scale: float = 1.0, epoch: float | None = None):
        if not time_scale > 0:
            raise ValueError(f"time_scale must be > 0, not {time_scale}")
        self.time_scale = float(time_scale)
        self.epoch = time.monotonic() if epoch is None else float(epoch)

    def now(self) -> float:
        return (time.monotonic() - self.epoch) * self.time_scale

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s / self.time_scale)

    def real_s(self, duration_s: float) -> float:
        """Wall-clock seconds that ``duration_s`` of this clock's time takes."""
        return duration_s / self.time_scale

    def sleep_until(self, t_s: float) -> None:
        """Return once ``now()`` has reached ``t_s`` (at once if it has)."""
        while (left := t_s - self.now()) > 0:
            time.sleep(left / self.time_scale)


#: The wall's own monotonic clock (``now()`` is ``time.monotonic()``): what a driver given no
#: rig clock uses.
WALL = MonotonicClock(1.0, epoch=0.0)


def or_wall(clock):
    """``clock``, or the wall's monotonic clock when there is none (one default for every driver)."""
    return WALL if clock is None else clock


#: Rig clocks served by this very process (an emulated rig in a test or a bench), by the
#: address they are served at: a client in the same process reads the object itself, not an
#: estimate of it over a socket (``in_process_clock``).
_SERVED_HERE: dict[str, object] = {}
_SERVED_HERE_LOCK = threading.Lock()


def serve_in_process(address: str, clock) -> None:
    with _SERVED_HERE_LOCK:
        _SERVED_HERE[address] = clock


def withdraw_in_process(address: str) -> None:
    with _SERVED_HERE_LOCK:
        _SERVED_HERE.pop(address, None)


def in_process_clock(address: str):
    """The clock this process serves at ``address``, or None (a rig in another process, or real)."""
    with _SERVED_HERE_LOCK:
        return _SERVED_HERE.get(address)


class ServedClock(MonotonicClock):
    """The rig clock an emulated rig serves (``labflux emulate``: ``CLOCK?`` on the rig file's
    ``[clock] port``), read every ``resync_s`` wall seconds by a thread of its own and followed
    at its scale in between (``now()`` never waits for the link); it never goes back.
    ``holding`` is False while the emulators say they cannot keep their time scale
    (``drivers.emulators.rigclock``), ``late_rig_s`` says by how much. A read that fails
    keeps the clock running at its scale from the last good one. ``close()`` stops the reads."""

    #: an emulated world's time (``labflux.hal.settle_update_floor``)
    emulated_world = True

    def __init__(self, transport, time_scale: float = 1.0, resync_s: float = 0.5):
        super().__init__(time_scale)
        self.transport = transport
        self.resync_s = resync_s
        self.holding = True
        self.late_rig_s = 0.0
        self._lock = threading.Lock()
        self._last = 0.0
        self._stop = threading.Event()
        self._sync()  # the first read's error goes to the caller (a wrong port)
        self._thread = threading.Thread(target=self._follow, name="rig-clock", daemon=True)
        self._thread.start()

    def _sync(self) -> None:
        w0 = time.monotonic()
        reply = self.transport.query("CLOCK?")
        w1 = time.monotonic()
        try:
            t_s, scale, state, late = reply.split()
            t_s, scale, late = float(t_s), float(scale), float(late)
        except ValueError:
            raise ProtocolError(f"the rig clock answered {reply!r} to CLOCK?") from None
        with self._lock:
            # the rig time at the read's midpoint: now() = (monotonic − epoch) × scale
            self.epoch = 0.5 * (w0 + w1) - t_s / scale
            self.time_scale = scale
            self.holding = state == "HOLDING"
            self.late_rig_s = late

    def _follow(self) -> None:
        while not self._stop.wait(self.resync_s):
            try:
                self._sync()
            except DriverError:
                continue  # the clock runs on at its scale; the next read may succeed

    def now(self) -> float:
        with self._lock:
            self._last = max(self._last, (time.monotonic() - self.epoch) * self.time_scale)
            return self._last

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
