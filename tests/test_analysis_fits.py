"""The analysis fits recover the parameters that generated the data, and refuse what the data
cannot support. Runs are synthetic (tests/analysis_synth.py), generated with parameters that
differ from the simulator's defaults, so a fit that returned the defaults would fail."""

import math

import numpy as np
import pandas as pd
import pytest

from analysis_synth import SynthPoint, beverloo_points, frequency_sweep_points, write_run
from labflux import physics
from labflux.analysis import fits
from labflux.analysis.runs import combined_points, load_runs
from labflux.errors import UserError


def _points(*run_dirs):
    return combined_points(load_runs(run_dirs))


@pytest.mark.parametrize("c,k", [(0.54, 1.3), (0.62, 1.75)])
def test_beverloo_recovers_c_and_k(tmp_path, c, k):
    params = physics.ContinuumParameters(beverloo_c=c, beverloo_k=k)
    run = write_run(tmp_path, "bev", beverloo_points(holes_mm=(4, 5, 6.4, 8, 10, 12)), params, repeats=6, seed=11)
    fit = fits.fit_beverloo(_points(run))
    assert fit.n_holes == 6
    for est, true in ((fit.c, c), (fit.k, k)):
        assert est.stderr > 0
        assert abs(est.value - true) < 4 * est.stderr + 1e-9
    assert fit.c.value == pytest.approx(c, rel=0.05)


def test_beverloo_refuses_fewer_than_three_holes(tmp_path):
    run = write_run(tmp_path, "bev", beverloo_points(holes_mm=(5, 8)))
    with pytest.raises(UserError, match="3 or more hole diameters"):
        fits.fit_beverloo(_points(run))


@pytest.mark.parametrize("slope", [23.4, 35.0])
def test_alpha_recovers_the_dilation_parameter(tmp_path, slope):
    params = physics.ContinuumParameters(alpha_slope_per_mm=slope)
    run = write_run(tmp_path, "sweep", frequency_sweep_points(), params, repeats=5, seed=5)
    norm = fits.normalize(_points(run))
    (fit,), refused = fits.fit_alpha(norm)
    true = slope * 0.91
    assert not refused
    assert fit.n_points == 3 * 7  # Γ = 2, 4, 6 at v_max ≤ 0.3 m/s; Γ = 1.5 and 0.45 m/s cut
    assert abs(fit.alpha.value - true) < 4 * fit.alpha.stderr
    assert fit.alpha.value == pytest.approx(true, rel=0.05)
    assert fit.stderr_phi0 > 0 and fit.stderr_stat > 0
    assert math.isfinite(fit.chi2_red)


def test_cuts_are_options_and_change_the_fit(tmp_path):
    run = write_run(tmp_path, "sweep", frequency_sweep_points(), repeats=5, seed=6)
    norm = fits.normalize(_points(run))
    (paper,), _ = fits.fit_alpha(norm)
    (no_gamma,), _ = fits.fit_alpha(norm, gamma_min=None)
    (no_vmax,), _ = fits.fit_alpha(norm, vmax_max=None)
    assert no_gamma.n_points == paper.n_points + 7
    assert no_vmax.n_points == paper.n_points + 3
    # Γ < 2 beds rest on the floor and flow faster: α comes out larger; the saturated points
    # above 0.3 m/s do not follow eq. 5: the fit gets worse.
    assert no_gamma.alpha.value > paper.alpha.value + 2 * paper.alpha.stderr
    assert no_vmax.chi2_red > 3 * paper.chi2_red


def test_alpha_refuses_without_a_fluidized_point(tmp_path):
    run = write_run(tmp_path, "low", frequency_sweep_points(gammas=(1.25, 1.5)))
    with pytest.raises(UserError, match="no vibrated point with Γ ≥ 2"):
        fits.fit_alpha(fits.normalize(_points(run)))


