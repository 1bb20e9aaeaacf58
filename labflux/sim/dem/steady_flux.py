"""Steady flux from counted outflow: transient detected by MSER, error by batch means.

The count of grains that crossed the sink is binned (bins a whole number of drive periods
when vibrated). The start of the steady state is the truncation that minimises the marginal
standard error of the remaining rates (MSER-5: on means of 5 bins, White 1997), searched over the first half.
Φ is the mean rate over the steady bins; its error is the larger of the Poisson error √N/T
and the batch-means error (8 or more batches), as in the LIGGGHTS reference's analysis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FluxEstimate:
    rate_per_s: float  # grains per second
    stderr_per_s: float
    transient_s: float  # flow time discarded at the start
    counted: int  # grains in the steady window
    window_s: float  # length of the steady window
    poisson_per_s: float
    batch_per_s: float

    @property
    def relative_error(self) -> float:
        return self.stderr_per_s / self.rate_per_s if self.rate_per_s > 0 else math.inf


def bin_counts(times_s: np.ndarray, counts: np.ndarray, t0: float, t1: float, width: float) -> np.ndarray:
    nb = int(math.floor((t1 - t0) / width + 1e-9))
    if nb <= 0:
        return np.zeros(0)
    edges = t0 + width * np.arange(nb + 1)
    h, _ = np.histogram(times_s, bins=edges, weights=counts)
    return h


def mser_truncation(x: np.ndarray) -> int:
    """Index of the first steady bin (MSER over the first half of the series)."""
    n = len(x)
    if n < 4:
        return 0
    best, arg = math.inf, 0
    for d in range(0, n // 2 + 1):
        y = x[d:]
        m = len(y)
        val = np.var(y) / (m * m) if m > 1 else math.inf
        if val < best:
            best, arg = val, d
    return arg


def steady_flux(times_s, counts, t_start: float, t_end: float, bin_s: float, min_batches: int = 8) -> FluxEstimate:
    """Steady outflow rate over (t_start, t_end] from events (time, grains)."""
    times_s = np.asarray(times_s, float)
    counts = np.asarray(counts, float)
    bins = bin_counts(times_s, counts, t_start, t_end, bin_s)
    if bins.size == 0 or bins.sum() == 0:
        return FluxEstimate(0.0, math.inf, 0.0, 0, 0.0, math.inf, math.inf)
    # MSER-5: truncate on means of 5 bins (less noisy), in whole groups
    g = len(bins) // 5
    d = 5 * mser_truncation(bins[: 5 * g].reshape(g, 5).mean(axis=1)) if g >= 4 else 0
    steady = bins[d:]
    T = len(steady) * bin_s
    N = float(steady.sum())
    rate = N / T
    e_p = math.sqrt(max(N, 1.0)) / T
    nbatch = max(min_batches, 1)
    if len(steady) >= nbatch:
        groups = np.array_split(steady, nbatch)
        br = np.array([g.sum() / (len(g) * bin_s) for g in groups])
        e_b = float(np.std(br, ddof=1) / math.sqrt(nbatch))
    else:
        e_b = math.inf
    return FluxEstimate(rate, max(e_p, e_b), d * bin_s, int(N), T, e_p, e_b)


#: A hole is clogged when no grain has left for this long at least ...
CLOG_QUIET_S = 0.3
#: ... and for this many mean intervals between the outflow events so far.
CLOG_QUIET_INTERVALS = 30.0


def clogged_since(
    times_s, t_now_s: float, quiet_s: float = CLOG_QUIET_S, quiet_intervals: float = CLOG_QUIET_INTERVALS
) -> float | None:
    """The time of the last outflow if the hole has been quiet since for longer than
    max(quiet_s, quiet_intervals × the mean interval between outflow events): an arch. None
    while grains still flow. A hole no grain ever left counts as clogged from t = 0 once
    ``quiet_s`` has passed."""
    times_s = np.asarray(times_s, float)
    if times_s.size == 0:
        return 0.0 if t_now_s > quiet_s else None
    last = float(times_s[-1])
    mean_interval = last / times_s.size
    if t_now_s - last > max(quiet_s, quiet_intervals * mean_interval):
        return last
    return None
