"""`labflux bench dem alpha`: the paper's α from the DEM's vibrated paper beads.

The DEM itself is not run here (the vibrated scenes are hours of machine time; their figures
are in docs/dem.md). The shipped scenes must load and be the calibration scene shaken; the
fit and the table are checked on results written into a temporary result cache, as `labflux
simulate` stores them, from a known α plus noise: the command must recover that α with an
honest error, compare it with the paper's, and say what it cannot do in one line.
"""

import json
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import DEM_HANG_S, sigint_default
from labflux import physics

pytestmark = pytest.mark.timeout(DEM_HANG_S)

ROOT = Path(__file__).resolve().parents[1]
D_M = 0.91e-3
PHI0 = 5.0e-3  # kg/s


def _shipped():
    from labflux.bench.dem_alpha import default_scenes
    from labflux.sim.dem.scene import load_scene

    return [(p, load_scene(p)) for p in default_scenes()]


def _result(scene, flux, err, wall_s=600.0, clogged=None):
    vib = scene.vibration
    res = {
        "scene": scene.name,
        "flux_kg_s": flux,
        "flux_err_kg_s": err,
        "grains_counted": int(flux / physics.grain_mass_kg(D_M, 2500.0) * 1.0),
        "transient_s": 0.05,
        "flow_s": 1.0,
        "wall_s": wall_s,
        "threads": 1,
        "steps": 100_000,
        "n_grains": 17000,
        "settle_wall_s": 0.0,
        "packing_fraction_settled": 0.614,
        "clogged_at_s": clogged,
        "vibration": None,
    }
    if vib is not None:
        f, a = vib.resolved()
        res["vibration"] = {
            "frequency_hz": f,
            "amplitude_m": a,
            "gamma": vib.gamma,
            "vmax_m_s": vib.vmax_m_s,
            "frame": vib.frame,
        }
    return res


def _fake_cache(cache, alpha, rng=None, rel=0.03, skip=(), clog=()):
    """Results of the shipped scenes from the law at ``alpha`` (noise ``rel`` when ``rng``)."""
    from labflux.sim.dem.cache import store_result

    where = cache / "results"
    for path, scene in _shipped():
        if any(s in path.name for s in skip):
            continue
        if scene.vibration is None:
            flux, err = PHI0, 0.015 * PHI0
        else:
            flux = PHI0 * float(physics.dilation_flux_ratio(scene.vibration.vmax_m_s, alpha, D_M))
            err = rel * flux
            if rng is not None:
                flux *= 1 + rel * rng.standard_normal()
        clogged = 0.4 if any(s in path.name for s in clog) else None
        store_result(scene, _result(scene, flux, err, clogged=clogged), where=where)


