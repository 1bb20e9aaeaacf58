"""Wiring at the level of a run: the invariants a user relies on, checked on a whole short run
rather than inside one part (each part has its own tests; the bugs that passed the suite were in
the wiring between them).

On the simulated rig: every repeat's stated error at or above the grain-count limit, the bed's
depth in every repeat and the analysis correcting for it, the journal, the m(t) files and the
summary telling the same story, ``--notify`` told once per end state (complete, failed,
interrupted). On the emulated bench: the m(t) files and the journal fsynced, and a fault's trail
(the abandoned attempt kept and journaled with the output confirmed off, the redo, the log).
"""

from __future__ import annotations

import ast
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import labflux
from conftest import ROOT, SMALL_PROTOCOL, popen_labflux, record_fsyncs, run_labflux
from labflux import physics
from labflux.bench.faults import PROTOCOL as BENCH_PROTOCOL

pytestmark = pytest.mark.timeout(120)


def _events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]


def _acquired(events) -> list[dict]:
    return [e for e in events if e["event"] == "step_done" and e.get("kind") == "acquire"]


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("protocol") / "small.toml"
    path.write_text(SMALL_PROTOCOL)
    return labflux.run(labflux.load_protocol(path), out=tmp_path_factory.mktemp("runs"), progress=False)


# -- a simulated run ------------------------------------------------------------------------------

def test_each_journaled_repeat_is_its_m_t_file_with_the_same_fit_and_an_honest_error(sim_run):
    events = _events(sim_run.path)
    done = _acquired(events)
    assert sorted((e["point"], e["repeat"]) for e in done) == [(p, r) for p in range(3) for r in range(3)]
    for e in done:
        assert (sim_run.path / "data" / f"{e['file']}.parquet").is_file()
        assert (sim_run.path / "data" / f"{e['file']}.csv").is_file()
        mt = sim_run.mt(e["point"], e["repeat"])
        meta = mt.attrs["labflux"]
        for key in ("flux_kg_s", "flux_stderr_kg_s", "flux_random_walk_kg2_s", "bed_start_kg", "bed_end_kg"):
            assert meta[key] == e[key], key
        assert len(mt) == e["n_samples"] and mt["t_s"].iloc[-1] <= meta["acquisition_s"]
        grain_kg = physics.grain_mass_kg(meta["grain_diameter_m"], meta["particle_density_kg_m3"])
        limit = math.sqrt(e["flux_kg_s"] * grain_kg / (meta["acquisition_s"] - meta["transient_s"]))
        assert e["flux_stderr_kg_s"] >= limit > 0
        assert (e["gamma_measured"] is None) == (not meta["vibrated"])


def test_the_summary_is_the_journal_s_repeats(sim_run):
    done = _acquired(_events(sim_run.path))
    rows = sim_run.points
    assert [r["point"] for r in rows] == [0, 1, 2] and sim_run.manifest["n_points"] == 3
    for row in rows:
        mine = [e for e in done if e["point"] == row["point"]]
        flux = np.array([e["flux_kg_s"] for e in mine])
        assert row["n_repeats"] == len(mine) == 3
        assert row["flux_kg_s"] == pytest.approx(flux.mean(), rel=1e-12)
        assert row["flux_std_kg_s"] == pytest.approx(flux.std(ddof=1), rel=1e-9)
        assert row["flux_sem_kg_s"] == pytest.approx(flux.std(ddof=1) / math.sqrt(3), rel=1e-9)
        assert flux.min() <= row["flux_weighted_kg_s"] <= flux.max()
        assert row["first_start_utc"] == min(e["start_utc"] for e in mine)
        assert row["last_start_utc"] == max(e["start_utc"] for e in mine)
        if row["vibrated"]:
            assert row["gamma_measured"] == pytest.approx(np.mean([e["gamma_measured"] for e in mine]), rel=1e-12)
            assert row["gamma_measured"] == pytest.approx(row["gamma"], rel=0.01)
        else:
            assert math.isnan(row["gamma_measured"])


def test_every_repeat_has_the_bed_s_depth_and_the_analysis_corrects_for_it(sim_run):
    done = _acquired(_events(sim_run.path))
    layer_kg = {e["bed_start_kg"] / e["bed_start_layers"] for e in done}
    assert max(layer_kg) == pytest.approx(min(layer_kg), rel=1e-9)  # one vessel, one grain: one layer mass
    for e in done:
        drained = e["bed_start_kg"] - e["bed_end_kg"]
        assert drained == pytest.approx(e["flux_kg_s"] * e["n_samples"] / 10.0, rel=0.1)  # 10 lines/s
        assert 20 <= e["bed_end_layers"] < e["bed_start_layers"] <= 90  # inside the depths data may be taken at
    for row in sim_run.points:
        mine = [e for e in done if e["point"] == row["point"]]
        assert row["bed_kg_mean"] == pytest.approx(np.mean([(e["bed_start_kg"] + e["bed_end_kg"]) / 2 for e in mine]))
        assert row["bed_layers_mean"] == pytest.approx(
            np.mean([(e["bed_start_layers"] + e["bed_end_layers"]) / 2 for e in mine]))
    correction = sim_run.analyze()["depth_correction"]
    assert correction["n_points"] == 3 and 0 < correction["min"] <= correction["max"]


NOTIFY_SCRIPT = """import sys
with open(sys.argv[1], "a") as fh:
    fh.write(" ".join(sys.argv[2:]) + "\\n")
"""


def _notify(tmp_path) -> tuple[str, Path]:
    script = tmp_path / "notify.py"
    script.write_text(NOTIFY_SCRIPT)
    told = tmp_path / "told.txt"
    return f"{sys.executable} {script} {told}", told


def _only(out: Path) -> Path:
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    return run


