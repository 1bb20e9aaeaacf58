"""Scene files: the shipped scenes load; bad files and unstable steps are refused clearly."""

import glob
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import DEM_HANG_S, sigint_default
from labflux.errors import UserError
from labflux.sim.dem.scene import load_scene, parse_scene

pytestmark = pytest.mark.timeout(DEM_HANG_S)

ROOT = Path(__file__).resolve().parents[1]
SCENES = sorted(glob.glob(str(ROOT / "protocols" / "scenes" / "**" / "*.toml"), recursive=True))

GOOD = """
name = "t"
[grains]
diameter_mm = 2.0
youngs_modulus_pa = 5e7
[container]
box_x_mm = 30
box_y_mm = 30
hole_diameter_mm = 10
[fill]
z_high_mm = 40
[run]
dt_s = 1e-5
duration_s = 0.5
"""


def test_shipped_scenes_load_and_include_the_liggghts_bed():
    names = {load_scene(p).name for p in SCENES}
    assert "liggghts-settled-bed" in names and "liggghts-discharge" in names
    bed = load_scene(ROOT / "protocols" / "scenes" / "liggghts_settled_bed.toml")
    assert bed.resolved_dt() == 5e-6 and bed.run.skin_mm == 0.2


def test_a_lattice_fill_without_its_spacing_gets_the_default_in_the_liggghts_input_too():
    from labflux.sim.dem import liggghts
    from labflux.sim.dem.fill import initial_grains

    text = (ROOT / "protocols" / "scenes" / "liggghts_settled_bed.toml").read_text()
    bed = parse_scene(_toml(text.replace("lattice_spacing_mm = 1.1\n", "")), where="test")
    assert bed.fill.lattice_spacing_mm is None
    a = bed.lattice_spacing_m()  # a packing fraction of 0.35 of the largest grains
    assert a == pytest.approx(bed.d_m * (1 + bed.grains.size_spread) * (3.14159265 / 6 / 0.35) ** (1 / 3))
    assert liggghts._fmt(bed, bed.resolved_dt())["a"] == a
    x, _ = initial_grains(bed)
    assert len(x) > 0


def _toml(text):
    import tomllib

    return tomllib.loads(text)


def _write(tmp_path, text):
    p = tmp_path / "scene.toml"
    p.write_text(text)
    return p


def test_unknown_key_is_named(tmp_path):
    p = _write(tmp_path, GOOD.replace("diameter_mm = 2.0", "diameter_mm = 2.0\ndiamter_mm = 3"))
    with pytest.raises(UserError, match=r"scene.toml.*grains\.diamter_mm"):
        load_scene(p)


def test_out_of_range_value_is_named(tmp_path):
    with pytest.raises(UserError, match=r"grains\.restitution"):
        load_scene(_write(tmp_path, GOOD.replace("youngs_modulus_pa = 5e7", "youngs_modulus_pa = 5e7\nrestitution = 1.5")))


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(UserError, match="not valid TOML"):
        load_scene(_write(tmp_path, "[grains\n"))
    with pytest.raises(UserError, match="cannot read"):
        load_scene(tmp_path / "nope.toml")


def test_unstable_dt_refused_with_the_bound(tmp_path):
    p = _write(tmp_path, GOOD.replace("dt_s = 1e-5", "dt_s = 3e-5"))
    with pytest.raises(UserError, match=r"unstable.*Rayleigh time.*dt_s <= "):
        load_scene(p)


def test_default_dt_is_stable_and_a_whole_fraction_of_the_period():
    data = {
        "grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7},
        "container": {"box_x_mm": 30, "box_y_mm": 30, "hole_diameter_mm": 10},
        "fill": {"z_high_mm": 40},
        "vibration": {"gamma": 4.0, "vmax_m_s": 0.2},
    }
    s = parse_scene(data)
    dt = s.resolved_dt()
    f, _ = s.vibration.resolved()
    n = (1.0 / f) / dt
    assert abs(n - round(n)) < 1e-9
    assert dt <= s.time_scales().limit_dt_s()


