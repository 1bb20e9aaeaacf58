"""Flux from m(t): the slope of one repeat (``fit_flux``: random walk + reading noise, the
runner's; ``fit_slope``: ordinary least squares). A point's statistics over its repeats are
``labflux.analysis.repeats``'s."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from labflux import physics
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
    is the error bar the paper reports (``labflux.analysis.repeats.point_statistics``).
    """
    t, m = _window(t_s, mass_kg, transient_s)
    if t.size < 3:
        raise UserError(f"m(t): {t.size} samples after the {transient_s:g} s transient; a slope needs at least 3")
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


def runner_line(t_s, mass_kg, transient_s: float, metadata: dict) -> SlopeFit:
    """One repeat's Φ and its error as the runner measured it, with the line through the
    window's mean to draw: a finished repeat's fit from its m(t) file's ``metadata`` (what the
    journal and the summary hold), else the runner's estimator (``fit_flux``) on the samples so
    far; the least-squares slope while the series is too short for it. Every display of a
    repeat's Φ (``labflux watch``, the web, the m(t) quality figure) draws this one."""
    line = fit_slope(t_s, mass_kg, transient_s)
    t, m = _window(t_s, mass_kg, transient_s)
    recorded = metadata.get("flux_kg_s")
    if isinstance(recorded, (int, float)) and math.isfinite(recorded):
        stderr = metadata.get("flux_stderr_kg_s")
        flux_kg_s = float(recorded)
        stderr_kg_s = float(stderr) if isinstance(stderr, (int, float)) else math.nan
    else:
        try:
            grain_kg = None
            if metadata.get("grain_diameter_m") and metadata.get("particle_density_kg_m3"):
                grain_kg = physics.grain_mass_kg(
                    float(metadata["grain_diameter_m"]), float(metadata["particle_density_kg_m3"])
                )
            fit = fit_flux(t_s, mass_kg, transient_s, grain_kg)
        except (UserError, ValueError):
            return line
        flux_kg_s, stderr_kg_s = fit.flux_kg_s, fit.stderr_kg_s
    intercept = float(np.mean(m) - flux_kg_s * np.mean(t))
    return SlopeFit(flux_kg_s, stderr_kg_s, intercept, line.n_samples, line.t_start_s, line.t_end_s)


# -- the honest per-repeat estimator ------------------------------------------------------------
#
# m(t_i) = m0 + Φ t_i + W(t_i) + e_i: W a random walk (grains land one by one, the stream's
# impact fluctuates: variance q Δt per interval), e white reading noise (variance s², the
# balance's noise and its readability steps). The increments d_i = m_i − m_{i−1} are then
# Φ Δ + u_i with Cov(u) = q Δ I + s² T, T = tridiag(−1, 2, −1). The discrete sine transform
# (DST-I) diagonalises T exactly, eigenvalues μ_k = 2 − 2 cos(π k / (n + 1)), so the exact
# Gaussian likelihood, the GLS slope and its variance are sums over k: O(n log n) per repeat.
# Differencing removes m0 exactly; both noise levels are fitted by restricted maximum
# likelihood (REML: the noise levels' likelihood with Φ integrated out).

#: Outlier threshold on increments, in robust standard deviations (MAD × 1.4826).
OUTLIER_SIGMAS = 6.0
#: Noise ratios s² / (q Δ) searched first (natural log, 1.5 decades apart), besides the two
#: pure cases; a record of n samples resolves ratios up to about n² (white noise's reach).
_LOG_RATIO_STEP = 1.5 * math.log(10.0)
_LOG_RATIO_GRID = np.arange(-4.5, 9.01, 1.5) * math.log(10.0)
_GOLDEN_STEPS = 12


@dataclass(frozen=True)
class FluxFit:
    """One repeat's flux from its increments, under random walk + white reading noise."""

    flux_kg_s: float
    stderr_kg_s: float  #: from the fitted noise model (GLS), not from the samples' scatter
    random_walk_kg2_s: float  #: q: variance the random walk adds per second [kg²/s]
    white_noise_kg: float  #: s: standard deviation of the reading noise [kg]
    n_samples: int
    n_outliers: int  #: increments replaced as outliers (spikes and steps on the pan)
    t_start_s: float
    t_end_s: float


def _window(t_s, mass_kg, transient_s: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=np.float64)
    m = np.asarray(mass_kg, dtype=np.float64)
    if t.shape != m.shape:
        raise UserError(f"m(t): {t.size} times but {m.size} masses")
    keep = np.isfinite(t) & np.isfinite(m)
    if t.size:
        keep &= t >= t[0] + transient_s
    return t[keep], m[keep]


