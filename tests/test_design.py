"""The adaptive v_max design (``vmax_adaptive``, ``protocols/alpha_adaptive.toml``): α to its
target within the budget on the simulated rig, the plateau kept out of α's fit, a spent budget,
resume after an interruption, and the protocol's bad inputs."""

import json
import math

import pandas as pd
import pytest

from labflux import physics
from labflux.cli import main as labflux_main
from labflux.protocol.labtime import OPERATOR_STEP_S
from labflux.protocol.plan import make_plan
from labflux.protocol.spec import load_protocol
from labflux.running.manifest import new_manifest
from labflux.running.runner import Runner
from labflux.sim.rig import build_sim_rig
from labflux.store import RunStore

ADAPTIVE = """
name = "adaptive"
seed = 11
acquisition_s = 60

[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91

[[sweep]]
kind = "vmax_adaptive"
gammas = [4.0, 6.0]
vmax_m_s = {{ start = 0.05, stop = 0.6 }}
alpha_rel_error = {target}
max_lab_hours = {hours}
"""
MODEL_ALPHA = float(physics.alpha_for_grain(0.91e-3))


def _only_run(out):
    (run,) = list(out.iterdir())
    return run


def _events(run, kind):
    return [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()
            if json.loads(line)["event"] == kind]


@pytest.mark.timeout(120)
def test_the_shipped_adaptive_protocol_reaches_alpha_to_one_percent_and_analyze_reports_it(tmp_path):
    assert labflux_main(["run", "alpha_adaptive", "--out", str(tmp_path / "runs"), "--quiet"]) == 0
    run = _only_run(tmp_path / "runs")
    manifest = json.loads((run / "manifest.json").read_text())
    (outcome,) = manifest["design"]
    assert "target 1 %" in outcome["reason"] and "budget" not in outcome["reason"]
    assert manifest["estimated_lab_s"] <= 4 * 3600
    # the plateau: the 0.6 m/s point flows at s/d ≥ 0.4 and is kept out of α's fit
    summary = pd.read_csv(run / "summary.csv")
    fast = int(summary.loc[summary["vmax_m_s"].sub(0.6).abs() < 1e-9, "point"].iloc[0])
    assert fast in outcome["plateau_points"] and fast not in outcome["fit_points"]
    assert outcome["plateau_gap_ratio"] >= 0.4
    # every point the design chose itself lies below the plateau Eqn 5 predicts
    chosen = [p for e in _events(run, "designed") if e["action"] == "new_point" for p in e["placements"]]
    for p in chosen:
        assert physics.gap_ratio(p["vmax_m_s"], MODEL_ALPHA, 0.91e-3) < 0.4
    assert labflux_main(["analyze", str(run), "--out", str(tmp_path / "an")]) == 0
    (alpha,) = json.loads((tmp_path / "an" / "fits.json").read_text())["alpha"]
    assert abs(alpha["value"] / MODEL_ALPHA - 1) < 0.02
    assert alpha["stderr"] / alpha["value"] <= 0.01
    assert alpha["stderr"] / alpha["value"] == pytest.approx(outcome["alpha_rel_error_analysis"], rel=1e-6)


@pytest.mark.timeout(60)
def test_a_spent_budget_ends_the_design_with_what_it_has_and_says_so(tmp_path, write_protocol):
    proto = write_protocol(ADAPTIVE.format(target=0.001, hours=0.8))
    assert labflux_main(["run", str(proto), "--out", str(tmp_path / "runs"), "--quiet"]) == 0
    run = _only_run(tmp_path / "runs")
    manifest = json.loads((run / "manifest.json").read_text())
    (outcome,) = manifest["design"]
    assert manifest["status"] == "complete"
    assert "budget of 0.8 lab hours" in outcome["reason"]
    assert outcome["lab_s_used"] <= 0.8 * 3600 + OPERATOR_STEP_S["refill"]
    assert math.isfinite(outcome["alpha"]) and outcome["alpha_rel_error"] > 0.001
    assert "budget of 0.8 lab hours" in (run / "run.log").read_text()