def test_vibration_needs_exactly_two_of_its_parameters():
    data = {
        "grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7},
        "container": {"box_x_mm": 30, "box_y_mm": 30},
        "fill": {"z_high_mm": 40},
        "vibration": {"gamma": 4.0},
    }
    with pytest.raises(UserError, match="exactly two"):
        parse_scene(data)


def test_scene_hash_ignores_name_and_threads_only():
    base = parse_scene({"name": "a", "grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7},
                        "container": {"box_x_mm": 30, "box_y_mm": 30}, "fill": {"z_high_mm": 40}})
    renamed = base.model_copy(update={"name": "b", "run": base.run.model_copy(update={"threads": 1})})
    other = base.model_copy(update={"grains": base.grains.model_copy(update={"friction": 0.3})})
    assert base.hash() == renamed.hash() != other.hash()


def test_cli_bad_scene_one_line_exit_2(tmp_path):
    p = _write(tmp_path, GOOD.replace("dt_s = 1e-5", "dt_s = 3e-5"))
    r = subprocess.run([sys.executable, "-m", "labflux.cli", "simulate", str(p)], capture_output=True, text=True, cwd=ROOT,
                       preexec_fn=sigint_default)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "unstable" in r.stderr and "Traceback" not in r.stderr


def test_dem_flux_model_builds_a_stable_scene_and_caches_by_hash(tmp_path):
    from labflux.flux_model import FlowState
    from labflux.sim.dem.model import DemFluxModel
    from labflux.sim.dem.state_scene import scene_for_state

    calls = []

    def fake_run(scene, threads=None):  # records what would be simulated
        calls.append(scene.hash())
        return {"flux_kg_s": 1e-3 * len(calls), "scene_hash": scene.hash()}

    st = FlowState(hole_diameter_m=6.4e-3, grain_diameter_m=0.91e-3, bulk_density_kg_m3=1500.0,
                   frequency_hz=50.0, gamma=4.0, bed_layers=50)
    scene = scene_for_state(st)
    assert scene.container.box_x_mm >= max(2.5 * 6.4, 26 * 0.91)
    assert scene.grains.youngs_modulus_pa >= 5e7 * 0.91 / 2  # the calibration's E/d, or stiffer
    assert scene.resolved_dt() <= scene.time_scales().limit_dt_s()
    m = DemFluxModel(cache=tmp_path, runner=fake_run)
    a = m.mean_flux_kg_s(st)
    assert m.mean_flux_kg_s(st) == a and len(calls) == 1  # the second call reads the cache
    # a fresh instance (a new campaign) on the same cache computes nothing
    m2 = DemFluxModel(cache=tmp_path, runner=fake_run)
    assert m2.mean_flux_kg_s(st) == a and m2.computed == 0
    # another point is a new scene
    m2.mean_flux_kg_s(FlowState(6.4e-3, 0.91e-3, 1500.0, 60.0, 4.0, 50))
    assert len(calls) == 2
    # a hole below the empty annulus cannot flow: no simulation at all
    assert m2.mean_flux_kg_s(FlowState(1.0e-3, 0.91e-3, 1500.0, 0.0, 0.0, 50)) == 0.0 and len(calls) == 2


def test_high_frequency_scenes_are_stiffer():
    from labflux.flux_model import FlowState
    from labflux.sim.dem.state_scene import scene_for_state

    low = scene_for_state(FlowState(6.4e-3, 0.91e-3, 1500.0, 20.0, 4.0, 30))
    high = scene_for_state(FlowState(6.4e-3, 0.91e-3, 1500.0, 400.0, 1.25, 30))
    assert high.grains.youngs_modulus_pa > 5 * low.grains.youngs_modulus_pa
    assert high.resolved_dt() < low.resolved_dt()


