"""The per-repeat flux estimator (random walk + reading noise) and the bed depth in the data."""

import json

import numpy as np
import pandas as pd
import pytest

from labflux import physics
from labflux.analysis.fits.depth import correct_for_depth
from labflux.analysis.flux import fit_flux, fit_slope, flux_stderr_bound_kg_s, grain_count_stderr_kg_s
from labflux.analysis.repeats import point_statistics
from labflux.bench.estimator import FLUX_KG_S, synthetic_mt
from labflux.cli import main
from labflux.errors import UserError

GRAIN_KG = physics.grain_mass_kg(0.91e-3)


def _coverage(rng, q, white, outliers=False, trials=300):
    est, se = [], []
    for _ in range(trials):
        t, m = synthetic_mt(rng, q, white, outliers)
        fit = fit_flux(t, m, 2.0)
        est.append(fit.flux_kg_s)
        se.append(fit.stderr_kg_s)
    est, se = np.array(est), np.array(se)
    return np.mean(np.abs(est - FLUX_KG_S) < 1.96 * se), np.mean(est) / FLUX_KG_S - 1.0


@pytest.mark.parametrize(
    "q,white",
    [
        (FLUX_KG_S * GRAIN_KG, 0.0),
        (0.0, 5e-6),
        (FLUX_KG_S * GRAIN_KG, 5e-6),
        (FLUX_KG_S * GRAIN_KG / 100, 2e-5),
        (FLUX_KG_S * GRAIN_KG / 1000, 2e-5),
    ],
    ids=["walk", "white", "both", "weak walk", "walk seen by the lowest modes only"],
)
def test_intervals_cover_the_truth_and_bias_is_below_0p1_percent(q, white):
    cover, bias = _coverage(np.random.default_rng(7), q, white, trials=1000)
    assert 0.93 <= cover <= 0.975  # the 93–97 %; binomial(1000, 0.95) is ±0.7 % a σ
    assert abs(bias) < 1e-3


def test_random_walk_error_is_true_where_least_squares_claims_far_too_little():
    rng = np.random.default_rng(3)
    t, m = synthetic_mt(rng, FLUX_KG_S * GRAIN_KG, 5e-6, False)
    honest = fit_flux(t, m, 2.0)
    ols = fit_slope(t, m, 2.0)
    limit = grain_count_stderr_kg_s(FLUX_KG_S, GRAIN_KG, 118.0)
    assert 0.8 * limit < honest.stderr_kg_s < 1.25 * limit
    assert ols.stderr_kg_s < 0.2 * limit
    assert honest.random_walk_kg2_s == pytest.approx(FLUX_KG_S * GRAIN_KG, rel=0.3)


def test_a_spike_and_a_step_on_the_pan_are_replaced_not_fitted():
    rng = np.random.default_rng(11)
    misses = 0
    for _ in range(40):
        t, m = synthetic_mt(rng, FLUX_KG_S * GRAIN_KG, 5e-6, True)
        fit = fit_flux(t, m, 2.0)
        assert fit.n_outliers >= 2
        misses += abs(fit.flux_kg_s - FLUX_KG_S) > 3 * fit.stderr_kg_s
        assert abs(fit_slope(t, m, 2.0).flux_kg_s - FLUX_KG_S) > 0  # least squares has no defence
    assert misses <= 2


def test_grain_mass_floors_the_stated_error_at_the_grain_count_limit():
    rng = np.random.default_rng(5)
    for _ in range(20):
        t, m = synthetic_mt(rng, 0.5 * FLUX_KG_S * GRAIN_KG, 5e-6, False)  # less walk than grains allow
        fit = fit_flux(t, m, 2.0, grain_kg=GRAIN_KG)
        assert fit.stderr_kg_s >= grain_count_stderr_kg_s(fit.flux_kg_s, GRAIN_KG, fit.t_end_s - fit.t_start_s)


def test_cramer_rao_bound_of_white_noise_is_the_least_squares_formula():
    bound = flux_stderr_bound_kg_s(0.0, 5e-6, 10.0, 60.0)
    assert bound == pytest.approx(np.sqrt(12 * 25e-12 / (10.0 * 60.0**3)), rel=0.01)


