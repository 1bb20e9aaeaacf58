"""Flux estimation on synthetic m(t) with known slope, noise and transient."""

import numpy as np
import pytest

from labflux.analysis.flux import cramer_rao_flux_stderr_kg_s, fit_flux, fit_slope
from labflux.analysis.repeats import point_statistics
from labflux.errors import UserError

RATE_HZ = 10.0
READ_KG = 1e-5  # 0.01 g


def synthetic(rng, flux_kg_s=5e-3, duration_s=120.0, noise_kg=5e-6, offset_kg=0.0, transient_s=3.0):
    """m(t) at 10 Hz, quantized to 0.01 g, with a start-up transient that a fit must skip."""
    t = np.arange(1, int(duration_s * RATE_HZ) + 1) / RATE_HZ
    m = offset_kg + flux_kg_s * t
    m = m + np.where(t < transient_s, 2e-3 * np.exp(-t), 0.0)  # 2 g settling bump
    m = m + noise_kg * rng.standard_normal(t.size)
    return t, np.round(m / READ_KG) * READ_KG


def test_bias_below_0p1_percent_and_error_bars_cover_at_stated_rate():
    rng = np.random.default_rng(42)
    true = 5e-3
    est, cover = [], 0
    n = 600
    for _ in range(n):
        t, m = synthetic(rng, flux_kg_s=true, duration_s=20.0)
        fit = fit_slope(t, m, transient_s=3.0)
        est.append(fit.flux_kg_s)
        cover += abs(fit.flux_kg_s - true) < 1.96 * fit.stderr_kg_s
    est = np.asarray(est)
    assert abs(est.mean() / true - 1) < 1e-3
    # 95 % intervals: binomial(600, 0.95) stays within ±2.7 % at 3 σ
    assert 0.92 < cover / n < 0.98


@pytest.mark.parametrize("lost_fraction", [0.01, 0.05])
def test_lines_lost_from_the_stream_leave_the_flux_unbiased(lost_fraction):
    """A balance line lost on the link leaves an increment over two reading intervals; the fit
    keeps its mass (judged per interval, not as an outlier replaced by one interval's median:
    Φ was low by 0.2 % at 1 % lost and 0.9 % at 5 %)."""
    rng = np.random.default_rng(3)
    ratios = []
    for _ in range(6):
        t, m = synthetic(rng)
        keep = rng.random(t.size) > lost_fraction
        keep[:2] = True
        full = fit_flux(t, m, 5.0).flux_kg_s
        lost = fit_flux(t[keep], m[keep], 5.0)
        assert lost.n_outliers == 0
        ratios.append(lost.flux_kg_s / full)
    assert abs(np.mean(ratios) - 1) < 0.0005


def test_transient_is_what_biases_a_fit_that_keeps_it():
    rng = np.random.default_rng(1)
    t, m = synthetic(rng, duration_s=20.0, noise_kg=0.0)
    biased = fit_slope(t, m, transient_s=0.0).flux_kg_s
    clean = fit_slope(t, m, transient_s=3.0).flux_kg_s
    assert abs(clean / 5e-3 - 1) < 1e-3
    assert abs(biased / 5e-3 - 1) > 3e-3


def test_kilogram_offset_read_at_0p01_g_loses_no_digits():
    t = np.arange(1, 1201) / RATE_HZ
    m = np.round((3.21 + 4.99e-3 * t) / READ_KG) * READ_KG
    fit = fit_slope(t, m)
    assert fit.flux_kg_s == pytest.approx(4.99e-3, rel=2e-6)
    assert fit.intercept_kg == pytest.approx(3.21, abs=1e-6)


def test_error_bar_matches_cramer_rao_for_white_noise():
    rng = np.random.default_rng(3)
    sigma = 2e-5
    fits = [fit_slope(*synthetic(rng, noise_kg=sigma, duration_s=60.0, transient_s=0.0)) for _ in range(300)]
    spread = np.std([f.flux_kg_s for f in fits], ddof=1)
    bound = cramer_rao_flux_stderr_kg_s(sigma, RATE_HZ, 60.0)
    assert spread == pytest.approx(bound, rel=0.15)
    assert np.median([f.stderr_kg_s for f in fits]) == pytest.approx(bound, rel=0.1)


