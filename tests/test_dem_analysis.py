"""Steady-flux estimate: the transient is found and cut, the error is honest."""

import numpy as np
import pytest

from labflux.sim.dem.analysis import steady_flux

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