def test_too_few_samples_or_times_out_of_order_are_user_errors():
    with pytest.raises(UserError, match="at least 8"):
        fit_flux(np.arange(5) * 0.1, np.arange(5) * 1e-3)
    with pytest.raises(UserError, match="do not increase"):
        fit_flux(np.r_[np.arange(10), 5.0] * 0.1, np.arange(11) * 1e-3)


def test_point_statistics_weighted_mean_and_repeat_excess():
    honest = point_statistics([1.0, 1.1, 0.9, 1.0], [0.1, 0.1, 0.1, 0.1])
    assert honest.flux_weighted_kg_s == pytest.approx(1.0)
    assert honest.flux_weighted_stderr_kg_s == pytest.approx(0.05)
    assert honest.repeat_chi2_dof == pytest.approx(0.02 / 0.01 / 3)
    assert honest.repeat_excess_p > 0.3 and honest.repeat_excess_fraction == 0.0
    excess = point_statistics([1.0, 1.5, 0.5, 1.0], [0.01] * 4)
    assert excess.repeat_excess_p < 1e-6 and excess.repeat_excess_fraction > 0.3
    assert np.isnan(point_statistics([1.0, 2.0]).flux_weighted_kg_s)  # no errors: no weighted mean


def test_depth_correction_refers_each_point_to_the_reference_depth():
    pts = pd.DataFrame(
        {"flux_kg_s": [5e-3, 5e-3, 5e-3], "flux_std_kg_s": [1e-5] * 3, "bed_layers_mean": [90.0, 50.0, np.nan]}
    )
    out = correct_for_depth(pts)
    assert out["bed_factor"].tolist() == pytest.approx([1 + 0.03 * np.log(90 / 50), 1.0, 1.0])
    # the corrected Φ has a name of its own; the measured one keeps the summary's name and value
    assert out["flux_depth_corrected_kg_s"].iloc[0] == pytest.approx(5e-3 / out["bed_factor"].iloc[0])
    assert out["flux_depth_corrected_std_kg_s"].iloc[0] == pytest.approx(1e-5 / out["bed_factor"].iloc[0])
    assert out["flux_kg_s"].tolist() == [5e-3] * 3 and out["flux_std_kg_s"].tolist() == [1e-5] * 3


@pytest.mark.timeout(120)
def test_a_sim_run_records_the_bed_depth_per_repeat_and_per_point(tmp_path, capsys):
    assert main(["run", "quickstart", "--out", str(tmp_path), "--acquisition-s", "20", "--repeats", "2"]) == 0
    run = next(tmp_path.iterdir())
    acq = [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()]
    acq = [e for e in acq if e.get("kind") == "acquire"]
    for e in acq:
        assert 20 <= e["bed_end_layers"] < e["bed_start_layers"] <= 90
        drained = e["bed_start_kg"] - e["bed_end_kg"]
        assert drained == pytest.approx(e["flux_kg_s"] * 20, rel=0.05)  # the world's own bed, exactly
        assert e["flux_stderr_kg_s"] > 0
    meta = pd.read_csv(run / "data" / "p000_r00.csv", comment="#")  # noqa: F841 - readable
    first = (run / "data" / "p000_r00.csv").read_text().splitlines()[0]
    assert "bed_start_layers" in first
    summary = pd.read_csv(run / "summary.csv")
    assert summary["bed_layers_mean"].between(20, 90).all()
    assert summary["repeat_chi2_dof"].notna().all()


# --- the estimator against the same likelihood written out here, with dense linear algebra ---
#
# Increments d = Φ Δ + u, Cov(u) = σ² G(ρ), G = I + ρ T (T = tridiag(−1, 2, −1); ρ = s²/(qΔ)),
# G = T for pure white noise (ρ → ∞) and G = I for a pure random walk (ρ → 0). REML with the
# slope and σ² profiled out: ℓ(ρ) = −½(n−1) ln σ̂² − ½ ln|G| − ½ ln cᵀG⁻¹c. Diagonalised here
# by numpy's dense eigensolver, not by the sine transform the estimator uses.

