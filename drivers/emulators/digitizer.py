"""A two-channel digitizer reading two IEPE accelerometers.

``source(t0_s, n, rate_hz) -> (2, n)`` gives the acceleration in g at each sensor over an
acquisition starting at world time ``t0_s`` (the plant's response to the generator's drive
when coupled). Each channel converts g to volts with its sensor's true sensitivity, adds
seeded noise, clips at ±range and quantises to int16. Faults per channel:
``dead[ch]`` (open sensor: noise only), ``gain[ch]`` (loose or mis-calibrated sensor),
``delay_s[ch]`` (a phase lag of 360° f delay: rocking), plus the common ``faults``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from labflux.drivers.clock import or_wall
from labflux.drivers.emulators.scpi import ScpiDevice


def sine_source(gamma=(1.0, 1.0), frequency_hz=50.0, phase_deg=(0.0, 0.0), second_harmonic=0.01):
    """A fixed vibration (for standalone tests): Γ per sensor at ``frequency_hz``."""

    def source(t0: float, n: int, rate: float) -> np.ndarray:
        t = t0 + np.arange(n) / rate
        w = 2 * np.pi * frequency_hz * t
        out = np.empty((2, n))
        for ch in range(2):
            ph = np.radians(phase_deg[ch])
            out[ch] = gamma[ch] * (np.cos(w + ph) + second_harmonic * np.cos(2 * (w + ph)))
        return out

    return source


class DigitizerEmulator(ScpiDevice):
    def __init__(
        self,
        source: Callable[[float, int, float], np.ndarray] = sine_source(),  # noqa: B008 - pure; ruff names this module after the clone folder (root __init__.py)
        clock=None,
        sensitivity_mv_per_g=(100.0, 100.0),
        noise_v: float = 2e-4,
        range_v: float = 5.0,
        seed: int = 0,
        max_rate_hz: float = 100_000.0,
        max_points: int = 200_000,
        conditioner_gain: float = 1.0,
    ):
        super().__init__(seed)
        #: V/V of the IEPE signal conditioner ahead of the digitizer
        self.conditioner_gain = conditioner_gain
        self.idn = f"labflux,EMU-DIG2,DG{seed:06d},1.0"
        self.source = source
        self.clock = clock
        self.sensitivity = list(sensitivity_mv_per_g)
        self.noise_v = noise_v
        self.range_v = [range_v, range_v]
        self.rng = np.random.default_rng(seed)
        self.max_rate_hz = max_rate_hz
        self.max_points = max_points
        self.rate_hz = 10_000.0
        self.points = 1000
        self.wave_source = 1
        self.dead = [False, False]
        self.gain = [1.0, 1.0]
        self.delay_s = [0.0, 0.0]
        self.acquisitions = 0
        self._pending: tuple[float, float] | None = None  # (world t0, world t done)
        self._data: np.ndarray | None = None
        self._t0 = 0.0
        self.table += self._commands()

    def _commands(self) -> list:
        """The instrument's own commands (a subclass that is another instrument replaces them)."""
        return [
            (("ACQuire", "SRATe"), self._srat),
            (("ACQuire", "POINts"), self._poin),
            (("CHANnel", "RANGe"), self._rang),
            (("DIGitize",), self._dig),
            (("WAVeform", "SOURce"), self._wsour),
            (("WAVeform", "FORMat"), self._wform),
            (("WAVeform", "PREamble"), self._wpre),
            (("WAVeform", "DATA"), self._wdata),
        ]

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    def _scale(self) -> float:
        return getattr(self.clock, "time_scale", 1.0)

    def _srat(self, s, a, q):
        if q:
            return f"{self.rate_hz:+.6E}"
        v = self.number(a, 1.0, self.max_rate_hz)
        if v is not None:
            self.rate_hz = v

    def _poin(self, s, a, q):
        if q:
            return f"{self.points:d}"
        v = self.number(a, 16, self.max_points)
        if v is not None:
            self.points = int(v)

    def _rang(self, s, a, q):
        ch = s[0]
        if ch not in (1, 2):
            self.push_error(-114, "Header suffix out of range")
            return None
        if q:
            return f"{self.range_v[ch - 1]:+.6E}"
        v = self.number(a, 0.1, 10.0)
        if v is not None:
            self.range_v[ch - 1] = v

    def _dig(self, s, a, q):
        duration = self.points / self.rate_hz
        self._pending = (self._now(), self._now() + duration)  # (start, end) in rig seconds
        self._data = None

    def opc(self) -> str:
        if self._pending is not None:
            or_wall(self.clock).sleep_until(self._pending[1])  # rig time: a governed world may stand still
            self._capture()
        return "1"

    def sensor_volts(self, t0: float, n: int, rate: float) -> np.ndarray:
        """(2, n) volts at the digitizer's inputs: each sensor's g through its true
        sensitivity (and ``gain``: a loose sensor; a conditioner's gain), ``dead`` and
        ``delay_s`` faults, plus seeded noise."""
        g = np.asarray(self.source(t0, n, rate), dtype=np.float64)
        volts = np.empty((2, n))
        for ch in range(2):
            sig = g[ch]
            if self.delay_s[ch]:
                sig = np.asarray(self.source(t0 - self.delay_s[ch], n, rate), dtype=np.float64)[ch]
            v = 0.0 if self.dead[ch] else sig * self.gain[ch] * self.sensitivity[ch] / 1000.0 * self.conditioner_gain
            volts[ch] = v + self.rng.normal(0.0, self.noise_v, n)
        return volts

    def _capture(self) -> None:
        assert self._pending is not None, "a capture without an acquisition"
        t0, _ = self._pending
        self._pending = None
        volts = self.sensor_volts(t0, self.points, self.rate_hz)
        codes = np.empty((2, self.points), dtype=">i2")
        for ch in range(2):
            rng_v = self.range_v[ch]
            codes[ch] = np.round(np.clip(volts[ch], -rng_v, rng_v) / (rng_v / 32767.0)).astype(np.int64)
        self._data = codes
        self._t0 = t0
        self.acquisitions += 1

    def _wsour(self, s, a, q):
        if q:
            return f"CHAN{self.wave_source}"
        arg = a.strip().upper()
        if arg in ("CHAN1", "CHANNEL1"):
            self.wave_source = 1
        elif arg in ("CHAN2", "CHANNEL2"):
            self.wave_source = 2
        else:
            self.push_error(-224, "Illegal parameter value")

    def _wform(self, s, a, q):
        if q:
            return "WORD"
        if a.strip().upper() != "WORD":
            self.push_error(-221, "Settings conflict; only WORD emulated")

    def _ready(self) -> bool:
        if self._pending is not None:
            self.opc()
        if self._data is None:
            self.push_error(-230, "Data corrupt or stale")
            return False
        return True

    def _wpre(self, s, a, q):
        if not self._ready():
            return None
        ch = self.wave_source - 1
        yinc = self.range_v[ch] / 32767.0
        return f"+1,+0,+{self.points},+1,{1.0 / self.rate_hz:+.9E},{self._t0:+.9E},+0,{yinc:+.9E},+0.0E+00,+0"

    def _wdata(self, s, a, q):
        if not self._ready():
            return None
        assert self._data is not None  # _ready says so
        payload = self._data[self.wave_source - 1].tobytes()
        length = str(len(payload)).encode()
        return b"#" + str(len(length)).encode() + length + payload
