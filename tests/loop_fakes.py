"""A deterministic drive and pair of sensors for the Γ loop's safety tests: Γ = gain(V) · V while
the output is on, read by sensors a and b with their own factors, each measurement taking
``WINDOW_S`` of rig time; the true Γ is logged with its rig time at every change.

Not a test module (pytest collects ``test_*.py`` only).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

from labflux.control import GammaLoop, LoopSettings
from labflux.hal import SettleCriteria
from labflux.rigspec import Envelope
from labflux.sim.clock import VirtualClock

WINDOW_S = 0.1
FAST = SettleCriteria(tolerance_db=0.1, hold_s=0.0, timeout_s=10.0)


class Output:
    """A generator: every command in ``log``; ``true_gamma`` the plant's Γ after each one."""

    min_vpp, max_vpp = 0.01, 10.0

    def __init__(self, clock, plant):
        self.clock, self.plant = clock, plant
        self.on, self.vpp, self.log = False, 0.0, []
        self.ignores_off = False  #: a generator whose output stays on when told off
        self.true_gamma: list[tuple[float, float]] = []  #: (rig t_s, Γ of the vessel)

    @property
    def output_on(self):
        return self.on

    def _changed(self):
        self.true_gamma.append((self.clock.now(), self.plant.gamma(self)))

    def prepare(self, frequency_hz, range_vpp):
        self.log.append(("prepare", frequency_hz))
        self.on, self.vpp = False, self.min_vpp
        self._changed()

    def set_frequency(self, frequency_hz):
        self.log.append(("frequency", frequency_hz))

    def set_vpp(self, vpp):
        self.log.append(("vpp", vpp))
        self.vpp = vpp
        self._changed()

    def output(self, on):
        self.log.append(("output", bool(on)))
        if on or not self.ignores_off:
            self.on = bool(on)
        self._changed()

    def output_off_now(self):
        self.log.append(("off now",))
        self.on = False
        self._changed()


class Plant:
    """Γ = gain(V) · V; ``factor`` scales it (a plant that warms up or stiffens)."""

    def __init__(self, gain=lambda v: 0.5):
        self.gain, self.factor = gain, 1.0

    def gamma(self, out: Output) -> float:
        return self.factor * self.gain(out.vpp) * out.vpp if out.on else 0.0


@dataclass
class Measured:
    t_s: float
    frequency_hz: float
    complex_a: complex
    complex_b: complex
    diagnostics: object = None


class Sensors:
    def __init__(self, out: Output, clock):
        self.out, self.clock = out, clock
        self.frequency_hz = None
        self.factor = [1.0, 1.0]  #: each sensor's reading over the truth (0: an open sensor)
        self.fail: Exception | None = None  #: raised by the next measurement

    def measure(self, frequency_hz):
        if self.fail is not None:
            raise self.fail
        self.clock.sleep(WINDOW_S)
        g = self.out.plant.gamma(self.out)
        a, b = (g * k * cmath.exp(1j * math.radians(10.0)) for k in self.factor)
        return Measured(self.clock.now(), frequency_hz, a, b)

    def window_s(self, frequency_hz):
        return WINDOW_S


def make_loop(gain=lambda v: 0.5, nominal_gain=0.5, envelope: Envelope | None = None, **settings):
    """(loop, output, sensors, plant, clock) over the fakes, on the default envelope unless given."""
    clock = VirtualClock()
    plant = Plant(gain)
    out = Output(clock, plant)
    sensors = Sensors(out, clock)
    loop = GammaLoop(out, sensors, clock, envelope or Envelope(), nominal_gain, LoopSettings(**settings))
    return loop, out, sensors, plant, clock