N_SAMPLES = 256  # 255 increments: 2 × 256 is a fast transform length, so none is skipped


def _record(seed, q_kg2_s, white_kg, rate_hz=10.0):
    rng = np.random.default_rng(seed)
    t = np.arange(1, N_SAMPLES + 1) / rate_hz
    walk = np.cumsum(np.sqrt(q_kg2_s / rate_hz) * rng.standard_normal(N_SAMPLES))
    return t, FLUX_KG_S * t + walk + white_kg * rng.standard_normal(N_SAMPLES)


class _DenseReml:
    def __init__(self, t, m):
        self.d, self.c = np.diff(m), np.diff(t)
        n = self.d.size
        T = 2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
        self.mu, V = np.linalg.eigh(T)
        self.zd, self.zc = V.T @ self.d, V.T @ self.c

    def at(self, log_rho):
        """(ℓ, flux, σ̂², cᵀG⁻¹c) at ln ρ (±inf: the pure cases)."""
        g = (
            self.mu
            if log_rho == np.inf
            else np.ones_like(self.mu)
            if log_rho == -np.inf
            else 1 + np.exp(log_rho) * self.mu
        )
        cc, cd = np.sum(self.zc**2 / g), np.sum(self.zc * self.zd / g)
        flux = cd / cc
        n = self.d.size
        scale = np.sum((self.zd - flux * self.zc) ** 2 / g) / (n - 1)
        return -0.5 * (n - 1) * np.log(scale) - 0.5 * np.sum(np.log(g)) - 0.5 * np.log(cc), flux, scale, cc

    def student_factor(self, log_rho, scale):
        """t₀.₉₇₅(ν)/z₀.₉₇₅ with ν Satterthwaite's: 2 / Var(ln V), V the slope's variance, from the
        REML information (n − 1)/(2n) Σ h hᵀ of the fitted levels' logs (h: ∂ ln eig / ∂ ln level)."""
        from scipy import stats

        n = self.d.size
        walk, white = (
            (0.0, scale)
            if log_rho == np.inf
            else (scale, 0.0)
            if log_rho == -np.inf
            else (scale, scale * np.exp(log_rho))
        )
        eig = walk + white * self.mu
        w = self.zc**2 / eig
        v = 1 / w.sum()
        h = np.array([row for row, level in ((walk / eig, walk), (white * self.mu / eig, white)) if level > 0])
        grad = v * (h @ w)
        var_log_v = grad @ np.linalg.inv((n - 1) / (2 * n) * h @ h.T) @ grad
        return stats.t.ppf(0.975, 2 / var_log_v) / stats.norm.ppf(0.975)

    def best_loglik(self):
        return max(self.at(x)[0] for x in [-np.inf, np.inf, *np.arange(-16.0, 26.0, 0.02)])


def _fit_log_rho(fit, step_s):
    if fit.random_walk_kg2_s == 0:
        return np.inf
    if fit.white_noise_kg == 0:
        return -np.inf
    return np.log(fit.white_noise_kg**2 / (fit.random_walk_kg2_s * step_s))


