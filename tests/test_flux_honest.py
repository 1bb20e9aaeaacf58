"""The per-repeat flux estimator (random walk + reading noise) and the bed depth in the data."""

import json

import numpy as np
import pandas as pd
import pytest

from labflux import physics
from labflux.analysis.fits.depth import correct_for_depth
from labflux.analysis.flux import fit_flux, fit_slope, flux_stderr_bound_kg_s, grain_count_stderr_kg_s, point_statistics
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


@pytest.mark.parametrize("q,white", [(FLUX_KG_S * GRAIN_KG, 0.0), (0.0, 5e-6), (FLUX_KG_S * GRAIN_KG, 5e-6),
                                     (FLUX_KG_S * GRAIN_KG / 100, 2e-5), (FLUX_KG_S * GRAIN_KG / 1000, 2e-5)],
                         ids=["walk", "white", "both", "weak walk", "walk seen by the lowest modes only"])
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
    pts = pd.DataFrame({"flux_kg_s": [5e-3, 5e-3, 5e-3], "flux_std_kg_s": [1e-5] * 3, "bed_layers_mean": [90.0, 50.0, np.nan]})
    out = correct_for_depth(pts)
    assert out["bed_factor"].tolist() == pytest.approx([1 + 0.03 * np.log(90 / 50), 1.0, 1.0])
    assert out["flux_kg_s"].iloc[0] == pytest.approx(5e-3 / out["bed_factor"].iloc[0])
    assert out["flux_measured_kg_s"].tolist() == [5e-3] * 3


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