def median(x) -> float:
    """``np.median`` of a 1-d array, the same value (the middle order statistic, or the mean of
    the two), without its general machinery: three a repeat, on the acquisition's path (and
    ``np.median`` imports ``numpy.ma`` to check for masked arrays)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.size
    if n == 0 or np.isnan(x).any():
        return math.nan
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    part = np.partition(x, (h - 1, h))
    return (float(part[h - 1]) + float(part[h])) / 2.0


def _sorted_median(s: np.ndarray) -> float:
    """The median of an array already sorted (without NaN): ``median``'s value."""
    h = s.size // 2
    return float(s[h]) if s.size % 2 else (float(s[h - 1]) + float(s[h])) / 2.0


def _robust_sigma(x: np.ndarray) -> tuple[float, float]:
    """Median and a robust standard deviation: the larger of 1.4826 MAD and the mean absolute
    deviation of the central 95 % (× √(π/2)), which stays finite when readings in whole counts
    make most increments equal (MAD = 0)."""
    med = median(x)
    dev = np.abs(x - med)
    ordered = np.sort(dev)  # the MAD is its middle: no second partition
    central = ordered[: max(1, int(0.95 * dev.size))]
    mad = _sorted_median(ordered) if not math.isnan(med) else math.nan
    return med, max(1.4826 * mad, math.sqrt(math.pi / 2) * float(central.mean()))


def _clean_increments(d: np.ndarray) -> tuple[np.ndarray, int]:
    """Replace outlying increments: a spike (a run of outliers whose sum is ordinary: the pan
    came back) by the run's mean, i.e. the samples inside it by the line between its ends; a
    step (a run whose sum is itself an outlier: something stayed on the pan) by the median."""
    med, sig = _robust_sigma(d)
    if not sig > 0:
        return d, 0
    bad = np.abs(d - med) > OUTLIER_SIGMAS * sig
    if not bad.any():
        return d, 0
    d = d.copy()
    idx = np.flatnonzero(bad)
    # runs of consecutive outliers, allowing a single ordinary increment inside a spike
    runs, start, prev = [], idx[0], idx[0]
    for i in idx[1:]:
        if i - prev > 2:
            runs.append((start, prev))
            start = i
        prev = i
    runs.append((start, prev))
    for a, b in runs:
        # the run with one increment either side: a spike's way back may sit under the threshold
        lo, hi = max(a - 1, 0), min(b + 2, d.size)
        n = hi - lo
        excess = float(d[lo:hi].sum()) - n * med
        if abs(excess) <= OUTLIER_SIGMAS * sig * math.sqrt(n):
            d[lo:hi] = d[lo:hi].sum() / n
        else:
            d[a : b + 1] = med
    return d, int(bad.sum())


def _is_5_smooth(n: int) -> bool:
    """n has no prime factor above 5: the lengths FFTs (numpy's pocketfft) do fastest."""
    for p in (2, 3, 5):
        while n % p == 0:
            n //= p
    return n == 1


@functools.lru_cache(maxsize=64)
def _fast_length(n: int) -> int:
    """The largest length ≤ n whose DST-I is fast (2(n+1) with prime factors 2, 3, 5 only)."""
    m = n
    while m > 1 and not _is_5_smooth(2 * (m + 1)):
        m -= 1
    return m


@functools.lru_cache(maxsize=64)
def _eigen_mu(n: int) -> np.ndarray:
    """Eigenvalues of tridiag(−1, 2, −1), in the DST-I order."""
    mu = 2.0 - 2.0 * np.cos(np.pi * np.arange(1, n + 1) / (n + 1))
    mu.setflags(write=False)
    return mu


def _dst(x: np.ndarray) -> np.ndarray:
    """The orthonormal DST-I along the last axis, as the real FFT of the odd extension
    [0, x, 0, −x reversed] (what pocketfft does inside scipy.fft.dst; numpy's own FFT spares
    every run the 0.1–0.3 s of importing scipy.fft). It is its own inverse."""
    n = x.shape[-1]
    odd = np.zeros(x.shape[:-1] + (2 * (n + 1),))
    odd[..., 1 : n + 1] = x
    odd[..., n + 2 :] = -x[..., ::-1]
    return np.fft.rfft(odd, axis=-1).imag[..., 1 : n + 1] * -math.sqrt(0.5 / (n + 1))