@pytest.mark.parametrize(
    "seed,q,white",
    [
        (1, FLUX_KG_S * GRAIN_KG, 5e-6),
        (2, FLUX_KG_S * GRAIN_KG / 20, 5e-6),
        (3, 0.0, 5e-6),
        (1, 0.0, 5e-6),
        (4, FLUX_KG_S * GRAIN_KG, 0.0),
        (5, FLUX_KG_S * GRAIN_KG, 0.0),
        (163, FLUX_KG_S * GRAIN_KG, 0.0),
    ],
)  # its best grid ratio is the least
def test_the_fit_is_the_restricted_likelihoods_maximum_and_its_numbers_are_that_likelihoods(seed, q, white):
    t, m = _record(seed, q, white)
    fit = fit_flux(t, m)
    assert (fit.n_samples, fit.n_outliers, fit.t_start_s, fit.t_end_s) == (N_SAMPLES, 0, t[0], t[-1])
    dense = _DenseReml(t, m)
    log_rho = _fit_log_rho(fit, 0.1)
    loglik, flux, scale, cc = dense.at(log_rho)
    assert loglik >= dense.best_loglik() - 1e-3  # the maximum, to within the search's resolution
    assert fit.flux_kg_s == pytest.approx(flux, rel=1e-9)
    assert fit.stderr_kg_s == pytest.approx(np.sqrt(scale / cc) * dense.student_factor(log_rho, scale), rel=1e-6)
    if log_rho == np.inf:
        assert fit.white_noise_kg == pytest.approx(np.sqrt(scale), rel=1e-6)
    else:
        assert fit.random_walk_kg2_s == pytest.approx(scale / 0.1, rel=1e-6)
        if log_rho > -np.inf:
            assert fit.white_noise_kg**2 == pytest.approx(scale * np.exp(log_rho), rel=1e-6)


def test_pure_white_noise_is_found_as_such_and_gives_least_squares_and_a_pure_walk_its_own_limit():
    """(Records where the maximum is the pure case itself; in some others a finite ratio has a
    likelihood as high, and the parametrized test above checks those.)"""
    t, m = _record(1, 0.0, 5e-6)
    white = fit_flux(t, m)
    ols = fit_slope(t, m)
    assert white.random_walk_kg2_s == 0.0
    assert white.flux_kg_s == pytest.approx(ols.flux_kg_s, rel=1e-9)
    from scipy import stats  # least squares' error, Student's for its n − 2 degrees of freedom

    assert white.stderr_kg_s == pytest.approx(
        ols.stderr_kg_s * stats.t.ppf(0.975, N_SAMPLES - 2) / stats.norm.ppf(0.975), rel=1e-6
    )
    t, m = _record(5, FLUX_KG_S * GRAIN_KG, 0.0)
    walk = fit_flux(t, m)
    d = np.diff(m)
    assert walk.white_noise_kg == 0.0
    assert walk.flux_kg_s == pytest.approx((m[-1] - m[0]) / (t[-1] - t[0]), rel=1e-9)
    assert walk.random_walk_kg2_s == pytest.approx(np.var(d, ddof=1) / 0.1, rel=1e-6)
    assert walk.stderr_kg_s == pytest.approx(
        np.sqrt(walk.random_walk_kg2_s / (t[-1] - t[0])) * stats.t.ppf(0.975, d.size - 1) / stats.norm.ppf(0.975),
        rel=1e-6,
    )


def test_the_grain_counting_floor_refits_with_that_random_walk_and_leaves_a_larger_one_alone():
    t, m = _record(2, FLUX_KG_S * GRAIN_KG / 20, 5e-6)  # less walk than grains of this mass allow
    free = fit_flux(t, m)
    floored = fit_flux(t, m, grain_kg=GRAIN_KG)
    q = free.flux_kg_s * GRAIN_KG
    assert floored.random_walk_kg2_s == pytest.approx(q, rel=1e-12) and floored.white_noise_kg == free.white_noise_kg
    dense = _DenseReml(t, m)
    cov_eig = q * 0.1 + free.white_noise_kg**2 * dense.mu
    cc = np.sum(dense.zc**2 / cov_eig)
    assert floored.flux_kg_s == pytest.approx(np.sum(dense.zc * dense.zd / cov_eig) / cc, rel=1e-9)
    assert floored.stderr_kg_s == pytest.approx(1 / np.sqrt(cc), rel=1e-9)
    t, m = _record(1, FLUX_KG_S * GRAIN_KG * 4, 5e-6)  # more walk than grain counting's
    assert fit_flux(t, m, grain_kg=GRAIN_KG) == fit_flux(t, m)


def test_the_cramer_rao_bound_of_a_pure_walk_is_its_own_formula():
    q = FLUX_KG_S * GRAIN_KG  # the increments are independent: var Φ = q / T
    assert flux_stderr_bound_kg_s(q, 0.0, 10.0, 60.0) == pytest.approx(np.sqrt(q / 60.0), rel=1e-9)