def test_sim_rig_config_selects_the_dem_model(tmp_path):
    from labflux.sim.config import SimRigConfig
    from labflux.sim.dem.model import DemFluxModel
    from labflux.sim.rig import make_flux_model

    m = make_flux_model(SimRigConfig(flux_model="dem"))
    assert isinstance(m, DemFluxModel) and m.name == "dem"
    assert DemFluxModel.from_rig_config(type("C", (), {"dem": {"friction": 0.3, "cache_dir": str(tmp_path)}})()).params.friction == 0.3


def test_cylinder_container_is_validated_and_holds_its_grains(tmp_path, monkeypatch):
    import numpy as np

    from labflux.sim.dem import runner

    monkeypatch.setenv("LABFLUX_DEM_CACHE", str(tmp_path))
    base = {"grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7},
            "fill": {"method": "random", "z_high_mm": 30, "count": 300},
            "run": {"dt_s": 1e-5, "settle_s": 0.03}}
    with pytest.raises(UserError, match="two grain diameters"):
        parse_scene({**base, "container": {"box_x_mm": 20, "box_y_mm": 20, "lateral": "cylinder", "cylinder_diameter_mm": 19}})
    with pytest.raises(UserError, match="needs cylinder_diameter_mm"):
        parse_scene({**base, "container": {"box_x_mm": 20, "box_y_mm": 20, "lateral": "cylinder"}})
    sc = parse_scene({**base, "container": {"box_x_mm": 24, "box_y_mm": 24, "lateral": "cylinder", "cylinder_diameter_mm": 18}})
    eng, _, _ = runner.settled_engine(sc, threads=1)
    r = np.hypot(eng.x[:, 0] - 12e-3, eng.x[:, 1] - 12e-3)
    assert len(eng.x) > 50 and np.all(r < 9e-3)  # the fill keeps the lattice/random sites inside


def test_dem_model_reports_progress_while_a_scene_computes(tmp_path):
    """`labflux run` on the DEM shows a line per chunk (error, target, time left), then clears it."""
    from types import SimpleNamespace

    from labflux.flux_model import FlowState
    from labflux.sim.dem.model import DemFluxModel
    from labflux.sim.dem.progress import SceneProgressLine
    from labflux.sim.dem.state_scene import scene_for_state

    lines = []

    def fake_run(scene, threads=None, progress=None, settle_progress=None):
        settle_progress(0.15, 0.3)
        for t, err in ((0.1, 0.08), (0.2, 0.04)):  # two chunks: the error halves
            progress(SimpleNamespace(t=t), SimpleNamespace(counted=100, relative_error=err, rate_per_s=5000.0,
                                                           window_s=t))
        return {"flux_kg_s": 4.9e-3, "scene_hash": scene.hash()}

    st = FlowState(6.4e-3, 0.91e-3, 1500.0, 0.0, 0.0, 30)
    m = DemFluxModel(cache=tmp_path, runner=fake_run)
    m.on_progress = lines.append
    assert m.mean_flux_kg_s(st) == 4.9e-3
    assert lines[0].startswith("DEM: simulating") and lines[-1] == ""
    assert "settling the bed, 0.15 of 0.30 s" in lines[1]
    assert "error 4.0 % (target 2.0 %)" in lines[3] and "left" in lines[3]
    # cached: no scene, no line
    lines.clear()
    m.mean_flux_kg_s(st)
    assert lines == []

    # time left: 1 s of wall per 0.1 s simulated; 4 % → 2 % needs 3 × the 0.2 s window more
    scene = scene_for_state(st)
    clock = iter([0.0, 10.0, 11.0]).__next__
    line = SceneProgressLine(scene, lines.append, clock=clock)
    line(SimpleNamespace(t=0.1), SimpleNamespace(counted=10, relative_error=0.08, rate_per_s=5e3, window_s=0.1))
    line(SimpleNamespace(t=0.2), SimpleNamespace(counted=20, relative_error=0.04, rate_per_s=5e3, window_s=0.2))
    assert "about 6 s left" in lines[-1], lines[-1]