def _cli(tmp_path, *args):
    env = {"LABFLUX_DEM_CACHE": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    return subprocess.run(
        [sys.executable, "-m", "labflux.cli", "bench", "dem", "alpha", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=DEM_HANG_S - 60,
        preexec_fn=sigint_default,
    )


def test_shipped_scenes_are_the_calibration_scene_shaken_at_gamma_4():
    from labflux.sim.dem import cache

    scenes = _shipped()
    (ref_path, ref), vib = scenes[0], scenes[1:]
    assert ref_path.name == "calibration_d0.91_mu0.15_D6.4.toml" and ref.vibration is None
    vmax = [s.vibration.vmax_m_s for _, s in vib]
    assert len(vmax) >= 5 and vmax == sorted(vmax) and min(vmax) >= 0.1 and max(vmax) <= 0.5
    assert sum(v <= 0.3 for v in vmax) >= 3  # the paper's cut has points to fit
    bed = cache.settled_bed_path(ref, ref.base_dt(), Path("/x"))
    shared = 0
    for path, s in vib:
        assert s.vibration.gamma == 4.0 and s.vibration.frame == "vessel", path.name
        assert s.grains == ref.grains and s.container == ref.container and s.fill == ref.fill, path.name
        assert s.run.settle_s == ref.run.settle_s and s.run.skin_mm == ref.run.skin_mm
        assert s.observe.flux and 0.02 <= s.run.target_precision <= 0.03 and s.run.max_duration_s <= 1.5
        # the drive is what the file says: Γ = A ω² / g and v_max = A ω
        f, a_m = s.vibration.resolved()
        w = 2 * math.pi * f
        assert a_m * w**2 / physics.G_M_S2 == pytest.approx(4.0) and a_m * w == pytest.approx(s.vibration.vmax_m_s)
        shared += cache.settled_bed_path(s, s.base_dt(), Path("/x")) == bed
    assert shared >= len(vib) - 1  # every v_max but the one that needs a shorter dt reuses the bed


def test_the_fit_recovers_a_known_alpha_with_an_honest_error():
    from labflux.bench.dem_alpha import SceneRow, fit_report, points_table

    scenes = _shipped()
    rng = np.random.default_rng(3)
    pulls = []
    for alpha_true in (12.0, 21.3, 30.0):
        for _ in range(30):
            rows = []
            for path, s in scenes:
                if s.vibration is None:
                    flux = PHI0 * (1 + 0.015 * rng.standard_normal())
                    rows.append(SceneRow(path.name, s, _result(s, flux, 0.015 * PHI0)))
                    continue
                flux = PHI0 * float(physics.dilation_flux_ratio(s.vibration.vmax_m_s, alpha_true, D_M))
                rows.append(SceneRow(path.name, s, _result(s, flux * (1 + 0.03 * rng.standard_normal()), 0.03 * flux)))
            rep = fit_report(points_table(rows))
            f = rep["fits"]["cut"]
            assert f["used_vmax_m_s"] == [v for v in f["used_vmax_m_s"] if v <= 0.3]
            pulls.append((f["value"] - alpha_true) / f["stderr"])
    pulls = np.array(pulls)
    assert abs(np.median(pulls)) < 0.4
    assert 0.6 < np.std(pulls) < 1.4  # the error neither hides nor inflates the scatter


def test_cli_prints_the_table_alpha_chi2_and_cost_against_the_paper(tmp_path):
    _fake_cache(tmp_path / "cache", alpha=15.0)
    r = _cli(tmp_path, "--from-cache")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "Phi0 = 5.000 +- 0.075 g/s" in out
    for v in (0.1, 0.2, 0.25, 0.3, 0.4, 0.5):
        ratio = float(physics.dilation_flux_ratio(v, 15.0, D_M))
        assert any(line.split()[:1] == [f"{v:.2f}"] and f"{ratio:.3f}" in line for line in out.splitlines()), v
    assert "(outside the cut)" in out
    assert "alpha, paper's cut (Γ ≥ 2 and v_max ≤ 0.3 m/s, 4 points): 15.00" in out
    assert "chi2/dof = 0.00" in out  # exact law: no scatter
    assert "against the paper's 21.29 +- 0.91" in out and "sigma)" in out
    assert "cost: 1.17 core-hours for 7 scenes" in out  # 7 × 600 s on one thread each
    assert "1.19e+10 particle-steps: 0.83 core-hours at 4.0e+06 particle-steps/s a core" in out

    j = _cli(tmp_path, "--from-cache", "--json")
    assert j.returncode == 0, j.stderr
    rep = json.loads(j.stdout)
    cut = rep["fits"]["cut"]
    assert cut["value"] == pytest.approx(15.0, rel=1e-4)
    assert cut["minus_paper"] == pytest.approx(15.0 - 23.4 * 0.91, abs=1e-3)
    assert cut["minus_paper_err"] > 0.91  # the DEM's error and the paper's together
    assert rep["alpha_paper"] == pytest.approx(21.294) and rep["alpha_paper_err"] == pytest.approx(0.91)
    assert rep["fits"]["all"]["n_points"] == 6 and rep["cost"]["core_h"] == pytest.approx(7 * 600 / 3600)
    assert rep["missing"] == []


def test_a_partial_set_gives_its_table_and_says_what_is_missing(tmp_path):
    _fake_cache(tmp_path / "cache", alpha=21.3, skip=("_v0.4", "_v0.5"))
    r = _cli(tmp_path, "--from-cache")
    assert r.returncode == 0, r.stderr
    assert "not in this table: paper_beads/vibrated_d0.91_mu0.15_D6.4_v0.4.toml: not in the result cache" in r.stdout
    assert "alpha, every point (Γ ≥ 2, 4 points): 21.30" in r.stdout

    _fake_cache(tmp_path / "c2", alpha=21.3, skip=("_v0.2", "_v0.25"))
    r = _cli(tmp_path, "--from-cache", "--cache", str(tmp_path / "c2" / "results"))
    assert r.returncode == 0, r.stderr
    assert "alpha, paper's cut (Γ ≥ 2 and v_max ≤ 0.3 m/s): α fit for d = 0.91 mm refused: 2 point(s)" in r.stdout
    assert "alpha, every point" in r.stdout


@pytest.mark.parametrize(
    "case",
    ["no_reference_yet", "two_references", "other_grains", "from_cache_with_workers", "clogged", "bad_cut"],
)
def test_bad_sets_are_one_line_and_exit_2(tmp_path, case):
    scenes = [str(p) for p, _ in _shipped()]
    args = ["--from-cache"]
    if case == "no_reference_yet":
        _fake_cache(tmp_path / "cache", alpha=21.3, skip=("calibration_",))
        want = "the unvibrated scene paper_beads/calibration_d0.91_mu0.15_D6.4.toml has no result"
    elif case == "two_references":
        args += [scenes[0], str(ROOT / "protocols/scenes/paper_beads/calibration_d0.91_mu0.2_D6.4.toml"), scenes[1]]
        want = "needs exactly one unvibrated scene"
    elif case == "other_grains":
        other = tmp_path / "other.toml"
        other.write_text(Path(scenes[1]).read_text().replace("friction = 0.15", "friction = 0.3"))
        args += [scenes[0], str(other)]
        want = "other.toml: its [grains] differs from paper_beads/calibration_d0.91_mu0.15_D6.4.toml's"
    elif case == "from_cache_with_workers":
        args += ["--workers", "2"]
        want = "--from-cache computes nothing"
    elif case == "clogged":
        _fake_cache(tmp_path / "cache", alpha=21.3, clog=("_v0.2.",))
        want = "vibrated_d0.91_mu0.15_D6.4_v0.2.toml: the hole clogged at t = 0.400 s"
    else:
        args += ["--vmax-max", "-1"]
        want = "--vmax-max must be in (0, 10] m/s"
    r = _cli(tmp_path, *args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert want in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_failed_scene_is_reported_while_the_table_has_the_others(tmp_path, monkeypatch, capsys):
    """On Dask (here a stand-in for the sweep): the scenes come back from the executor, one of
    them failed; the table has the rest and the command exits 3."""
    from labflux.bench import dem_alpha
    from labflux.sim.dem.executor import SceneOutcome

    asked = {}

    def sweep(sw, options, cache=None, on_outcome=None, on_status=None, settle_cache=None):
        asked["options"], asked["n"] = options, len(sw.scenes)
        out = []
        for h, (s, label) in sw.scenes.items():
            if s.vibration is not None and s.vibration.vmax_m_s == 0.5:
                out.append(SceneOutcome(s, label, h, error="RuntimeError: worker lost twice"))
                continue
            ratio = 1.0 if s.vibration is None else float(physics.dilation_flux_ratio(s.vibration.vmax_m_s, 21.3, D_M))
            res = _result(s, PHI0 * ratio, 0.02 * PHI0 * ratio)
            if s.vibration is None:
                res["settle_wall_s"] = 100.0  # this one settled the bed: its settle is work done too
            out.append(SceneOutcome(s, label, h, res, wall_s=600.0))
        return out

    monkeypatch.setattr(dem_alpha, "run_sweep", sweep)
    args = SimpleNamespace(
        scenes=[],
        workers=2,
        scheduler=None,
        cluster=None,
        cache=str(tmp_path),
        from_cache=False,
        vmax_max=None,
        quiet=True,
        json=False,
    )
    assert dem_alpha.run(args) == 3
    out, err = capsys.readouterr()
    assert asked["options"].workers == 2 and asked["n"] == 7
    assert "vibrated_d0.91_mu0.15_D6.4_v0.5.toml: FAILED: RuntimeError: worker lost twice" in out
    assert "alpha, paper's cut (Γ ≥ 2 and v_max ≤ 0.3 m/s, 4 points): 21.30" in out
    assert "1 scene(s) failed" in err
    # 6 flows of 100,000 steps and one settle of 0.25 s / 6.745 µs, of 17,000 grains each
    assert f"{(6 * 100_000 + round(0.25 / 6.745e-6)) * 17000:.3g} particle-steps" in out


def test_a_failed_reference_scene_exits_3_without_a_table(tmp_path, monkeypatch, capsys):
    from labflux.bench import dem_alpha
    from labflux.sim.dem.executor import SceneOutcome

    def sweep(sw, options, cache=None, on_outcome=None, on_status=None, settle_cache=None):
        return [
            SceneOutcome(s, label, h, error="MemoryError: worker killed")
            if s.vibration is None
            else SceneOutcome(s, label, h, _result(s, 0.5 * PHI0, 0.01 * PHI0), wall_s=600.0)
            for h, (s, label) in sw.scenes.items()
        ]

    monkeypatch.setattr(dem_alpha, "run_sweep", sweep)
    args = SimpleNamespace(scenes=[], workers=1, scheduler=None, cluster=None, cache=str(tmp_path), from_cache=False,
                           vmax_max=None, quiet=True, json=False)
    assert dem_alpha.run(args) == 3
    out, err = capsys.readouterr()
    assert out == ""
    assert "the unvibrated scene paper_beads/calibration_d0.91_mu0.15_D6.4.toml failed (MemoryError" in err
