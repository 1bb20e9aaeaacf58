"""The shaker plant: generator voltage → amplifier → electrodynamic shaker → the vessel's Γ.

One model, used by the simulated shaker (through ``SimDriveOutput``/``SimVibrationSensors``,
which the closed loop of ``labflux.control`` drives) and by the instrument emulators (the
generator emulator sets the drive, the digitizer emulator samples the acceleration).

Gain (an extension of the paper's apparatus, parameters in ``PlantConfig``): a voltage-driven
shaker on its suspension is a second-order high-pass in acceleration, Γ/V = G0 · x² /
√((1 − x²)² + (x/Q)²) with x = f/f0, times a coil low-pass 1/√(1 + (f/fc)²), with a mild
compression at high drive 1/√(1 + (V/Vc)²) (the loop must correct it). Γ follows a change of
drive with a first-order lag ``time_constant_s`` (written into the SimWorld's ``Drive``).
"""

from __future__ import annotations

import cmath
import math
from typing import NamedTuple

import numpy as np

from labflux.sim.config import PlantConfig
from labflux.sim.world import Drive, SimWorld


class ShakerPlant:
    """Γ of the vessel for the generator's drive, written into the SimWorld."""

    def __init__(self, world: SimWorld, config: PlantConfig | None = None):
        self.world = world
        self.config = config or world.config.sim_shaker.plant
        cfg = world.config.sim_shaker
        self.gain_a = 1.0 - 0.5 * cfg.sensor_mismatch_fraction
        self.gain_b = 1.0 + 0.5 * cfg.sensor_mismatch_fraction
        self.noise_fraction = cfg.sensor_noise_fraction
        self.vpp = 0.0
        self.frequency_hz = 0.0
        self.on = False
        #: every Drive written to the world, in order (Γ's whole history, for diagnosis)
        self.history: list[Drive] = []
        #: (config, f, Vpp, response): the last asked (a drive set, then each reading, asks it)
        self._response: tuple = (None, 0.0, 0.0, 0j)
        #: (config, f, high-pass, coil low-pass): the response's factors of f alone, for the last f
        self._filters: tuple = (None, 0.0, 0j, 0j)

    def gamma_history(self, t_s) -> np.ndarray:
        """True Γ at each time from the recorded drives (the SimWorld keeps only the latest)."""
        t = np.asarray(t_s, dtype=np.float64)
        out = np.zeros(t.shape)
        for i, d in enumerate(self.history):
            end = self.history[i + 1].t0_s if i + 1 < len(self.history) else np.inf
            sel = (t >= d.t0_s) & (t < end)
            out[sel] = [d.gamma_at(float(x)) for x in t[sel]]
        return out

    def response(self, frequency_hz: float, vpp: float) -> complex:
        """Steady-state complex Γ (peak acceleration over g, with phase) for a drive."""
        c = self.config
        if frequency_hz <= 0 or vpp <= 0:
            return 0j
        last_c, last_f, last_v, last = self._response
        if last_c is c and last_f == frequency_hz and last_v == vpp:
            return last
        filter_c, filter_f, hp, lp = self._filters
        if filter_c is not c or filter_f != frequency_hz:  # the loop steps the drive at one f
            x = frequency_hz / c.resonance_hz
            hp = complex(-x * x, 0) / complex(1 - x * x, x / c.quality)  # acceleration of a driven oscillator
            lp = 1.0 / complex(1.0, frequency_hz / c.coil_cutoff_hz)
            self._filters = (c, frequency_hz, hp, lp)
        comp = 1.0 / math.sqrt(1.0 + (vpp / c.compression_vpp) ** 2)
        out = c.gain_gamma_per_vpp * vpp * comp * hp * lp
        self._response = (c, frequency_hz, vpp, out)
        return out

    def nominal_gain(self, frequency_hz: float) -> float:
        """|Γ|/V at small drive: what a rig file would state as the shaker's gain."""
        return abs(self.response(frequency_hz, 1e-3)) / 1e-3

    def set_drive(self, frequency_hz: float, vpp: float, on: bool) -> None:
        """The generator changed: Γ starts moving towards its new steady state."""
        w = self.world
        t = w.clock.now()
        if on != self.on:
            # Let the grains flow up to the switch: the world evaluates the flux once per
            # interval, at its start. Amplitude steps of the loop are not worth an interval each.
            w.advance_to(t)
        same_f = frequency_hz == self.frequency_hz
        now_gamma = w.gamma_at(t) if same_f else 0.0
        self.frequency_hz, self.vpp, self.on = frequency_hz, vpp, on
        if on:
            target = abs(self.response(frequency_hz, vpp))
            w.drive = Drive(frequency_hz, now_gamma, target, t, self.config.time_constant_s)
        else:
            # Output off: the loop only switches off from the bottom of its ramp (about 1 % of
            # the set-point); that residue is taken to stop at once.
            w.drive = Drive(0.0, 0.0, 0.0, t, self.config.time_constant_s)
        self.history.append(w.drive)
        w.output_on = on

    def phase_rad(self) -> float:
        return cmath.phase(self.response(self.frequency_hz, max(self.vpp, 1e-3))) if self.frequency_hz > 0 else 0.0

    def mean_gamma(self, t0: float, t1: float) -> float:
        """Mean Γ over [t0, t1] of the world's present drive (exact for its exponential)."""
        d = self.world.drive
        if t1 <= t0:
            return d.gamma_at(t0)
        if d.tau_s <= 0 or t1 <= d.t0_s:
            return d.gamma_at(t1)
        a = max(t0, d.t0_s)
        before = (a - t0) * d.gamma_from  # part of the window before the change
        span = t1 - a
        decay = d.tau_s * (math.exp(-(a - d.t0_s) / d.tau_s) - math.exp(-(t1 - d.t0_s) / d.tau_s))
        after = d.gamma_to * span + (d.gamma_from - d.gamma_to) * decay
        return (before + after) / (t1 - t0)

    def acceleration_g(self, t0: float, n: int, rate_hz: float) -> np.ndarray:
        """(2, n) acceleration at sensors a and b from world time ``t0`` (emulated digitizer)."""
        w = self.world
        t = t0 + np.arange(n) / rate_hz
        f = w.drive.frequency_hz
        if f <= 0:
            return np.zeros((2, n))
        d = w.drive
        if d.tau_s > 0:
            env = np.where(
                t <= d.t0_s,
                d.gamma_from,
                d.gamma_to + (d.gamma_from - d.gamma_to) * np.exp(-np.maximum(t - d.t0_s, 0) / d.tau_s),
            )
        else:
            env = np.full(n, d.gamma_to)
        ph = self.phase_rad()
        wt = 2 * np.pi * f * t + ph
        h2 = self.config.harmonic_2f
        base = env * (np.cos(wt) + h2 * np.cos(2 * wt))
        phb = math.radians(self.config.sensor_phase_deg_b)
        base_b = env * (np.cos(wt + phb) + h2 * np.cos(2 * (wt + phb)))
        return np.vstack([self.gain_a * base, self.gain_b * base_b])