def test_rich_progress_shows_and_clears_a_status_line():
    import io

    from rich.console import Console

    from labflux.running.progress import RichProgress

    class _Plan:
        n_acquisitions, points, steps, duration_s = 1, [], [], 123.5
        protocol = type("P", (), {"acquisition_s": 120.0, "repeats": 1})

    buf = io.StringIO()
    p = RichProgress(Console(file=buf, force_terminal=True, width=120))
    p.start(_Plan())
    p.status("DEM demo-scene: 0.40 s simulated")
    p._progress.refresh()
    shown = p._progress.tasks[0].description
    p.status("")
    p._progress.refresh()
    cleared = p._progress.tasks[0].description
    p.stop()
    out = buf.getvalue()
    assert "DEM demo-scene: 0.40 s simulated" in out and "DEM demo-scene" in shown
    assert "DEM" not in cleared and "\n" not in cleared  # the second line is gone from the bar


SNAP = """
name = "snaps"
[grains]
diameter_mm = 2.0
youngs_modulus_pa = 5e7
friction = 0.0
[container]
box_x_mm = 12
box_y_mm = 12
hole_diameter_mm = 0
[fill]
z_high_mm = 20
count = 40
[run]
dt_s = 1e-5
duration_s = 0.02
[vibration]
frequency_hz = 50
gamma = 2
[observe]
snapshots_every_s = 0.005
"""