class _Reml:
    """The restricted log-likelihood of the increments' noise ratio ρ = s²/(qΔ), the slope
    and the scale profiled out: eigenvalues σ² (1 + ρ μ_k), or σ² μ_k for pure white noise."""

    def __init__(self, z: np.ndarray, c: np.ndarray, mu: np.ndarray):
        self.n = z.size
        self.mu = mu
        self.z, self.c = z, c
        self.moments = np.stack([c * c, c * z], axis=-1)  # n × 2

    def shapes(self, log_rho: np.ndarray) -> np.ndarray:
        """Eigenvalue shapes for each log ρ (+inf: pure white, −inf: pure random walk)."""
        rho = np.exp(np.clip(log_rho, -700, 700))
        g = 1.0 + rho[:, None] * self.mu
        white = np.isposinf(log_rho)
        if white.any():
            g[white] = self.mu
        return g

    def evaluate(self, log_rho) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        log_rho = np.atleast_1d(np.asarray(log_rho, dtype=np.float64))
        return self._at(self.shapes(log_rho))

    def loglik(self, log_rho: float) -> float:
        """``evaluate(log_rho)[0][0]`` for one finite log ρ, the same arithmetic on the same
        shapes without the general path's conversions and checks (the golden-section search
        asks a dozen a repeat)."""
        rho = np.exp(np.array([min(max(log_rho, -700.0), 700.0)]))  # np.clip's value, one element
        return float(self._at(1.0 + rho[:, None] * self.mu)[0][0])

    def _at(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The log-likelihood, slope, scale and information for each row of eigenvalue shapes."""
        inv = 1.0 / g
        cc, cz = (inv @ self.moments).T
        flux = cz / cc
        # the residuals themselves, not zz − cz²/cc: the low modes of white noise cancel digits
        scale = np.sum((self.z - flux[:, None] * self.c) ** 2 * inv, axis=1) / (self.n - 1)
        with np.errstate(divide="ignore"):  # a reading frozen on the pan: scale 0, log-likelihood +inf
            loglik = -0.5 * (self.n - 1) * np.log(scale) - 0.5 * np.log(g).sum(axis=1) - 0.5 * np.log(cc)
        return loglik, flux, scale, cc


def _maximise(reml: _Reml) -> float:
    """log ρ at the REML maximum: a coarse grid (both pure cases included), then golden-section
    search between the best grid point's neighbours."""
    grid = np.concatenate([[-np.inf], _LOG_RATIO_GRID, [np.inf]])
    loglik = reml.evaluate(grid)[0]
    best = int(np.argmax(loglik))
    if best in (0, grid.size - 1):
        return float(grid[best])
    lo = float(grid[best - 1]) if best > 1 else float(grid[best]) - _LOG_RATIO_STEP
    hi = float(grid[best + 1]) if best < grid.size - 2 else float(grid[best]) + _LOG_RATIO_STEP
    golden = 0.5 * (math.sqrt(5.0) - 1.0)
    x1, x2 = hi - golden * (hi - lo), lo + golden * (hi - lo)
    f1, f2 = reml.evaluate([x1, x2])[0]
    for _ in range(_GOLDEN_STEPS):
        if f1 > f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - golden * (hi - lo)
            f1 = reml.loglik(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + golden * (hi - lo)
            f2 = reml.loglik(x2)
    return 0.5 * (lo + hi)


def fit_flux(t_s, mass_kg, transient_s: float = 0.0, grain_kg: float | None = None) -> FluxFit:
    """The flux of one repeat and its true standard error (see the comment above).

    Skips the first ``transient_s`` seconds (and the few increments after them that make the
    sine transform's length fast); replaces outlying increments (a bump on the pan). The
    covariance takes the median reading interval (the slope's regressor keeps each actual
    one). Needs at least 8 samples after the transient. With ``grain_kg`` (the mass of one
    grain), the random walk is at least grain counting's, q ≥ Φ m_grain: the stated error is
    then never below √(Φ m_grain / T).
    """
    t, m = _window(t_s, mass_kg, transient_s)
    if t.size < 8:
        raise UserError(f"m(t): {t.size} samples after the {transient_s:g} s transient; the flux needs at least 8")
    dt = np.diff(t)
    if not (dt > 0).all():
        raise UserError("m(t): times do not increase")
    n = _fast_length(dt.size)
    skip = dt.size - n
    t, dt = t[skip:], dt[skip:]
    step_s = median(dt)
    # a lost line leaves an increment over two (or more) reading intervals: judged for outliers
    # per interval, so it is kept whole, not replaced by one interval's median (which dropped
    # the lost line's mass: Φ 0.2 % low at 1 % of lines lost, 0.9 % at 5 %)
    slots = np.maximum(np.rint(dt / step_s), 1.0)
    d, n_outliers = _clean_increments(np.diff(m[skip:]) / slots)
    d = d * slots
    z, c = _dst(np.stack([d, dt]))
    reml = _Reml(z, c, _eigen_mu(n))
    log_rho = _maximise(reml)
    _, flux, scale, info = (float(v[0]) for v in reml.evaluate(log_rho))
    if math.isinf(log_rho):
        q, s2 = (0.0, scale) if log_rho > 0 else (scale / step_s, 0.0)
    else:
        q, s2 = scale / step_s, scale * math.exp(log_rho)
    variance = scale / info
    walk_known = False
    if grain_kg is not None and grain_kg > 0 and q < flux * grain_kg:
        # grain counting's random walk is certain: fit again with it (and the reading noise found)
        q = flux * grain_kg
        walk_known = True
        eig = q * step_s + s2 * reml.mu
        cc, cz = (1.0 / eig) @ reml.moments
        flux, variance = cz / cc, 1.0 / cc
    dof = _variance_dof(q * step_s, s2, reml.mu, c, walk_known)
    return FluxFit(
        flux_kg_s=flux,
        stderr_kg_s=math.sqrt(variance) * _t_inflation(dof),
        random_walk_kg2_s=q,
        white_noise_kg=math.sqrt(s2),
        n_samples=int(t.size),
        n_outliers=n_outliers,
        t_start_s=float(t[0]),
        t_end_s=float(t[-1]),
    )


def _variance_dof(walk_kg2: float, white_kg2: float, mu: np.ndarray, c: np.ndarray, walk_known: bool) -> float:
    """Satterthwaite's degrees of freedom of the slope's variance V: 2 / Var(ln V), with
    Var(ln V) from the Fisher information of the two fitted noise levels (ln qΔ, ln s²); n − 1
    for one level (least squares' own n_samples − 2 for pure white noise).

    A random walk that only the lowest sine modes see is known to a few degrees of freedom,
    and so is the slope's variance; the interval must then be Student's, not the normal's.
    """
    eig = walk_kg2 + white_kg2 * mu
    if not np.all(eig > 0):
        return math.inf
    w = c * c / eig
    variance = 1.0 / float(w.sum())
    shares = [walk_kg2 / eig] if walk_kg2 > 0 and not walk_known else []
    if white_kg2 > 0:
        shares.append(white_kg2 * mu / eig)
    if not shares:
        return math.inf
    h = np.stack(shares)  # ∂ ln eig_k / ∂ ln(level), one row a fitted level
    grad = variance * (h @ w)  # ∂ ln V / ∂ ln(level)
    n = mu.size
    info = 0.5 * (n - 1) / n * (h @ h.T)  # REML: the slope takes one of the n increments' degrees of freedom
    try:
        var_log_v = float(grad @ np.linalg.solve(info, grad))
    except np.linalg.LinAlgError:
        return math.inf
    return 2.0 / var_log_v if var_log_v > 0 else math.inf


def _t_inflation(dof: float) -> float:
    """Student's 97.5 % point over the normal's for ``dof`` (1 for many): the stated error
    times this gives 95 % intervals of ±1.96 stated errors."""
    from scipy.special import stdtrit  # heavy (0.1 s): not for planning, which imports this module (protocols list)

    if not math.isfinite(dof) or dof > 1e6:
        return 1.0
    return float(stdtrit(max(dof, 1.0), 0.975)) / 1.959963984540054


def flux_stderr_bound_kg_s(random_walk_kg2_s: float, white_noise_kg: float, rate_hz: float, duration_s: float) -> float:
    """Cramér–Rao bound on Φ for the same noise model with known q and s, sampled at
    ``rate_hz`` for ``duration_s`` (m0 unknown): 1/√(xᵀ Σ⁻¹ x) on the increments."""
    n = int(round(rate_hz * duration_s))
    step_s = 1.0 / rate_hz
    mu = _eigen_mu(n)
    c = _dst(np.full(n, step_s))
    eig = random_walk_kg2_s * step_s + white_noise_kg**2 * mu
    return float(1.0 / math.sqrt(np.sum(c**2 / eig)))


def grain_count_stderr_kg_s(flux_kg_s: float, grain_kg: float, duration_s: float) -> float:
    """The grain-counting limit on one repeat's flux: √(Φ m_grain / T)."""
    return math.sqrt(max(flux_kg_s, 0.0) * grain_kg / duration_s)


def cramer_rao_flux_stderr_kg_s(noise_kg: float, rate_hz: float, duration_s: float, repeats: int = 1) -> float:
    """Cramér–Rao bound on the slope of a line sampled at ``rate_hz`` for ``duration_s``,
    with white noise σ, averaged over ``repeats``: √(12 σ² / (r T³))/√repeats."""
    return math.sqrt(12.0 * noise_kg**2 / (rate_hz * duration_s**3)) / math.sqrt(repeats)