def _runner(protocol, store_dir, resume_store=None):
    rig = build_sim_rig()
    plan = make_plan(protocol, rig.state.config)
    store = resume_store or RunStore.create(store_dir, protocol.name, new_manifest(plan, "p.toml", "x", rig, "continuum"))
    return Runner(plan, rig, store), rig


@pytest.mark.timeout(120)
def test_an_interrupted_adaptive_run_resumes_with_the_points_it_had_chosen(tmp_path, write_protocol):
    protocol = load_protocol(write_protocol(ADAPTIVE.format(target=0.01, hours=4)))
    reference, _ = _runner(protocol, tmp_path / "ref")
    reference.run()
    ref_run = next((tmp_path / "ref").iterdir())
    assert reference.plan.n_acquisitions > 18  # the design chose several after the first 12

    runner, rig = _runner(protocol, tmp_path / "cut")
    real_tare, count = rig.balance.tare, []

    def tare_until_the_sixteenth():
        count.append(1)
        if len(count) == 16:  # past the start (12 acquisitions): the design has chosen some
            raise KeyboardInterrupt
        real_tare()

    rig.balance.tare = tare_until_the_sixteenth
    with pytest.raises(KeyboardInterrupt):
        runner.run()
    run = next((tmp_path / "cut").iterdir())
    assert len(_events(run, "designed")) >= 1
    # the manifest (the live view's source) holds what was planned when the run stopped
    assert json.loads((run / "manifest.json").read_text())["n_acquisitions"] == runner.plan.n_acquisitions > 12
    resumed, _ = _runner(protocol, None, resume_store=RunStore.open_existing(run))
    resumed.run(resume=True)

    def decisions(path):
        return [{k: e[k] for k in ("action", "placements", "alpha")} for e in _events(path, "designed")]

    assert decisions(run) == decisions(ref_run)
    pd.testing.assert_frame_equal(
        pd.read_csv(run / "summary.csv").drop(columns=["first_start_utc", "last_start_utc"]),
        pd.read_csv(ref_run / "summary.csv").drop(columns=["first_start_utc", "last_start_utc"]))


@pytest.mark.parametrize("change, words", [
    ("gammas = [1.5, 4.0]", "greater than or equal to 2"),
    ("vmax_m_s = { start = 0.3, stop = 0.1 }", "must be above start"),
    ("alpha_rel_error = 0", "greater than 0"),
])
def test_a_bad_adaptive_sweep_is_refused_naming_the_field(tmp_path, write_protocol, capsys, change, words):
    key = change.split(" = ")[0]
    lines = [change if line.startswith(key + " ") else line for line in ADAPTIVE.format(target=0.01, hours=4).splitlines()]
    proto = write_protocol("\n".join(lines))
    assert labflux_main(["run", str(proto), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert words in err and key in err and "Traceback" not in err


def test_a_budget_below_what_the_start_needs_is_refused_before_anything_runs(write_protocol, capsys):
    proto = write_protocol(ADAPTIVE.format(target=0.01, hours=0.2))
    assert labflux_main(["run", str(proto), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "max_lab_hours: 0.2 h is less than the design's start needs" in err and "Traceback" not in err


def test_an_adaptive_sweep_is_its_protocols_only_sweep(write_protocol, capsys):
    proto = write_protocol(ADAPTIVE.format(target=0.01, hours=4) + '\n[[sweep]]\nkind = "unvibrated"\n')
    assert labflux_main(["run", str(proto), "--dry-run"]) == 2
    assert "a vmax_adaptive sweep is its protocol's only sweep" in capsys.readouterr().err


def test_repeats_cannot_be_overridden_on_an_adaptive_protocol(capsys):
    assert labflux_main(["run", "alpha_adaptive", "--repeats", "5", "--dry-run"]) == 2
    assert "--repeats: alpha_adaptive has an adaptive sweep" in capsys.readouterr().err


def test_the_dry_run_prints_the_budget_and_the_first_points(capsys):
    assert labflux_main(["run", "alpha_adaptive", "--dry-run"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "the adaptive design's first 4 points, 12 acquisitions" in out
    assert "Budget: at most 4 lab hours a setup" in out and "the rest are chosen as the run goes" in out
    assert "to 1 % (relative standard error)" in out
