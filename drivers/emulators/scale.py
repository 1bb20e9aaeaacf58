"""The pan of an emulated balance, whatever protocol it speaks: mass, zero, tare, stability,
over- and underload, and the time it answers in.

The mass on the pan comes from ``mass_source()`` (kg; the SimWorld's collector mass when
coupled) plus the collector's own ``container_kg``; time from ``clock`` (world seconds). A
stream keeps the balance's cadence in world time whatever the load: a stream thread held up
sends the lines it owes, each with the pan as it was when the line was due (``mass_at(t_s)``,
the source's mass at a past world time, when given; else interpolated between the last line's
and now).
Stability: a reading counts as stable when the mass moved by less than ``stable_band_kg``
since the previous reading. ``overload``/``underload``/``busy`` flags force those states;
``stick`` freezes the pan where it is (a jammed pan: the same gross reading, stable, whatever
falls on it, a tare zeroing the frozen reading).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np

from labflux.drivers.emulators.base import Device, Faults

#: a governed world runs at most this many line periods ahead of the next stream line due, and
#: of the oldest line sent and not yet read by the host
PACE_LINES = 2.0
#: a stream thread that sent no line for this long (wall s) is blocked (a port nobody reads),
#: as is a host that read none of the lines sent for as long: the world does not wait for them
PACE_STALL_WALL_S = 0.25
#: a stream thread this far behind (rig seconds, and at least a wall second) was paused, not
#: held up: it starts again from now rather than send every line it owes (a balance's buffer
#: would have overflowed)
OWED_RIG_S = 30.0


class ScaleEmulator(Device):
    def __init__(
        self,
        mass_source: Callable[[], float] = lambda: 0.0,
        clock=None,
        rate_hz: float = 10.0,
        capacity_kg: float = 2.2,
        noise_kg: float = 2e-6,
        readability_kg: float = 1e-5,
        container_kg: float = 0.25,
        *,  # the identity and the rest by name (a subclass's own model= cannot meet a positional one)
        model: str = "",
        serial_number: str = "",
        line_end: bytes = b"\r\n",
        seed: int = 0,
        stable_timeout_s: float = 1.0,
        stable_band_kg: float = 5e-5,
        mass_at: Callable[[float], float] | None = None,
    ):
        self.mass_source = mass_source
        #: the source's mass at a world time (a late line's due time), or None: interpolated
        self.mass_at = mass_at
        #: (due rig s, idle wall s) of the oldest stream line sent and not yet read by the host,
        #: or None (all read): the pty server's ``unread.UnreadLines.oldest``, when a governed
        #: world also waits for the host's reader; None: it does not
        self.unread_lines: Callable[[], tuple[float, float] | None] | None = None
        self.clock = clock
        self.rate_hz = rate_hz
        self.capacity_kg = capacity_kg
        self.noise_kg = noise_kg
        self.readability_kg = readability_kg
        self.container_kg = container_kg
        self.model = model
        self.serial_number = serial_number
        self.line_end = line_end
        self.rng = np.random.default_rng(seed)
        self.faults = Faults(seed)
        self.stable_timeout_s = stable_timeout_s
        self.stable_band_kg = stable_band_kg
        self.zero_kg = 0.0
        self.tare_kg = 0.0
        self.overload = False
        self.underload = False
        self.busy = False
        #: a weight-error code to report (MT-SICS ``S S Error 3t``, SBI ``Err 003``), or None
        self.weight_error: str | None = None
        #: the stream goes quiet after this many lines (a balance that stops streaming)
        self.stream_stop_after: int | None = None
        #: commands refused (MT-SICS answers ``EL``)
        self.refuse: set[str] = set()
        #: called on every tare (the emulated rig draws its next repeat)
        self.on_tare: Callable[[], None] | None = None
        self.commands: list[str] = []
        #: the gross mass a jammed pan is frozen at (``stick``), None when it moves freely
        self.stuck_gross_kg: float | None = None
        self._streaming = False
        self._stream_sent = 0
        self._next_line_at = 0.0
        self._last_tick_wall_s = 0.0
        self._last: tuple[float, float] | None = None
        #: the world time the stream line being made was due, when it is late (the server thread
        #: was held up): the line reports the pan as it was then, as a balance's own clock would
        self._due_s: float | None = None
        self._source_last: tuple[float, float] | None = None  #: (world s, mass_source) last reported
        self._lock = threading.Lock()

    # -- the scale -------------------------------------------------------------------------

    def _rig_now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    def _world_now(self) -> float:
        return self._rig_now() if self._due_s is None else self._due_s

    def _real_per_world(self) -> float:
        return 1.0 / getattr(self.clock, "time_scale", 1.0)

    def stick(self, on: bool) -> None:
        """Freeze the pan's reading where it is now (``on``), or free it."""
        self.stuck_gross_kg = None
        if on:
            self.stuck_gross_kg = self.gross_kg()

    def gross_kg(self) -> float:
        if self.stuck_gross_kg is not None:
            return self.stuck_gross_kg
        return self._source_kg() + self.container_kg + float(self.rng.normal(0.0, self.noise_kg))

    def _source_kg(self) -> float:
        """The source's mass at the line's time: for a late line, ``mass_at`` its due time, or
        without one interpolated between the last value reported and now (the source only moves
        forward)."""
        t = self._world_now()
        if self._due_s is not None and self.mass_at is not None:
            m = float(self.mass_at(t))
            self._source_last = (t, m)
            return m
        m = float(self.mass_source())
        last = self._source_last
        if self._due_s is not None and last is not None:
            t_now = self._rig_now()
            if t <= last[0]:
                m, t = last[1], last[0]
            elif t_now > last[0]:
                m = last[1] + (m - last[1]) * (t - last[0]) / (t_now - last[0])
        self._source_last = (t, m)
        return m

    def _weigh(self, presample: bool = True) -> tuple[str, float | None]:
        """('S'|'D'|'+'|'-'|'I', net kg). Without a recent reading to compare with, take one
        more a line period later (``presample``) or call it dynamic (in a stream)."""
        if self.busy:
            return "I", None
        gross = self.gross_kg()
        if self.overload or gross > self.capacity_kg:
            return "+", None
        if self.underload or gross - self.zero_kg < -0.01 * self.capacity_kg:
            return "-", None
        t = self._world_now()
        period = 1.0 / self.rate_hz
        if (self._last is None or t - self._last[0] > 1.0) and not presample:
            self._last = (t, gross)
            net = gross - self.zero_kg - self.tare_kg
            return "D", round(net / self.readability_kg) * self.readability_kg
        if self._last is None or t - self._last[0] > 1.0:
            self._last = (t, gross)
            time.sleep(period * self._real_per_world())
            t, gross = self._world_now(), self.gross_kg()
        # movement over one line period, whatever the time since the last reading
        moved = abs(gross - self._last[1]) * period / max(t - self._last[0], period)
        stable = moved <= self.stable_band_kg
        self._last = (t, gross)
        net = gross - self.zero_kg - self.tare_kg
        net = round(net / self.readability_kg) * self.readability_kg
        return ("S" if stable else "D"), net

    # -- streaming (MT-SICS SIR, SBI autoprint) ----------------------------------------------

    def paced_until_rig_s(self) -> float:
        """The latest rig time a governed world may show (``rigclock.GovernedClock.add_pacer``):
        ``PACE_LINES`` line periods past the next line due while the stream runs and its thread
        sends lines, and past the oldest line sent that the host has not read (``unread_lines``)
        while it reads; no limit otherwise (no stream, a thread blocked writing to a port nobody
        reads, or a host that read nothing, for ``PACE_STALL_WALL_S``: the world does not wait
        for those)."""
        ahead_s = PACE_LINES / self.rate_hz
        limit = math.inf
        stopped = self.stream_stop_after is not None and self._stream_sent >= self.stream_stop_after
        if self._streaming and not stopped and time.monotonic() - self._last_tick_wall_s <= PACE_STALL_WALL_S:
            limit = self._next_line_at + ahead_s
        unread = self.unread_lines() if self.unread_lines is not None else None
        if unread is not None and unread[1] <= PACE_STALL_WALL_S:
            limit = min(limit, unread[0] + ahead_s)
        return limit

    def start_stream(self) -> None:
        self._streaming = True
        self._stream_sent = 0
        self._last_tick_wall_s = time.monotonic()
        self._next_line_at = self._rig_now()  #: rig seconds: the lines keep the world's time, held up or not

    def stream_line(self) -> bytes:  # pragma: no cover - interface
        """One line of the stream in the protocol's bytes."""
        raise NotImplementedError

    def next_tick_s(self) -> float | None:
        if not self._streaming:
            return None
        if self.stream_stop_after is not None and self._stream_sent >= self.stream_stop_after:
            return None
        return (self._next_line_at - self._rig_now()) * self._real_per_world()

    def tick(self) -> bytes:
        self._stream_sent += 1
        self._last_tick_wall_s = time.monotonic()
        due = self._next_line_at
        self._next_line_at += 1.0 / self.rate_hz
        now = self._rig_now()
        if self._next_line_at < now - max(OWED_RIG_S, 1.0 / self._real_per_world()):  # paused: start again
            self._next_line_at = now
            due = now
        # a line sent late (this thread was held up) catches up in a burst, each line the pan at
        # its due time: the driver dates it by the balance's cadence (a governed world clock,
        # rigclock.GovernedClock, stood still meanwhile: no burst)
        self._due_s = due if due < now else None
        self.tick_due_s = due
        try:
            return self.stream_line()
        finally:
            self._due_s = None

    def on_disconnect(self) -> None:
        self._streaming = False