def test_too_few_samples_is_refused_not_a_number():
    with pytest.raises(UserError, match="at least 3"):
        fit_slope([0.0, 0.1, 0.2, 0.3], [0, 1, 2, 3], transient_s=0.25)
    with pytest.raises(UserError):
        fit_slope([0.0, 0.1], [0.0], 0.0)


def test_point_statistics_is_mean_std_sem_of_repeats():
    s = point_statistics([1.0, 2.0, 3.0, 4.0, 5.0])
    assert (s.flux_kg_s, s.n_repeats) == (3.0, 5)
    assert s.flux_std_kg_s == pytest.approx(np.std([1, 2, 3, 4, 5], ddof=1))
    assert s.flux_sem_kg_s == pytest.approx(s.flux_std_kg_s / np.sqrt(5))
    single = point_statistics([2.0])
    assert single.n_repeats == 1 and np.isnan(single.flux_std_kg_s)


# --- each number of a point and of a fit against a formula written here ----------------------


def test_a_slope_fit_reports_the_least_squares_line_and_its_standard_error_by_hand():
    """scipy's linregress is the independent reference: slope, intercept, and the slope's
    standard error with n − 2 degrees of freedom; few samples, so n − 2 against n − 3 shows."""
    from scipy.stats import linregress

    t = np.array([0.0, 0.1, 0.2, 0.3, 0.45])  # half a second at 10 Hz: Σ(t − t̄)² far below 1 s²
    m = np.array([0.0, 0.52e-3, 0.98e-3, 1.51e-3, 2.3e-3])
    fit, ref = fit_slope(t, m), linregress(t, m)
    assert fit.flux_kg_s == pytest.approx(ref.slope, rel=1e-12)
    assert fit.intercept_kg == pytest.approx(ref.intercept, rel=1e-9, abs=1e-15)
    assert fit.stderr_kg_s == pytest.approx(ref.stderr, rel=1e-9)
    assert (fit.n_samples, fit.t_start_s, fit.t_end_s) == (5, 0.0, 0.45)  # no transient skipped unless asked
    three = fit_slope([0.0, 1.0, 2.0], [0.0, 1.0, 2.5])  # the fewest a slope allows
    assert three.flux_kg_s == pytest.approx(1.25) and three.stderr_kg_s == pytest.approx(linregress([0, 1, 2], [0, 1, 2.5]).stderr)


def test_samples_all_at_one_time_are_refused_not_divided_by_zero():
    with pytest.raises(UserError, match="m\\(t\\): all samples at one time; no slope"):
        fit_slope([5.0, 5.0, 5.0, 5.0], [0.0, 1e-3, 2e-3, 3e-3])


def test_point_statistics_by_hand_with_the_repeats_errors():
    from scipy.stats import chi2 as chi2_dist

    x = 5e-3 * np.array([1.0, 1.5, 0.5, 1.0, 1.2])  # kg/s
    err = np.array([5e-5, 4e-5, 6e-5, 5e-5, 5e-5])
    s = point_statistics(x, err)
    w = 1 / err**2
    wmean = np.sum(w * x) / np.sum(w)
    chi2 = np.sum(w * (x - wmean) ** 2)
    assert (s.flux_kg_s, s.n_repeats) == (pytest.approx(x.mean()), 5)
    assert s.flux_std_kg_s == pytest.approx(x.std(ddof=1)) and s.flux_sem_kg_s == pytest.approx(x.std(ddof=1) / np.sqrt(5))
    assert s.flux_weighted_kg_s == pytest.approx(wmean) and s.flux_weighted_stderr_kg_s == pytest.approx(np.sum(w) ** -0.5)
    assert s.repeat_chi2_dof == pytest.approx(chi2 / 4)
    assert s.repeat_excess_p == pytest.approx(chi2_dist.sf(chi2, 4))
    assert s.repeat_excess_fraction == pytest.approx(np.sqrt(x.var(ddof=1) - np.mean(err**2)) / wmean)
    x = 5e-3 + err * np.array([1.0, -0.5, 0.8, -1.2, 0.3])  # scatter as the errors say: p of order 1
    s = point_statistics(x, err)
    w = 1 / err**2
    chi2 = np.sum(w * (x - np.sum(w * x) / np.sum(w)) ** 2)
    assert 0.1 < s.repeat_excess_p == pytest.approx(chi2_dist.sf(chi2, 4))