class SimDriveOutput:
    """The ``DriveOutput`` of the control loop on the simulated rig: a generator into the plant."""

    def __init__(self, plant: ShakerPlant, min_vpp: float = 0.01, max_vpp: float = 10.0):
        self.plant = plant
        self.min_vpp = min_vpp
        self.max_vpp = max_vpp
        self._f = 0.0
        self._v = min_vpp
        self._on = False

    @property
    def output_on(self) -> bool:
        return self._on

    def _apply(self) -> None:
        self.plant.set_drive(self._f, self._v, self._on)

    def prepare(self, frequency_hz: float, range_vpp: float) -> None:
        self._on = False
        self._f = frequency_hz
        self._v = self.min_vpp
        self._apply()

    def set_frequency(self, frequency_hz: float) -> None:
        self._f = frequency_hz
        self._apply()

    def set_vpp(self, vpp: float) -> None:
        if not self.min_vpp <= vpp <= self.max_vpp * (1 + 1e-12):
            raise ValueError(f"amplitude {vpp:g} Vpp outside {self.min_vpp:g}-{self.max_vpp:g}")
        self._v = vpp
        self._apply()

    def output(self, on: bool) -> None:
        self._on = on
        self._apply()

    def output_off_now(self) -> None:
        self.output(False)


class SimFundamentals(NamedTuple):
    """One measurement's fundamentals (read-only fields, as ``Fundamentals`` asks; a named
    tuple: the loop makes one every update, and a frozen dataclass costs three times as much)."""

    t_s: float
    frequency_hz: float
    complex_a: complex
    complex_b: complex


class SimVibrationSensors:
    """Both rim sensors as the loop sees them: the fundamental over whole cycles.

    A measurement takes its window of virtual time (``cycles`` whole cycles and at least
    ``min_window_s``, as the digitizer does) and returns the window's mean Γ with the
    sensors' gains, the plant's phase and seeded noise. ``dead[i]``, ``extra_gain[i]`` and
    ``extra_phase_deg[i]`` (i = 0 for sensor a, 1 for b) inject faults.
    """

    def __init__(self, plant: ShakerPlant, cycles: int = 2, min_window_s: float = 0.02):
        self.plant = plant
        self.cycles = cycles
        self.min_window_s = min_window_s
        self.frequency_hz: float | None = None
        self.dead = [False, False]
        self.extra_gain = [1.0, 1.0]
        self.extra_phase_deg = [0.0, 0.0]
        #: ((cycles, min_window_s, f), window): the last ``window_s`` asked
        self._window: tuple = (None, math.nan)

    def window_s(self, frequency_hz: float) -> float:
        key = (self.cycles, self.min_window_s, frequency_hz)
        if self._window[0] != key:  # the loop measures at one f for many updates
            cycles = max(self.cycles, math.ceil(self.min_window_s * frequency_hz))
            self._window = (key, cycles / frequency_hz)
        return self._window[1]

    def measure(self, frequency_hz: float) -> SimFundamentals:
        p, w = self.plant, self.plant.world
        clock = w.clock
        t0 = clock.now()
        clock.sleep(self.window_s(frequency_hz))
        t1 = clock.now()
        gamma = p.mean_gamma(t0, t1) if w.drive.frequency_hz == frequency_hz else 0.0
        ph = p.phase_rad()
        na, nb = w.rng.standard_normal(2).tolist()  # the same draws, as floats (cheaper arithmetic)
        a = self._fundamental(0, gamma, p.gain_a, na, ph, 0.0)
        b = self._fundamental(1, gamma, p.gain_b, nb, ph, p.config.sensor_phase_deg_b)
        return SimFundamentals(t1, frequency_hz, a, b)

    def _fundamental(self, i: int, gamma: float, gain: float, n: float, ph: float, extra_deg: float) -> complex:
        """Sensor ``i``'s complex fundamental for the window's mean Γ, its noise draw ``n``."""
        noise = self.plant.noise_fraction
        if self.dead[i]:
            return complex(noise * 0.01 * n, 0.0)
        mag = gamma * gain * self.extra_gain[i] * (1.0 + noise * n)
        return cmath.rect(max(mag, 0.0), ph + math.radians(extra_deg + self.extra_phase_deg[i]))
