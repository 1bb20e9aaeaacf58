"""Flux estimation on synthetic m(t) with known slope, noise and transient."""

import numpy as np
import pytest

from labflux.analysis.flux import cramer_rao_flux_stderr_kg_s, fit_slope, point_statistics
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