def test_alpha_refuses_too_few_points(tmp_path):
    run = write_run(tmp_path, "few", frequency_sweep_points(gammas=(4.0,), vmax_m_s=(0.1, 0.2, 0.4)))
    with pytest.raises(UserError, match="needs at least 3"):
        fits.fit_alpha(fits.normalize(_points(run)))


def test_alpha_refuses_without_a_phi0_reference(tmp_path):
    run = write_run(tmp_path, "noref", frequency_sweep_points(with_reference=False))
    norm = fits.normalize(_points(run))
    assert norm["ratio"].isna().all()
    with pytest.raises(UserError, match="no Φ0 reference for D = 6.4 mm with d = 0.91 mm"):
        fits.fit_alpha(norm)


def test_phi0_falls_back_to_the_beverloo_fit(tmp_path):
    params = physics.ContinuumParameters(alpha_slope_per_mm=30.0)
    bev = write_run(tmp_path, "bev", beverloo_points(holes_mm=(4, 5, 8, 10)), params, repeats=6, seed=2)  # no 6.4 mm
    sweep = write_run(tmp_path, "sweep", frequency_sweep_points(with_reference=False), params, repeats=5, seed=3)
    an = fits.analyse(_points(bev, sweep))
    vib = an.points[an.points["vibrated"]]
    assert set(vib["phi0_source"]) == {"beverloo"}
    assert an.fits_json()["phi0_source"] == ["beverloo"]
    (alpha,) = an.alpha
    assert alpha.alpha.value == pytest.approx(30.0 * 0.91, rel=0.05)
    # Only grain sizes the Beverloo fit saw get a reference from it.
    other = write_run(tmp_path, "d2", frequency_sweep_points(hole_mm=10, grain_mm=2.0, with_reference=False), params)
    an2 = fits.analyse(_points(bev, other))
    assert an2.points.loc[an2.points["vibrated"], "phi0_source"].isna().all()
    assert "no Φ0 reference" in an2.refused["alpha"]


def test_same_run_reference_wins_then_other_runs_and_errors_propagate(tmp_path):
    bev = write_run(tmp_path, "bev", beverloo_points(), seed=4)
    sweep = write_run(tmp_path, "sweep", [SynthPoint(6.4, 0.91)] * 2 + frequency_sweep_points()[1:], seed=5)
    bare = write_run(tmp_path, "bare", frequency_sweep_points(with_reference=False), seed=6)
    pts = _points(bev, sweep, bare)
    norm = fits.normalize(pts, fits.fit_beverloo(pts))
    row = norm[norm["vibrated"] & (norm["run_id"] == "sweep")].iloc[3]
    ref = norm[(~norm["vibrated"]) & (norm["run_id"] == "sweep")]
    assert row["phi0_source"] == "unvibrated" and len(ref) == 2
    sem = (ref["flux_std_kg_s"] / np.sqrt(ref["n_repeats"])).to_numpy()
    w = 1 / sem**2
    phi0 = float(np.sum(w * ref["flux_kg_s"]) / np.sum(w))
    phi0_err = float(1 / np.sqrt(np.sum(w)))
    assert row["phi0_kg_s"] == pytest.approx(phi0)
    r = row["flux_kg_s"] / phi0
    assert row["ratio"] == pytest.approx(r)
    assert row["ratio_err"] == pytest.approx(r * math.hypot(row["flux_std_kg_s"] / row["flux_kg_s"], phi0_err / phi0))
    # A run without its own reference borrows the other runs' (all three 6.4 mm points), not Beverloo.
    other = norm[norm["vibrated"] & (norm["run_id"] == "bare")]
    assert set(other["phi0_source"]) == {"unvibrated, other runs"}
    all_refs = norm[(~norm["vibrated"]) & (norm["setup_key"] == row["setup_key"])]
    assert len(all_refs) == 3
    assert other["phi0_stderr_kg_s"].iloc[0] < phi0_err