@pytest.mark.parametrize("end", ["complete", "failed"])
def test_notify_is_told_once_how_the_run_ended(tmp_path, write_protocol, end):
    command, told = _notify(tmp_path)
    rig = tmp_path / "rig.toml"
    rig.write_text("[sim_shaker]\nsensor_mismatch_fraction = 0.2\n" if end == "failed" else "")
    res = run_labflux("run", write_protocol(SMALL_PROTOCOL), "--rig", rig, "--out", tmp_path / "runs", "--quiet",
                      "--repeats", "1", "--notify", command)
    assert res.returncode == (0 if end == "complete" else 3), res.stderr
    run = _only(tmp_path / "runs")
    assert told.read_text().splitlines() == [f"{run} {end}"]
    assert labflux.open_run(run).status == end


def test_notify_is_told_once_when_the_run_is_interrupted(tmp_path, write_protocol):
    command, told = _notify(tmp_path)
    out = tmp_path / "runs"
    proc = popen_labflux("run", write_protocol(SMALL_PROTOCOL), "--out", out, "--quiet", "--speed", "100",
                         "--notify", command, stdout=open(os.devnull, "w"), stderr=open(tmp_path / "err.txt", "w"))
    try:
        deadline = time.monotonic() + 60  # a deadline on the run's progress (its journal), not a timing
        while time.monotonic() < deadline and proc.poll() is None:
            runs = [p for p in out.iterdir() if p.is_dir()] if out.exists() else []
            if runs and (runs[0] / "journal.jsonl").exists() and len(_acquired(_events(runs[0]))) >= 4:
                break
            time.sleep(0.02)
        assert proc.poll() is None, (tmp_path / "err.txt").read_text()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130, (tmp_path / "err.txt").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    run = _only(out)
    assert told.read_text().splitlines() == [f"{run} interrupted"]
    assert labflux.open_run(run).status == "interrupted"


# -- the emulated bench -------------------------------------------------------------------------------



@pytest.fixture
def bench():
    from labflux.sim.emulated_rig import EmulatedRig

    emu = EmulatedRig(time_scale=25.0, seed=4)  # 250 balance lines a second: stamps hold on a busy machine
    yield emu
    emu.close()




@pytest.mark.timeout(120)
def test_a_bench_run_with_a_dropped_balance_fsyncs_its_files_and_leaves_the_fault_s_trail(bench, tmp_path, monkeypatch):
    """Over the emulators: the balance's port goes away in the second acquisition and comes
    back. Every finished repeat's two m(t) files and the journal's records of the fault reach the
    disk; the abandoned attempt is kept and journaled with the fault, the redo and the output
    confirmed off; the run completes with every repeat once; the log has the fault."""
    proto = tmp_path / "bench.toml"
    proto.write_text(BENCH_PROTOCOL)  # the faults bench's own
    rig = bench.write_rig(tmp_path / "rig.toml")

    def drop_in_the_second_acquisition():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and bench.balance.commands.count("SIR") < 2:
            time.sleep(0.01)
        bench.clock.sleep(2.0)
        bench.start_fault("balance-drop", 5.0)
        bench.clock.sleep(5.0)
        bench.end_fault("balance-drop")

    synced = record_fsyncs(monkeypatch)
    threading.Thread(target=drop_in_the_second_acquisition, daemon=True).start()
    run = labflux.run(labflux.load_protocol(proto), backend="hardware", rig=rig, out=tmp_path / "runs", progress=False)
    assert run.status == "complete" and not bench.generator.state.output
    events = _events(run.path)
    done = sorted((e["point"], e["repeat"]) for e in _acquired(events))
    assert done == [(0, 0), (0, 1), (1, 0), (1, 1)]  # each finished repeat once
    data = [p for p in synced if "/data/" in p]
    for e in _acquired(events):
        assert any(p.endswith(f"{e['file']}.csv.part") for p in data), (e["file"], data)
        assert any(p.endswith(f"{e['file']}.parquet.tmp") for p in data), (e["file"], data)
    abandoned = [e for e in events if e["event"] == "repeat_abandoned"]
    assert abandoned and all(e["recovery"] == "redo" and e["shaker_state"] == "off" for e in abandoned)
    assert all(e["fault"].startswith("Link") for e in abandoned), [e["fault"] for e in abandoned]  # a lost link
    for e in abandoned:
        assert e["part_file"] and (run.path / "data" / e["part_file"]).exists()
    journal_syncs = [p for p in synced if p.endswith("journal.jsonl")]
    assert len(journal_syncs) >= len(abandoned) + 1  # each abandoned attempt and the end, at least
    log_lines = (run.path / "run.log").read_text().splitlines()
    for e in abandoned:  # the fault and what was done about it, in the log a person reads
        said = [line for line in log_lines if f"point {e['point']} repeat {e['repeat']} abandoned" in line]
        assert said and " WARNING " in said[0] and e["fault"].split(":")[0] in said[0] and "redo" in said[0]
    assert (run.summary["n_repeats"] == 2).all()


# -- every child a test starts gets SIGINT at its default -------------------------------------------

def test_every_subprocess_a_test_starts_goes_through_the_sigint_helper():
    """``conftest.sigint_default`` (or ``popen``/``run_child``/``run_labflux``) for every child:
    a ``subprocess.run``/``Popen`` call in a test file without ``preexec_fn`` inherits pytest's
    SIGINT, ignored under a background job, and its Ctrl-C test then fails there."""
    bare = []
    for path in sorted((ROOT / "tests").glob("test_*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "subprocess"
                    and node.func.attr in ("run", "Popen", "call", "check_call", "check_output")
                    and not any(k.arg == "preexec_fn" for k in node.keywords)):
                bare.append(f"{path.name}:{node.lineno}")
    assert bare == []
