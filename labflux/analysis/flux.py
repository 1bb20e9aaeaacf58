"""Flux from m(t): the slope of one repeat, and the statistics of a point's repeats."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labflux.errors import UserError


@dataclass(frozen=True)
class SlopeFit:
    """Least-squares line m = m̄ + Φ (t − t̄) over the samples after the transient."""

    flux_kg_s: float
    stderr_kg_s: float
    intercept_kg: float  #: fitted mass at t = 0
    n_samples: int
    t_start_s: float
    t_end_s: float


def fit_slope(t_s, mass_kg, transient_s: float = 0.0) -> SlopeFit:
    """Slope of m(t) and its standard error, skipping the first ``transient_s`` seconds.

    Time and mass are centred before the sums, so a kilogram offset read at 0.01 g loses no
    digits. The standard error assumes independent reading noise; repeat-to-repeat scatter
    is the error bar the paper reports (``point_statistics``).
    """
    t = np.asarray(t_s, dtype=np.float64)
    m = np.asarray(mass_kg, dtype=np.float64)
    if t.shape != m.shape:
        raise UserError(f"m(t): {t.size} times but {m.size} masses")
    keep = np.isfinite(t) & np.isfinite(m)
    if t.size:
        keep &= t >= t[0] + transient_s
    t, m = t[keep], m[keep]
    if t.size < 3:
        raise UserError(
            f"m(t): {t.size} samples after the {transient_s:g} s transient; a slope needs at least 3"
        )
    t_mean = t.mean()
    m_mean = m.mean()
    dt = t - t_mean
    dm = m - m_mean
    sxx = float(dt @ dt)
    if sxx <= 0.0:
        raise UserError("m(t): all samples at one time; no slope")
    slope = float(dt @ dm) / sxx
    resid = dm - slope * dt
    dof = t.size - 2
    var = float(resid @ resid) / dof if dof > 0 else math.inf
    return SlopeFit(
        flux_kg_s=slope,
        stderr_kg_s=math.sqrt(var / sxx),
        intercept_kg=m_mean - slope * t_mean,
        n_samples=int(t.size),
        t_start_s=float(t[0]),
        t_end_s=float(t[-1]),
    )


@dataclass(frozen=True)
class PointStatistics:
    """A point's flux over its repeats: mean, standard deviation (the paper's error bar), SEM."""

    flux_kg_s: float
    flux_std_kg_s: float
    flux_sem_kg_s: float
    n_repeats: int


def point_statistics(repeat_fluxes_kg_s) -> PointStatistics:
    """Mean, sample standard deviation (ddof = 1) and standard error of the mean."""
    x = np.asarray(repeat_fluxes_kg_s, dtype=np.float64)
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return PointStatistics(math.nan, math.nan, math.nan, 0)
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if n > 1 else math.nan
    return PointStatistics(mean, std, std / math.sqrt(n) if n > 1 else math.nan, n)


def cramer_rao_flux_stderr_kg_s(noise_kg: float, rate_hz: float, duration_s: float, repeats: int = 1) -> float:
    """Cramér–Rao bound on the slope of a line sampled at ``rate_hz`` for ``duration_s``,
    with white noise σ, averaged over ``repeats``: √(12 σ² / (r T³))/√repeats."""
    return math.sqrt(12.0 * noise_kg**2 / (rate_hz * duration_s**3)) / math.sqrt(repeats)