@pytest.mark.timeout(DEM_HANG_S)
def test_simulate_writes_snapshots_to_disk_in_the_lab_frame(tmp_path):
    import json

    import pandas as pd

    p = _write(tmp_path, SNAP)
    out = tmp_path / "out"
    env = {**__import__("os").environ, "LABFLUX_DEM_CACHE": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-m", "labflux.cli", "simulate", str(p), "--threads", "1", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=DEM_HANG_S - 60, preexec_fn=sigint_default)
    assert r.returncode == 0, r.stderr
    files = sorted(out.glob("snapshot_*.parquet"))
    res = json.loads((out / "result.json").read_text())
    times = res["observables"]["snapshot_times_s"]
    assert len(files) == res["observables"]["snapshots"] == len(times) >= 4  # every 5 ms of a 20 ms run
    assert all(0.0049 < b - a < 0.0051 for a, b in zip(times, times[1:]))
    assert f"snapshots: {len(files)}" in r.stdout
    frames = [pd.read_parquet(f) for f in files]
    assert all(len(f) == 40 for f in frames)
    assert [round(f["t_s"].iloc[0], 4) for f in frames] == [round(t, 4) for t in res["observables"]["snapshot_times_s"]]
    assert not any(f.isna().any().any() for f in frames)
    # lab frame: the floor is at A sin ωt; no grain centre is below it by more than an overlap
    import math

    a = 2 * 9.81 / (2 * math.pi * 50) ** 2
    for f in frames:
        floor = a * math.sin(2 * math.pi * 50 * f["t_s"].iloc[0])
        assert (f["z_m"] - floor).min() > 0.5e-3 - 1e-4
    assert not list(out.glob("*.part"))


def test_simulate_without_out_says_snapshots_are_not_kept(tmp_path):
    p = _write(tmp_path, SNAP.replace("duration_s = 0.02", "duration_s = 0.001"))
    env = {**__import__("os").environ, "LABFLUX_DEM_CACHE": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-m", "labflux.cli", "simulate", str(p), "--threads", "1", "--quiet"],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=DEM_HANG_S - 60, preexec_fn=sigint_default)
    assert r.returncode == 0, r.stderr
    assert "only their count is kept unless --out DIR" in r.stderr
    first = r.stdout.splitlines()[0]  # the scene's first line says its threads and why
    assert first.startswith("scene ") and "1 thread (as asked; numba omp, threads passive at barriers)" in first


def test_a_run_folder_records_the_dem_scenes_it_used(tmp_path):
    """The manifest lists every DEM scene a run used, and their results are copied into the
    folder, merged over a resume; a cache gone later does not lose them."""
    import json

    from labflux.backends.sim import record_dem_scenes
    from labflux.flux_model import FlowState
    from labflux.sim.dem.model import DemFluxModel
    from labflux.store import RunStore

    def fake_run(scene, threads=None):
        return {"flux_kg_s": 4.2e-3, "scene_hash": scene.hash()}

    store = RunStore.create(tmp_path / "runs", "demo", {"status": "running"})
    m = DemFluxModel(cache=tmp_path / "cache", runner=fake_run)
    m.mean_flux_kg_s(FlowState(6.4e-3, 0.91e-3, 1500.0, 0.0, 0.0, 30))
    record_dem_scenes(store, m)
    m2 = DemFluxModel(cache=tmp_path / "cache", runner=fake_run)  # the resumed run
    m2.mean_flux_kg_s(FlowState(6.4e-3, 0.91e-3, 1500.0, 60.0, 4.0, 30))
    record_dem_scenes(store, m2)
    listed = store.read_manifest()["dem_scenes"]
    assert len(listed) == 2 and all(d["result"] for d in listed)
    for d in listed:
        assert json.loads((store.run_dir / d["result"]).read_text())["scene_hash"] == d["scene_hash"]


def test_settle_reports_its_progress_and_ends_where_one_pass_ends(tmp_path, monkeypatch):
    from labflux.sim.dem.runner import settled_engine

    monkeypatch.setenv("LABFLUX_DEM_CACHE", str(tmp_path))
    scene = parse_scene({"name": "s", "grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7, "friction": 0.0},
                         "container": {"box_x_mm": 12, "box_y_mm": 12}, "fill": {"z_high_mm": 20, "count": 30},
                         "run": {"dt_s": 1e-5, "settle_s": 0.2, "duration_s": 0.01}})
    seen = []
    chunked, _, _ = settled_engine(scene, threads=1, use_cache=False, progress=lambda t, total: seen.append((t, total)))
    whole, _, _ = settled_engine(scene, threads=1, use_cache=False)
    assert len(seen) == 4 and abs(seen[-1][0] - 0.2) < 1e-9 and all(tot == 0.2 for _, tot in seen)
    assert abs(chunked.x - whole.x).max() < 1e-12  # chunks are the same steps as one pass


@pytest.mark.timeout(DEM_HANG_S)
def test_bench_throughput_prints_its_table_without_liggghts(tmp_path):
    """A machine without LIGGGHTS (or --no-liggghts) gets labflux's figures and a '-' beside them."""
    import os

    text = (ROOT / "protocols" / "scenes" / "liggghts_settled_bed.toml").read_text()
    text = text.replace("box_x_mm = 20.9", "box_x_mm = 6.6").replace("box_y_mm = 20.9", "box_y_mm = 6.6")
    text = text.replace("z_high_mm = 50.0", "z_high_mm = 5.0").replace("settle_s = 0.125", "settle_s = 0.001")
    p = _write(tmp_path, text)
    env = {**os.environ, "LABFLUX_DEM_CACHE": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-m", "labflux.cli", "bench", "dem", "throughput", "--scene", str(p),
                        "--threads", "1", "--steps", "100", "--repeats", "1", "--no-liggghts"],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=DEM_HANG_S - 60, preexec_fn=sigint_default)
    assert r.returncode == 0, r.stderr
    row = [line for line in r.stdout.splitlines() if line.strip().startswith("1 ")]
    assert len(row) == 1 and row[0].split()[2] == "-"
    assert float(row[0].split()[1]) > 0  # particle-steps per second
    # --busy 1: the default threads against one thread with a CPU-bound process beside them
    r = subprocess.run([sys.executable, "-m", "labflux.cli", "bench", "dem", "throughput", "--scene", str(p),
                        "--busy", "1", "--steps", "100", "--repeats", "1", "--json"],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=DEM_HANG_S - 60, preexec_fn=sigint_default)
    assert r.returncode == 0, r.stderr
    out = __import__("json").loads(r.stdout)
    assert out["busy"] == 1 and set(out["by_variant"]) == {"default", "1 thread", f"all {out['cores']} cores"}
    assert out["default_over_one"] > 0 and len(out["default_threads"]) == 1


@pytest.mark.timeout(DEM_HANG_S)
def test_bench_throughput_busy_gives_the_cpu_time_a_step_with_and_without_the_busy_processes(tmp_path):
    """Issue 34: the CPU time a step takes on one thread beside N busy processes must be within
    1.3x of the quiet figure; `bench dem throughput --busy N` measures both, alternately, and
    says their ratio (the median of the per-round ratios)."""
    import json
    import os

    text = (ROOT / "protocols" / "scenes" / "liggghts_settled_bed.toml").read_text()
    text = text.replace("box_x_mm = 20.9", "box_x_mm = 6.6").replace("box_y_mm = 20.9", "box_y_mm = 6.6")
    text = text.replace("z_high_mm = 50.0", "z_high_mm = 5.0").replace("settle_s = 0.125", "settle_s = 0.001")
    p = _write(tmp_path, text)
    env = {**os.environ, "LABFLUX_DEM_CACHE": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "labflux.cli", "bench", "dem", "throughput", "--scene", str(p), "--busy", "1",
           "--steps", "100", "--repeats", "2"]
    r = subprocess.run([*cmd, "--json"], capture_output=True, text=True, cwd=ROOT, env=env, timeout=DEM_HANG_S - 60,
                       preexec_fn=sigint_default)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    quiet, busy = out["cpu_s_per_step_quiet"], out["cpu_s_per_step_busy"]
    assert quiet > 0 and busy > 0 and out["cpu_busy_over_quiet"] > 0
    assert "ms without them" in r.stderr and "ms beside them" in r.stderr  # each round's pair, as it runs
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=DEM_HANG_S - 60,
                       preexec_fn=sigint_default)
    assert r.returncode == 0, r.stderr
    assert "CPU time a step on 1 thread:" in r.stdout and "target <= 1.3" in r.stdout


