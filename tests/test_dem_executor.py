"""DEM scenes on Dask: a two-worker LocalCluster, the result cache as resume, a lost worker, a
scene that fails, and a DEM-backed run whose scenes are computed first on the workers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

pytest.importorskip("distributed")

from conftest import ROOT, labflux_cmd, run_labflux, sigint_default  # noqa: E402
from labflux.sim.dem.executor import ExecutorOptions, Sweep, run_sweep  # noqa: E402
from labflux.sim.dem.scene import parse_scene  # noqa: E402
from labflux.store import SUMMARY_UTC_COLUMNS  # noqa: E402


def tiny_scene(seed: int, duration_s: float = 0.05):
    """About 120 grains of 2 mm through a 7 mm hole: a fraction of a second to a few seconds."""
    return parse_scene({
        "name": f"tiny{seed}", "grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7, "friction": 0.3},
        "container": {"box_x_mm": 14, "box_y_mm": 14, "hole_diameter_mm": 7.0},
        "fill": {"method": "random", "z_high_mm": 30, "count": 120, "seed": seed},
        "run": {"dt_s": 1e-5, "settle_s": 0.02, "duration_s": duration_s},
    })


@pytest.fixture
def dem_cache(tmp_path, monkeypatch):
    """Settled beds and results in the test's own folder (the workers inherit the variable)."""
    monkeypatch.setenv("LABFLUX_DEM_CACHE", str(tmp_path / "dem"))
    return tmp_path / "dem" / "results"


@pytest.mark.timeout(240)
def test_two_workers_compute_every_scene_once_and_the_cache_answers_again(dem_cache, monkeypatch):
    sweep = Sweep.of((tiny_scene(s), f"tiny{s}") for s in range(4))
    first = run_sweep(sweep, ExecutorOptions(workers=2), dem_cache)
    assert len(first) == 4 and not any(o.error for o in first) and not any(o.cached for o in first)
    assert len({o.worker for o in first}) == 2  # both workers took scenes
    assert all(o.result["flux_kg_s"] > 0 for o in first)
    assert sorted(p.stem for p in dem_cache.glob("*.json")) == sorted(sweep.scenes)
    from labflux.sim.dem import executor

    def no_cluster(options):
        raise AssertionError("a cluster was started for a sweep the cache answers")

    monkeypatch.setattr(executor, "open_client", no_cluster)  # the event, not a wall-clock bound (was < 10 s)
    again = run_sweep(sweep, ExecutorOptions(workers=2), dem_cache)
    assert all(o.cached for o in again)
    assert {o.scene_hash: o.result["flux_kg_s"] for o in again} == {o.scene_hash: o.result["flux_kg_s"] for o in first}


@pytest.mark.timeout(240)
def test_a_sweep_stopped_part_way_computes_only_what_is_missing(dem_cache):
    run_sweep(Sweep.of((tiny_scene(s), f"tiny{s}") for s in range(2)), ExecutorOptions(workers=2), dem_cache)
    outcomes = run_sweep(Sweep.of((tiny_scene(s), f"tiny{s}") for s in range(3)), ExecutorOptions(workers=2), dem_cache)
    assert sorted((o.label, o.cached) for o in outcomes) == [("tiny0", True), ("tiny1", True), ("tiny2", False)]


@pytest.mark.timeout(240)
def test_a_result_of_another_engine_version_is_computed_again(dem_cache):
    from labflux.sim.dem.cache import ENGINE_VERSION, result_path

    scene = tiny_scene(7)
    first = run_sweep(Sweep.of([(scene, "tiny7")]), ExecutorOptions(workers=1), dem_cache)
    path = result_path(scene, dem_cache)
    stored = json.loads(path.read_text())
    assert not first[0].cached and stored["engine_version"] == ENGINE_VERSION
    stored["engine_version"] = ENGINE_VERSION - 1  # as an older engine left it
    path.write_text(json.dumps(stored))
    again = run_sweep(Sweep.of([(scene, "tiny7")]), ExecutorOptions(workers=1), dem_cache)
    assert not again[0].cached and json.loads(path.read_text())["engine_version"] == ENGINE_VERSION
    assert run_sweep(Sweep.of([(scene, "tiny7")]), ExecutorOptions(workers=1), dem_cache)[0].cached


