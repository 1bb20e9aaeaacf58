"""The emulated rig's clock, served, and whether the emulators keep its time scale.

``labflux emulate --time-scale X`` runs the simulated world X times faster than the wall
clock; its instruments keep that pace only while their threads get the CPU when they are due.
A thread held up for h wall seconds answers h·X seconds late on the rig's clock: at X = 25 a
20 ms hold-up is half a second of rig time, five balance lines. ``ScaleMonitor`` measures those
hold-ups (a thread that should wake every few milliseconds, and how late it wakes) and says
the scale does not hold when one in the last window exceeds ``TOLERANCE_RIG_S``.

``GovernedClock`` is a world clock that waits for its instruments: when the emulators' process
could not run (no thread of it read the clock for longer than ``HOLD_UP_WALL_S``: the monitor
reads it every few milliseconds), the world stands still for that time instead of jumping
ahead of instruments that could not keep up; and it never runs more than a little ahead of a
balance stream whose thread falls behind its line rate (``add_pacer``). An emulated rig in the
same process as the run (tests, benches) uses it, and the run reads that very clock; its time
scale then holds in rig time whatever the load, only the wall time stretches (``real_s`` is
the wall time of a process never held up).

``ClockService`` serves the rig clock on its own socket: ``CLOCK?`` is answered
``<rig seconds> <time scale> HOLDING|BEHIND <worst hold-up, rig seconds>``, so that a client
(``drivers.clock.ServedClock``) reads the world's time instead of assuming it, and can tell
when the emulators fall behind it.
"""

from __future__ import annotations

import collections
import math
import threading
import time

from labflux.drivers.clock import MonotonicClock
from labflux.drivers.emulators.base import Device, Faults

#: the longest hold-up (rig seconds) with which the scale still holds: half the ten line
#: periods of silence a balance stream may have (``drivers.balance_stream.MAX_GAP_PERIODS``)
TOLERANCE_RIG_S = 0.5
#: how long a hold-up counts against the scale (wall seconds)
WINDOW_WALL_S = 5.0
#: how often the monitor's thread asks to wake (wall seconds)
PERIOD_WALL_S = 0.005
#: a governed clock not read for longer than this (wall seconds) was held up: the world waits
HOLD_UP_WALL_S = 0.010


class GovernedClock(MonotonicClock):
    """The wall clock sped up ``time_scale`` times, less every hold-up of its process: a gap of
    more than ``hold_up_wall_s`` between two reads (the ``ScaleMonitor`` reads it every
    ``PERIOD_WALL_S``) counts ``hold_up_wall_s`` only. It never goes back; ``held_wall_s`` is
    the wall time the world has waited in all.

    It does not wait for a process whose threads still run, only slowly (the CPU shared with
    other work): a run's exchanges with the instruments then cost rig time (a loop update took
    5.8 rig s at × 50 beside four busy processes and the test suite's workers, 0.35 quiet), so a settle over it makes its
    loop updates before its rig-time timeout may fail it, as over a served clock
    (``emulated_world``, ``labflux.hal.settle_update_floor``)."""

    #: an emulated world's time (``labflux.hal.settle_update_floor``)
    emulated_world = True

    def __init__(self, time_scale: float = 1.0, hold_up_wall_s: float = HOLD_UP_WALL_S):
        super().__init__(time_scale)
        self.hold_up_wall_s = hold_up_wall_s
        self.held_wall_s = 0.0
        self._last_read = self.epoch
        self._last_rig_s = 0.0
        self._read_lock = threading.Lock()
        self._pacers: list = []

    def add_pacer(self, limit) -> None:
        """``limit()``: the latest rig time the world may show now (``math.inf``: no limit), e.g.
        a balance stream's next line due plus a little: the world waits for an instrument whose
        thread cannot keep the pace (the CPU shared with other work), not only for a held-up
        process. It must not read this clock."""
        self._pacers.append(limit)

    def now(self) -> float:
        with self._read_lock:
            wall = time.monotonic()
            gap = wall - self._last_read
            if gap > self.hold_up_wall_s:
                self.held_wall_s += gap - self.hold_up_wall_s
            self._last_read = wall
            rig_s = (wall - self.epoch - self.held_wall_s) * self.time_scale
            limit = min((pace() for pace in self._pacers), default=math.inf)
            if rig_s > limit:  # an instrument is behind: the world waits for it
                rig_s = max(limit, self._last_rig_s)
                self.held_wall_s = wall - self.epoch - rig_s / self.time_scale
            self._last_rig_s = rig_s
            return rig_s

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0:
            self.sleep_until(self.now() + duration_s)


class ScaleMonitor:
    """Hold-ups of a thread that wakes every ``period_s`` wall seconds, in rig seconds."""

    def __init__(
        self,
        clock,
        period_s: float = PERIOD_WALL_S,
        window_s: float = WINDOW_WALL_S,
        tolerance_rig_s: float = TOLERANCE_RIG_S,
    ):
        self.clock = clock
        self.period_s = period_s
        self.window_s = window_s
        self.tolerance_rig_s = tolerance_rig_s
        self._late: collections.deque[tuple[float, float]] = collections.deque()  #: (wall at, rig s late)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="emulator-scale-monitor", daemon=True)

    def start(self) -> ScaleMonitor:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        scale = getattr(self.clock, "time_scale", 1.0)
        due = time.monotonic() + self.period_s
        while not self._stop.wait(max(0.0, due - time.monotonic())):
            self.clock.now()  # a governed clock learns of hold-ups by being read
            now = time.monotonic()
            late_rig_s = max(0.0, now - due) * scale
            with self._lock:
                if late_rig_s > 0.1 * self.tolerance_rig_s:
                    self._late.append((now, late_rig_s))
                while self._late and self._late[0][0] < now - self.window_s:
                    self._late.popleft()
            due = max(due + self.period_s, now)  # a hold-up is not made up in a burst

    def worst_late_rig_s(self) -> float:
        """The longest hold-up in the last window, in rig seconds."""
        now = time.monotonic()
        with self._lock:
            return max((s for t, s in self._late if t >= now - self.window_s), default=0.0)

    @property
    def holding(self) -> bool:
        return self.worst_late_rig_s() <= self.tolerance_rig_s

    def describe(self) -> str:
        scale = getattr(self.clock, "time_scale", 1.0)
        late = self.worst_late_rig_s()
        if late <= self.tolerance_rig_s:
            return f"time × {scale:g} holds (longest hold-up {late:.2f} rig s)"
        return (
            f"cannot keep time × {scale:g}: the emulators were held up {late:.2f} rig s "
            f"({late / scale * 1e3:.0f} ms of wall time; more than {self.tolerance_rig_s:g} rig s); "
            f"use a smaller --time-scale"
        )


class ClockService(Device):
    """``CLOCK?`` → ``<rig s> <scale> HOLDING|BEHIND <worst hold-up rig s>``."""

    def __init__(self, clock, monitor: ScaleMonitor):
        self.faults = Faults()
        self.clock = clock
        self.monitor = monitor

    def handle(self, raw: bytes) -> bytes:
        if raw.strip().upper() != b"CLOCK?":
            return b"ERR unknown command (CLOCK? only)\r\n"
        late = self.monitor.worst_late_rig_s()
        state = "HOLDING" if late <= self.monitor.tolerance_rig_s else "BEHIND"
        return f"{self.clock.now():.6f} {self.clock.time_scale:g} {state} {late:.3f}\r\n".encode()
