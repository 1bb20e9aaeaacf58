"""`labflux bench dem beverloo / calibrate`: the fits and the result cache they read.

The DEM itself is not run here (a hole sweep is an hour of machine time; its figures are in
docs/dem.md). The scene results are written into a temporary result cache, as `labflux
simulate` stores them, from a known law plus noise; the commands must recover that law.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import DEM_HANG_S, sigint_default
from labflux import physics
from labflux.analysis.fits import fit_beverloo
from labflux.errors import UserError

pytestmark = pytest.mark.timeout(DEM_HANG_S)

ROOT = Path(__file__).resolve().parents[1]

SCENE = """
name = "bev-D{D}-mu{mu}"
[grains]
diameter_mm = 0.91
youngs_modulus_pa = 2.275e7
friction = {mu}
[container]
box_x_mm = 24
box_y_mm = 24
hole_diameter_mm = {D}
[fill]
z_high_mm = 40
count = 100
[run]
dt_s = 6.745e-6
settle_s = 0.1
target_precision = 0.02
"""


def _law(D_m, c=0.50, k=1.5, n=2.5, rho=1525.0, d=0.91e-3):
    return physics.beverloo_flux_kg_s(D_m, d, rho, c, k, exponent=n)


def _store(tmp_path, D_mm, mu, flux, err, counted=5000):
    from labflux.sim.dem.cache import store_result
    from labflux.sim.dem.scene import load_scene

    p = tmp_path / f"bev_D{D_mm}_mu{mu}.toml"
    p.write_text(SCENE.format(D=D_mm, mu=mu))
    scene = load_scene(p)
    store_result(scene, {"flux_kg_s": flux, "flux_err_kg_s": err, "grains_counted": counted, "wall_s": 1.0,
                         "packing_fraction_settled": 0.61, "vibration": None}, where=tmp_path / "cache" / "results")
    return str(p)


def _cli(tmp_path, *args):
    env = {"LABFLUX_DEM_CACHE": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    return subprocess.run([sys.executable, "-m", "labflux.cli", "bench", "dem", *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=DEM_HANG_S - 60,
                          preexec_fn=sigint_default)


def test_free_exponent_fit_recovers_the_law_and_its_error():
    rng = np.random.default_rng(7)
    d = 0.91e-3
    D = np.array([4.0, 4.8, 6.4, 8.0, 9.6]) * 1e-3
    ns = []
    for n_true in (2.5, 2.8):
        for _ in range(40):
            y = _law(D, n=n_true) * (1 + 0.015 * rng.standard_normal(D.size))
            pts = pd.DataFrame({"hole_diameter_m": D, "grain_diameter_m": d, "bulk_density_kg_m3": 1525.0,
                                "flux_kg_s": y, "flux_sem_kg_s": 0.015 * y, "flux_std_kg_s": math.nan,
                                "n_repeats": 1, "vibrated": False})
            fit = fit_beverloo(pts, free_exponent=True)
            ns.append((n_true, fit.n.value, fit.n.stderr))
    ns = np.array(ns)
    for n_true in (2.5, 2.8):
        sel = ns[ns[:, 0] == n_true]
        assert abs(np.mean(sel[:, 1]) - n_true) < 0.05
        # the stated error is the scatter of the fitted n, within 30 %
        assert 0.7 < np.std(sel[:, 1]) / np.median(sel[:, 2]) < 1.3
    # five holes at 1.5 % over D/d = 4.4–10.5: the exponent is pinned to about ±0.1
    assert np.median(ns[:, 2]) < 0.15


def test_fixed_exponent_fit_is_unchanged_by_the_new_parameter():
    D = np.array([4.0, 6.4, 8.0]) * 1e-3
    y = physics.beverloo_flux_kg_s(D, 0.91e-3, 1500.0)
    assert np.allclose(y, 0.54 * 1500.0 * math.sqrt(9.81) * (D - 1.3 * 0.91e-3) ** 2.5)
    assert np.allclose(physics.beverloo_flux_kg_s(D, 0.91e-3, 1500.0, exponent=2.5000001), y, rtol=1e-5)


def test_free_exponent_needs_four_holes():
    D = np.array([4.0, 6.4, 8.0]) * 1e-3
    pts = pd.DataFrame({"hole_diameter_m": D, "grain_diameter_m": 0.91e-3, "bulk_density_kg_m3": 1525.0,
                        "flux_kg_s": _law(D), "flux_sem_kg_s": 0.01 * _law(D), "flux_std_kg_s": math.nan,
                        "n_repeats": 1, "vibrated": False})
    with pytest.raises(UserError, match="4 or more"):
        fit_beverloo(pts, free_exponent=True)


def test_bench_beverloo_reads_the_result_cache_and_fits(tmp_path):
    rng = np.random.default_rng(3)
    paths = []
    for D in (4.0, 4.8, 6.4, 8.0, 9.6):
        f = float(_law(D * 1e-3)) * (1 + 0.01 * rng.standard_normal())
        paths.append(_store(tmp_path, D, 0.2, f, 0.015 * f))
    out = tmp_path / "bev.png"
    r = _cli(tmp_path, "beverloo", *paths, "--json", "--out", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    n = res["free_exponent"]["n"]
    assert abs(n["value"] - 2.5) < 3 * n["stderr"] and n["stderr"] < 0.2
    assert abs(res["exponent_5_2"]["k"]["value"] - 1.5) < 0.15
    assert out.stat().st_size > 10_000  # the PNG was drawn
    r = _cli(tmp_path, "beverloo", *paths, "--out", "")
    assert r.returncode == 0 and "exponent free: n = " in r.stdout and "not in the result cache" not in r.stderr


def test_bench_beverloo_refuses_mixed_grains_and_clogged_holes(tmp_path):
    a = _store(tmp_path, 6.4, 0.2, 5e-3, 1e-4)
    b = _store(tmp_path, 8.0, 0.3, 9e-3, 1e-4)
    r = _cli(tmp_path, "beverloo", a, b)
    assert r.returncode == 2 and "[grains] differ" in r.stderr and "Traceback" not in r.stderr
    c = _store(tmp_path, 4.0, 0.2, 0.0, math.inf, counted=0)
    r = _cli(tmp_path, "beverloo", a, c)
    assert r.returncode == 2 and "no grains flowed" in r.stderr


def test_bench_calibrate_interpolates_the_friction_that_meets_the_paper(tmp_path):
    paper = physics.beverloo_flux_kg_s(6.4e-3, 0.91e-3, 0.61 * 2500.0)
    paths = [_store(tmp_path, 6.4, mu, ratio * paper, 0.015 * paper) for mu, ratio in ((0.1, 1.02), (0.2, 0.96), (0.5, 0.88))]
    r = _cli(tmp_path, "calibrate", *paths, "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["calibrated_friction"] == pytest.approx(0.1 + 0.1 * 0.02 / 0.06)
    # its error: ∂μ/∂r at the crossing times the ratios' 1.5 %: Δμ/(a − b)² × hypot(b σa, a σb)
    assert res["calibrated_friction_err"] == pytest.approx(0.1 / 0.06**2 * math.hypot(0.04 * 0.015, 0.02 * 0.015))
    assert res["ratio_to_paper"] == pytest.approx([1.02, 0.96, 0.88])
    # no pair brackets 1: the nearest scene, said so
    r = _cli(tmp_path, "calibrate", *paths[1:])
    assert r.returncode == 0 and "calibrated friction: 0.200 (no scene pair brackets" in r.stdout
    r = _cli(tmp_path, "calibrate", paths[0], _store(tmp_path, 8.0, 0.2, 9e-3, 1e-4))
    assert r.returncode == 2 and "one hole" in r.stderr