def test_the_fewest_samples_and_the_window():
    t = np.arange(8) * 0.1
    assert fit_flux(t, 5e-3 * t + 1e-6 * np.sin(7 * t)).n_samples == 8
    with pytest.raises(UserError, match="do not increase"):
        fit_flux(np.r_[0.0, 0.1, 0.2, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7], np.arange(9) * 1e-3)  # a repeated stamp
    m = 5e-3 * t
    m_nan = m.copy()
    m_nan[3] = np.nan  # a reading the balance did not give
    full = fit_slope(np.delete(t, 3), np.delete(m, 3))
    assert fit_slope(t, m_nan).flux_kg_s == pytest.approx(full.flux_kg_s) and fit_slope(t, m_nan).n_samples == 7
    with pytest.raises(UserError, match="m\\(t\\): 8 times but 7 masses"):
        fit_slope(t, m[:7])


def _long_record(seed=21):
    """120 s at 10 Hz, grain counting's walk and 5 mg of reading noise, in 0.01 g steps."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, 1201) / 10.0
    m = FLUX_KG_S * t + np.cumsum(np.sqrt(FLUX_KG_S * GRAIN_KG / 10.0) * rng.standard_normal(t.size))
    return t, np.round((m + 5e-6 * rng.standard_normal(t.size)) / 1e-5) * 1e-5


def test_a_tap_and_things_left_on_the_pan_leave_the_fit_as_it_is_without_them():
    t, m = _long_record()
    clean = fit_flux(t, m)
    assert clean.n_outliers == 0  # noise alone replaces nothing
    tapped = m.copy()
    tapped[400:402] += 0.05  # a 50 g tap for two samples: up, and back
    stepped = m.copy()
    for j in (300, 600, 900):  # three things dropped on the pan, each staying there
        stepped[j:] += 0.02
    for bumped, n_bad in ((tapped, 2), (stepped, 3)):
        fit = fit_flux(t, bumped)
        assert fit.n_outliers == n_bad
        assert abs(fit.flux_kg_s - clean.flux_kg_s) < 0.2 * clean.stderr_kg_s
        assert fit.stderr_kg_s == pytest.approx(clean.stderr_kg_s, rel=0.02)
        assert fit.random_walk_kg2_s == pytest.approx(clean.random_walk_kg2_s, rel=0.05)


def test_the_outlier_threshold_is_six_robust_standard_deviations_of_the_increments():
    t, m = _long_record()
    d = np.diff(m)
    sigma = 1.4826 * np.median(np.abs(d - np.median(d)))  # written out here: MAD of the increments
    j = 600 + int(np.argmin(np.abs(d[600:900] - np.median(d))))  # an ordinary increment, to make a step of
    for size, replaced in ((7.5, 1), (3.0, 0)):
        bumped = m.copy()
        bumped[j + 1 :] += size * sigma
        assert fit_flux(t, bumped).n_outliers == replaced, size


@pytest.mark.filterwarnings("ignore:divide by zero encountered in log")  # no noise at all: a likelihood of log 0
def test_an_exact_line_has_no_noise_and_no_outliers():
    t = np.arange(64) * 0.125
    fit = fit_flux(t, t / 256.0)  # binary fractions: every increment exactly the same
    assert fit.n_outliers == 0 and fit.flux_kg_s == 1 / 256.0


def test_the_fits_median_is_numpys_the_middle_value_or_the_mean_of_the_two_and_nan_with_a_nan():
    from labflux.analysis.flux import median

    rng = np.random.default_rng(4)
    for x in (
        rng.random(1151),
        rng.random(1150),
        rng.integers(0, 3, 40).astype(float),
        np.array([2.5]),
        np.array([0.1, 0.2]),
        np.full(6, 1e-5),
    ):
        assert median(x) == np.median(x)
    assert np.isnan(median(np.array([1.0, np.nan, 2.0]))) and np.isnan(median(np.array([])))