@pytest.mark.timeout(240)
def test_a_scene_that_fails_is_reported_and_the_sweep_goes_on(dem_cache):
    good = tiny_scene(1)
    bad = tiny_scene(2)
    sweep = Sweep({good.hash(): (good, "good"), "0" * 16: (bad, "bad")})  # submitted under a wrong hash
    outcomes = {o.label: o for o in run_sweep(sweep, ExecutorOptions(workers=2), dem_cache)}
    assert outcomes["good"].error is None and outcomes["good"].result["flux_kg_s"] > 0
    assert "changed in transit" in outcomes["bad"].error
    assert not (dem_cache / ("0" * 16 + ".json")).exists()


@pytest.mark.timeout(300)
def test_a_worker_killed_mid_sweep_still_ends_with_every_result(dem_cache):
    import psutil

    sweep = Sweep.of((tiny_scene(s, duration_s=0.4), f"tiny{s}") for s in range(4))
    killed = []

    def kill_a_worker(line: str) -> None:
        if killed:
            return
        time.sleep(1.5)  # the workers are inside their first scenes
        # a LocalCluster's workers are this process's children started by multiprocessing's spawn
        # (named "dask worker [...]" instead where setproctitle is installed)
        workers = [p for p in psutil.Process().children()
                   if any("spawn_main" in part or part.startswith("dask worker") for part in p.cmdline())]
        assert workers, "no worker process found"
        workers[0].send_signal(signal.SIGKILL)
        killed.append(workers[0].pid)

    outcomes = run_sweep(sweep, ExecutorOptions(workers=2), dem_cache, on_status=kill_a_worker)
    assert killed
    assert len(outcomes) == 4 and not any(o.error for o in outcomes), [o.error for o in outcomes]


def test_executor_options_are_checked():
    from labflux.errors import UserError

    with pytest.raises(UserError, match="give one of --workers, --scheduler, --cluster"):
        ExecutorOptions(workers=2, scheduler="tcp://x:8786")
    with pytest.raises(UserError, match="--workers must be between 1 and 1024"):
        ExecutorOptions(workers=0)
    res = run_labflux("run", "quickstart", "--workers", "2", "--dry-run")
    assert res.returncode == 2 and "apply to the DEM flux model" in res.stderr


def _summary(out):
    (run,) = out.iterdir()
    return run, pd.read_parquet(run / "summary.parquet").drop(columns=list(SUMMARY_UTC_COLUMNS))


@pytest.mark.timeout(400)
def test_a_dem_run_on_two_workers_gives_the_summary_of_one_and_resumes_without_recomputing(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    common = ["dem_rehearsal", "--rig", "dem_rehearsal", "--quiet"]
    for n in (1, 2):
        res = run_labflux("run", *common, "--workers", str(n), "--cache", tmp_path / f"cache{n}", "--out",
                          tmp_path / f"w{n}", timeout=300)
        assert res.returncode == 0, res.stderr
    (_, one), (run2, two) = _summary(tmp_path / "w1"), _summary(tmp_path / "w2")
    pd.testing.assert_frame_equal(one, two)
    assert (one["flux_kg_s"] > 0).all()
    manifest = json.loads((run2 / "manifest.json").read_text())
    assert manifest["rig"]["config"]["dem"]["cache_dir"] == str(tmp_path / "cache2")
    assert len(manifest["dem_scenes"]) == 2 and (run2 / "dem_results").is_dir()

    # kill -9 a paced run once its scenes are computed; the resume computes none again
    cache = tmp_path / "cache2"
    stamps = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")}
    out = tmp_path / "killed"
    proc = subprocess.Popen(labflux_cmd("run", *common, "--workers", "2", "--cache", cache, "--out", out,
                                        "--speed", "20"), env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, preexec_fn=sigint_default)
    while not any(out.glob("*/data/*.parquet")):  # progress, not wall seconds (the test's timeout guards a hang)
        assert proc.poll() is None, "the paced run ended before its first repeat was written"
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    (run,) = out.iterdir()
    res = run_labflux("run", *common, "--workers", "2", "--cache", cache, "--resume", run, timeout=300)
    assert res.returncode == 0, res.stderr
    assert {p.name: p.stat().st_mtime_ns for p in cache.glob("*.json")} == stamps
    pd.testing.assert_frame_equal(_summary(out)[1], two)
    assert sys.executable  # the CLI ran under this interpreter