@pytest.mark.timeout(DEM_HANG_S)
def test_simulate_with_cache_computes_a_scene_once_and_answers_again_from_the_cache(tmp_path, monkeypatch, capsys):
    # issue 31: `labflux simulate SCENE --cache DIR` computed the same scene again (244 s, then 224 s)
    from labflux.cli import main
    from labflux.sim.dem import runner

    monkeypatch.setenv("LABFLUX_DEM_CACHE", str(tmp_path / "beds"))
    p = _write(tmp_path, SNAP.replace("duration_s = 0.02", "duration_s = 0.002").replace("snapshots_every_s = 0.005",
                                                                                         "snapshots_every_s = 0"))
    computed = []
    real_run_scene = runner.run_scene

    def counted(scene, **kw):  # the engine, counted
        computed.append(scene.hash())
        return real_run_scene(scene, **kw)

    monkeypatch.setattr(runner, "run_scene", counted)
    cache = tmp_path / "results"
    argv = ["simulate", str(p), "--threads", "1", "--quiet", "--cache", str(cache)]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert len(computed) == 1 and (cache / f"{computed[0]}.json").exists()
    assert main(argv) == 0
    again = capsys.readouterr().out
    assert len(computed) == 1, "the second run computed the scene again"
    assert f"[{computed[0]}]: from the result cache ({cache / (computed[0] + '.json')}): not computed again" in again
    phi = [line for line in first.splitlines() if "settled packing fraction" in line]
    assert phi and phi[0] in again  # the same result, said the same way
    assert main([*argv, "--no-cache"]) == 0 and len(computed) == 2  # asked to compute again: it does
    capsys.readouterr()
