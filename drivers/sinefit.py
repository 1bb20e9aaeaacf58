"""Amplitude and phase at a known frequency: the three-parameter least-squares sine fit
(IEEE 1057/1241) over whole cycles, with the 2f and 3f harmonics fitted alongside.

Over whole cycles the fit equals a digital lock-in. Complex amplitudes follow
y(t) = Re(c e^{iωt}) (peak amplitude |c|, phase arg c), t from the first sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HarmonicFit:
    fundamental: complex  #: complex peak amplitude at f
    second: complex  #: at 2f
    third: complex  #: at 3f
    offset: float
    peak: float  #: largest |y − offset| in the window (true peak, diagnostic)
    rms: float  #: RMS of y − offset (diagnostic)
    residual_rms: float  #: what the fit does not explain (noise)
    cycles: int
    samples: int

    @property
    def amplitude(self) -> float:
        return abs(self.fundamental)

    @property
    def phase_deg(self) -> float:
        return math.degrees(math.atan2(self.fundamental.imag, self.fundamental.real))

    @property
    def distortion(self) -> float:
        """√(|c2|² + |c3|²)/|c1| (0 for a pure sine; inf when there is no fundamental)."""
        a1 = abs(self.fundamental)
        h = math.hypot(abs(self.second), abs(self.third))
        return h / a1 if a1 > 0 else (math.inf if h > 0 else 0.0)


def whole_cycles(n_samples: int, sample_rate_hz: float, frequency_hz: float) -> tuple[int, int]:
    """(cycles, samples) of the longest whole-cycle window within ``n_samples``."""
    per_cycle = sample_rate_hz / frequency_hz
    cycles = int(math.floor(n_samples / per_cycle + 1e-9))
    return cycles, int(round(cycles * per_cycle))


def fit_harmonics(y, sample_rate_hz: float, frequency_hz: float, min_cycles: int = 1) -> HarmonicFit:
    """Fit offset + f, 2f, 3f to the whole cycles of ``y`` sampled at ``sample_rate_hz``."""
    y = np.asarray(y, dtype=np.float64)
    if frequency_hz <= 0 or sample_rate_hz <= 0:
        raise ValueError("frequency and sample rate must be > 0")
    if sample_rate_hz < 6.5 * frequency_hz:
        raise ValueError(f"{sample_rate_hz:g} S/s is too slow to fit 3f of {frequency_hz:g} Hz")
    cycles, n = whole_cycles(y.size, sample_rate_hz, frequency_hz)
    if cycles < min_cycles or n < 8:
        raise ValueError(f"{y.size} samples hold {cycles} whole cycles of {frequency_hz:g} Hz; need {min_cycles}")
    y = y[:n]
    t = np.arange(n) / sample_rate_hz
    w = 2.0 * np.pi * frequency_hz * t
    cols = [np.ones(n)]
    for h in (1, 2, 3):
        cols += [np.cos(h * w), np.sin(h * w)]
    X = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    resid = y - X @ coef
    c = [complex(coef[1 + 2 * k], -coef[2 + 2 * k]) for k in range(3)]
    centred = y - coef[0]
    return HarmonicFit(
        fundamental=c[0],
        second=c[1],
        third=c[2],
        offset=float(coef[0]),
        peak=float(np.max(np.abs(centred))),
        rms=float(np.sqrt(np.mean(centred**2))),
        residual_rms=float(np.sqrt(np.mean(resid**2))),
        cycles=cycles,
        samples=n,
    )
