"""A point's flux over its repeats: mean, spread, and whether the repeats scatter more than
their own errors allow (``point_statistics``). The slope of one repeat's m(t) is ``flux``'s.

Light on purpose (numpy; scipy.special only when the χ² test runs): a run's summary and the
planner's adaptive design use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labflux import physics


@dataclass(frozen=True)
class PointStatistics:
    """A point's flux over its repeats: mean, standard deviation (the paper's error bar), SEM;
    with the repeats' own errors, also their inverse-variance weighted mean and the test of
    whether they scatter more than those errors allow (the repeat-to-repeat excess)."""

    flux_kg_s: float
    flux_std_kg_s: float
    flux_sem_kg_s: float
    n_repeats: int
    flux_weighted_kg_s: float = math.nan
    flux_weighted_stderr_kg_s: float = math.nan  #: from the repeats' stated errors alone
    repeat_chi2_dof: float = math.nan  #: Σ((Φ_i − Φ_w)/σ_i)² / (n − 1): 1 when the errors explain the scatter
    repeat_excess_p: float = math.nan  #: P(χ²_{n−1} ≥ observed): small when the repeats scatter in excess
    repeat_excess_fraction: float = math.nan  #: excess scatter, relative to Φ_w (moments; 0 when none)


def point_statistics(repeat_fluxes_kg_s, repeat_stderrs_kg_s=None, referred=None) -> PointStatistics:
    """Mean, sample standard deviation (ddof = 1) and standard error of the mean (of the
    fluxes as measured); with the repeats' stated errors, the weighted mean, χ²/dof, its
    p-value and the excess scatter, of the fluxes (and errors) times ``referred`` when given
    (each repeat's factor to a common bed depth)."""
    from scipy.special import chdtrc  # the χ² survival function; scipy.stats costs a second to import

    x = np.asarray(repeat_fluxes_kg_s, dtype=np.float64)
    err = np.full(x.shape, np.nan) if repeat_stderrs_kg_s is None else np.asarray(repeat_stderrs_kg_s, dtype=np.float64)
    k = np.ones(x.shape) if referred is None else np.asarray(referred, dtype=np.float64)
    ok = np.isfinite(x)
    x, err, k = x[ok], err[ok], k[ok]
    n = int(x.size)
    if n == 0:
        return PointStatistics(math.nan, math.nan, math.nan, 0)
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if n > 1 else math.nan
    sem = std / math.sqrt(n) if n > 1 else math.nan
    if not np.all(np.isfinite(err) & (err > 0) & np.isfinite(k)):
        return PointStatistics(mean, std, sem, n)
    x, err = x * k, err * k
    w = 1.0 / err**2
    wmean = float(np.sum(w * x) / np.sum(w))
    wstderr = float(1.0 / math.sqrt(np.sum(w)))
    if n < 2:
        return PointStatistics(mean, std, sem, n, wmean, wstderr)
    chi2 = float(np.sum(w * (x - wmean) ** 2))
    excess_var = max(0.0, float(np.var(x, ddof=1)) - float(np.mean(err**2)))
    return PointStatistics(
        mean,
        std,
        sem,
        n,
        wmean,
        wstderr,
        repeat_chi2_dof=chi2 / (n - 1),
        repeat_excess_p=float(chdtrc(n - 1, chi2)),  # P(χ²_{n−1} ≥ observed)
        repeat_excess_fraction=math.sqrt(excess_var) / abs(wmean) if wmean else math.nan,
    )


def depth_referral(bed_layers) -> np.ndarray:
    """Each repeat's factor to the point's mean bed depth (the bed-mass law,
    ``physics.bed_mass_factor``): Φ times it is Φ at the mean depth. All ones unless every
    repeat's depth is known (a finite number of layers)."""
    layers = np.asarray(bed_layers, dtype=np.float64)
    if not layers.size or not np.all(np.isfinite(layers)):
        return np.ones(layers.shape)
    mean_factor = physics.bed_mass_factor(float(layers.mean()))
    return np.array([mean_factor / physics.bed_mass_factor(x) for x in layers])
