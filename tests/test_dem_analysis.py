"""Steady-flux estimate: the transient is found and cut, the error is honest."""

import math

import numpy as np
import pytest

from labflux.sim.dem.steady_flux import steady_flux

pytestmark = pytest.mark.timeout(20)


def _events(rate_of_t, t_end, seed=0, dt=1e-3):
    rng = np.random.default_rng(seed)
    t = np.arange(dt, t_end + 1e-12, dt)
    n = rng.poisson(rate_of_t(t) * dt)
    keep = n > 0
    return t[keep], n[keep]


def test_start_up_transient_is_detected_and_cut():
    # flow ramps up over 0.3 s, then 3000 grains/s
    t, n = _events(lambda t: 3000.0 * np.minimum(t / 0.3, 1.0), 2.0)
    est = steady_flux(t, n, 0.0, 2.0, 0.01)
    assert 0.15 <= est.transient_s <= 0.6
    assert est.rate_per_s == pytest.approx(3000.0, abs=3 * est.stderr_per_s)
    naive = n.sum() / 2.0
    assert abs(naive - 3000.0) > 3 * est.stderr_per_s  # keeping the ramp would bias Φ


def test_error_bar_covers_the_truth_and_shrinks_as_root_n():
    errs, hits = [], 0
    for seed in range(20):
        t, n = _events(lambda t: np.full_like(t, 2000.0), 1.0, seed=seed)
        est = steady_flux(t, n, 0.0, 1.0, 0.01)
        errs.append(est.relative_error)
        hits += abs(est.rate_per_s - 2000.0) < 2 * est.stderr_per_s
    assert hits >= 17  # about 95 % coverage at 2 sigma
    t, n = _events(lambda t: np.full_like(t, 2000.0), 4.0, seed=99)
    assert steady_flux(t, n, 0.0, 4.0, 0.01).relative_error < 0.65 * np.median(errs)


def test_no_flow_gives_zero_and_infinite_error():
    est = steady_flux(np.zeros(0), np.zeros(0), 0.0, 1.0, 0.01)
    assert est.rate_per_s == 0.0 and est.counted == 0
    assert est.relative_error == math.inf and est.stderr_per_s == math.inf


def test_clog_is_a_quiet_hole_long_against_the_flow_so_far():
    from labflux.sim.dem.steady_flux import clogged_since

    steady = np.arange(1, 1001) * 1e-3            # one grain a millisecond for 1 s
    assert clogged_since(steady, 1.05) is None     # 50 ms quiet: a fluctuation
    assert clogged_since(steady, 1.31) == 1.0      # 0.31 s quiet, > 30 intervals: an arch
    slow = np.arange(1, 11) * 0.05                 # a grain every 50 ms (a small hole)
    assert clogged_since(slow, 1.0) is None        # 0.5 s quiet is only 10 intervals
    assert clogged_since(slow, 2.1) == 0.5
    assert clogged_since([], 0.2) is None and clogged_since([], 0.4) == 0.0


@pytest.mark.timeout(240)
def test_a_hole_of_two_grains_clogs_and_the_run_says_so(tmp_path, monkeypatch):
    from labflux.sim.dem.runner import run_scene
    from labflux.sim.dem.scene import parse_scene

    monkeypatch.setenv("LABFLUX_DEM_CACHE", str(tmp_path))
    scene = parse_scene({
        "name": "clog", "grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7, "friction": 0.5},
        "container": {"box_x_mm": 12, "box_y_mm": 12, "hole_diameter_mm": 4.0, "sink_depth_mm": 4.0},
        "fill": {"z_high_mm": 30, "count": 150, "seed": 3},
        "run": {"dt_s": 1e-5, "settle_s": 0.1, "target_precision": 0.02, "max_duration_s": 3.0},
    })
    res = run_scene(scene, threads=1)
    assert res.clogged_at_s is not None
    assert res.flow_s < 3.0 - 0.1  # stopped early, not at the cap
    assert res.flow_s - res.clogged_at_s > 0.3
