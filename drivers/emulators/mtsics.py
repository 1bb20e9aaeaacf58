"""An MT-SICS balance (Excellence-like) speaking its real bytes.

The mass on the pan comes from ``mass_source()`` (kg; the SimWorld's collector mass when
coupled) plus the collector's own ``container_kg``; time from ``clock`` (world seconds).
Stability: a reading counts as stable when the mass moved by less than ``stable_band_kg``
since the previous reading. Faults: ``faults.silent``/``garble_lines``/``truncate_lines``
(see ``base.Faults``), ``overload``/``underload``/``busy`` flags, ``stream_stop_after``
(SIR goes quiet after that many lines), ``server.drop()``.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from labflux.drivers.emulators.base import Device, Faults


class MtSicsEmulator(Device):
    def __init__(
        self,
        mass_source: Callable[[], float] = lambda: 0.0,
        clock=None,
        rate_hz: float = 10.0,
        capacity_kg: float = 2.2,
        noise_kg: float = 2e-6,
        readability_kg: float = 1e-5,
        container_kg: float = 0.25,
        model: str = "MS6002S",  # a 6200 g × 0.01 g precision balance
        serial_number: str = "B123456789",
        line_end: bytes = b"\r\n",
        seed: int = 0,
        stable_timeout_s: float = 1.0,
        stable_band_kg: float = 5e-5,
    ):
        self.mass_source = mass_source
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
        #: a weight-error code to report (``S S Error 3t``), or None
        self.weight_error: str | None = None
        self.stream_stop_after: int | None = None
        #: commands answered ``EL`` (cannot execute now)
        self.refuse: set[str] = set()
        #: called on every tare (the emulated rig draws its next repeat)
        self.on_tare: Callable[[], None] | None = None
        self.commands: list[str] = []
        self._streaming = False
        self._stream_sent = 0
        self._next_line_at = 0.0
        self._last: tuple[float, float] | None = None
        self._lock = threading.Lock()

    # -- the scale -------------------------------------------------------------------------

    def _world_now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    def _real_per_world(self) -> float:
        return 1.0 / getattr(self.clock, "time_scale", 1.0)

    def gross_kg(self) -> float:
        return float(self.mass_source()) + self.container_kg + float(self.rng.normal(0.0, self.noise_kg))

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

    def _fmt(self, ident: str, status: str, net_kg: float) -> bytes:
        grams = net_kg * 1e3
        decimals = max(0, int(round(-np.log10(self.readability_kg * 1e3))))
        return f"{ident} {status} {grams:>10.{decimals}f} g".encode() + self.line_end

    def _line(self, text: str) -> bytes:
        return text.encode() + self.line_end

    def _weight_reply(self, ident: str, need_stable: bool) -> bytes:
        if self.weight_error:
            return self._line(f"{ident} S Error {self.weight_error}")
        deadline = time.monotonic() + self.stable_timeout_s
        while True:
            status, net = self._weigh()
            if status in ("+", "-", "I"):
                return self._line(f"{ident} {status}")
            if status == "S" or not need_stable:
                return self._fmt(ident, status, net)
            if time.monotonic() >= deadline:
                return self._line(f"{ident} I")
            time.sleep(self._real_per_world() / self.rate_hz)

    # -- commands --------------------------------------------------------------------------

    def handle(self, raw: bytes) -> bytes:
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            return self._line("ET")
        cmd = line.strip()
        self.commands.append(cmd)
        parts = cmd.split()
        if not parts:
            return b""
        head = parts[0]
        if head in self.refuse:
            return self._line("EL")
        if head in ("S", "SI", "SR", "@") and self._streaming:
            self._streaming = False
        if head == "@":
            self.tare_kg = 0.0
            return self._line(f'I4 A "{self.serial_number}"')
        if head == "I1":
            return self._line('I1 A "01" "2.20" "2.20" "" ""')
        if head == "I2":
            return self._line(f'I2 A "{self.model} {self.capacity_kg * 1e3:.4f} g"')
        if head == "I4":
            return self._line(f'I4 A "{self.serial_number}"')
        if head == "S":
            return self._weight_reply("S", need_stable=True)
        if head == "SI":
            return self._weight_reply("S", need_stable=False)
        if head == "SIR":
            self._streaming = True
            self._stream_sent = 0
            self._next_line_at = time.monotonic()
            return b""
        if head in ("T", "TI"):
            status, _ = self._weigh()
            if status in ("+", "-", "I"):
                return self._line(f"{head} {status}")
            if head == "T":
                reply = self._weight_reply("T", need_stable=True)
                if reply.split()[1] == b"I":
                    return reply
                status = "S"
            if self.on_tare is not None:
                self.on_tare()
            gross = self._last[1] if self._last else self.gross_kg()
            self.tare_kg = gross - self.zero_kg
            return self._fmt(head, status, self.tare_kg)
        if head in ("Z", "ZI"):
            status, _ = self._weigh()
            if status == "I":
                return self._line(f"{head} I")
            if status in ("+", "-"):
                return self._line(f"{head} {status}")
            if head == "Z" and self._weight_reply("Z", need_stable=True).split()[1] == b"I":
                return self._line("Z I")
            self.zero_kg = self._last[1] if self._last else self.gross_kg()
            self.tare_kg = 0.0
            return self._line(f"{head} {'A' if head == 'Z' else status}")
        return self._line("ES")

    # -- SIR -------------------------------------------------------------------------------

    def next_tick_s(self) -> float | None:
        if not self._streaming:
            return None
        if self.stream_stop_after is not None and self._stream_sent >= self.stream_stop_after:
            return None
        return self._next_line_at - time.monotonic()

    def tick(self) -> bytes:
        self._stream_sent += 1
        self._next_line_at += self._real_per_world() / self.rate_hz
        now = time.monotonic()
        if self._next_line_at < now - 1.0:  # fell far behind (paused): don't burst
            self._next_line_at = now
        status, net = self._weigh(presample=False)
        if status in ("+", "-", "I"):
            return self._line(f"S {status}")
        return self._fmt("S", status, net)

    def on_disconnect(self) -> None:
        self._streaming = False