def test_alpha_slope_across_grain_sizes(tmp_path):
    params = physics.ContinuumParameters(alpha_slope_per_mm=28.0)
    runs = [
        write_run(tmp_path, f"d{g}", frequency_sweep_points(hole_mm=h, grain_mm=g, gammas=(2.0, 4.0, 6.0),
                                                          vmax_m_s=(0.1, 0.15, 0.2, 0.25, 0.3)),
                  params, repeats=6, seed=int(g * 10))
        for g, h in ((0.91, 6.4), (2.0, 10.0), (3.0, 14.0))
    ]
    an = fits.analyse(_points(*runs))
    assert len(an.alpha) == 3
    slope = an.slope.slope_per_mm
    assert abs(slope.value - 28.0) < 4 * slope.stderr
    assert slope.value == pytest.approx(28.0, rel=0.06)
    single = fits.analyse(_points(runs[0]))
    assert single.slope is None and "2 or more grain sizes" in single.refused["alpha_slope_per_mm"]


def test_collapse_is_tightest_for_vmax_when_the_flux_follows_vmax(tmp_path):
    run = write_run(tmp_path, "sweep", frequency_sweep_points(gammas=(2.0, 4.0, 6.0, 10.0)), seed=8)
    c = fits.collapse_measure(fits.normalize(_points(run)))
    s = {k: v.value for k, v in c.scatter.items()}
    assert s["vmax"] < s["amplitude"] / 3 and s["vmax"] < s["gamma"] / 3
    assert all(v.stderr > 0 for v in c.scatter.values())


def test_collapse_measure_names_the_variable_that_controls_the_flux():
    # Flux that depends on A only: the same measure must then call A the tighter variable.
    rng = np.random.default_rng(3)
    rows = []
    for gam in (2.0, 4.0, 6.0, 10.0):
        for a_mm in np.geomspace(0.01, 8, 10):
            f = physics.frequency_from_amplitude(a_mm * 1e-3, gam)
            ratio = 1 / (1 + (a_mm / 1.5) ** 2) * (1 + 0.01 * rng.standard_normal())
            rows.append(dict(vibrated=True, gamma=gam, amplitude_m=a_mm * 1e-3, vmax_m_s=physics.peak_velocity_m_s(f, gam),
                             ratio=ratio, ratio_err=0.01 * ratio, grain_diameter_m=0.91e-3))
    c = fits.collapse_measure(pd.DataFrame(rows))
    assert c.scatter["amplitude"].value < c.scatter["vmax"].value / 3


def test_collapse_refuses_too_few_points(tmp_path):
    run = write_run(tmp_path, "few", frequency_sweep_points(gammas=(4.0,), vmax_m_s=(0.1, 0.2, 0.3)))
    with pytest.raises(UserError, match="collapse measure refused"):
        fits.collapse_measure(fits.normalize(_points(run)))


def test_single_repeat_points_fit_unweighted(tmp_path):
    run = write_run(tmp_path, "one", beverloo_points(), repeats=1)
    fit = fits.fit_beverloo(_points(run))
    assert fit.weighting == "unweighted"
    assert math.isfinite(fit.c.stderr)


def test_unvibrated_points_stay_out_of_the_alpha_fit(tmp_path):
    run = write_run(tmp_path, "sweep", [SynthPoint(6.4, 0.91)] * 2 + frequency_sweep_points()[1:], seed=9)
    norm = fits.normalize(_points(run))
    (fit,), _ = fits.fit_alpha(norm)
    assert not norm.loc[fit.used, "vibrated"].eq(False).any()


def test_the_references_bench_keeps_only_each_setups_first_reference():
    from labflux.bench.references import first_reference_only

    points = pd.DataFrame({
        "run_id": ["a"] * 6 + ["b"] * 2,
        "setup": [0, 0, 0, 1, 1, 1, 0, 0],
        "point": [0, 1, 2, 3, 4, 5, 0, 1],
        "vibrated": [False, True, False, False, True, False, False, True],
    })
    kept = first_reference_only(points)
    assert list(zip(kept["run_id"], kept["point"])) == [("a", 0), ("a", 1), ("a", 3), ("a", 4), ("b", 0), ("b", 1)]