def test_point_statistics_refers_each_repeat_by_its_factor():
    s = point_statistics([1e-3, 2e-3], [1e-5, 2e-5], referred=[2.0, 1.0])  # both 2e-3 at the common depth
    assert s.flux_weighted_kg_s == pytest.approx(2e-3) and s.flux_weighted_stderr_kg_s == pytest.approx(2e-5 / np.sqrt(2))
    assert s.repeat_chi2_dof == pytest.approx(0.0) and s.flux_kg_s == pytest.approx(1.5e-3)  # the mean as measured


def test_point_statistics_of_few_missing_or_unusable_repeats():
    """A repeat whose flux or error the journal holds as null (not finite) is left out, not a
    crash; one repeat has no scatter; a zero stated error gives no weighted mean."""
    s = point_statistics([1e-3, None, float("nan"), 1.2e-3], [1e-5, 1e-5, 1e-5, None])
    assert (s.n_repeats, s.flux_kg_s) == (2, pytest.approx(1.1e-3))
    assert s.flux_std_kg_s == pytest.approx(np.std([1e-3, 1.2e-3], ddof=1))
    assert np.isnan(s.flux_weighted_kg_s)  # the second usable repeat has no error
    for none in ([], [float("nan")], [None]):
        empty = point_statistics(none)
        assert empty.n_repeats == 0 and all(np.isnan(v) for v in (empty.flux_kg_s, empty.flux_std_kg_s, empty.flux_sem_kg_s))
    one = point_statistics([2e-3], [1e-5])
    assert (one.n_repeats, one.flux_kg_s, one.flux_weighted_kg_s, one.flux_weighted_stderr_kg_s) == (
        1, 2e-3, pytest.approx(2e-3), pytest.approx(1e-5))
    assert all(np.isnan(v) for v in (one.flux_std_kg_s, one.flux_sem_kg_s, one.repeat_chi2_dof, one.repeat_excess_p))
    two = point_statistics([1e-3, 2e-3])
    assert two.flux_std_kg_s == pytest.approx(np.sqrt(0.5) * 1e-3) and two.flux_sem_kg_s == pytest.approx(0.5e-3)
    zero_error = point_statistics([1e-3, 1.1e-3], [1e-5, 0.0])
    assert np.isnan(zero_error.flux_weighted_kg_s) and np.isnan(zero_error.flux_weighted_stderr_kg_s)
    around_zero = point_statistics([-1e-6, 1e-6], [1e-6, 1e-6])  # a blocked hole: Φ_w = 0
    assert around_zero.flux_weighted_kg_s == 0.0 and np.isnan(around_zero.repeat_excess_fraction)


def test_cramer_rao_bound_of_a_line_in_white_noise_by_hand():
    sigma, rate_hz, duration_s = 2e-5, 10.0, 60.0
    t = np.arange(int(rate_hz * duration_s)) / rate_hz
    by_hand = sigma / np.sqrt(np.sum((t - t.mean()) ** 2))  # the OLS slope's standard deviation
    assert cramer_rao_flux_stderr_kg_s(sigma, rate_hz, duration_s) == pytest.approx(by_hand, rel=1e-3)
    assert cramer_rao_flux_stderr_kg_s(sigma, rate_hz, duration_s, repeats=4) == pytest.approx(by_hand / 2, rel=1e-3)
