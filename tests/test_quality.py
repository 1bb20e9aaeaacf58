"""Issue 21 §1: the quality gates. Each finished repeat is checked against what the run itself
knows (flow where the model expects it, a frozen reading, the bed's budget, the mass gain
against Φ × time, Φ against the model), each point's repeats against each other; hard
failures stop a simulated run like a fault, soft findings flag the repeat and the run says so."""

import json
import math

import numpy as np
import pandas as pd
import pytest

import labflux
from labflux.analysis.flux import fit_flux
from labflux.analysis.quality import point_findings, repeat_findings
from labflux.analysis.repeats import point_statistics
from labflux.cli import main
from labflux.rigspec import QualitySpec

SPEC = QualitySpec()
RATE_HZ = 10.0
READABILITY_KG = 1e-5
PROTOCOL = """name = "gates"
seed = 3
acquisition_s = 30
repeats = 3
[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91
[[sweep]]
kind = "frequency_gamma"
gammas = [4.0]
frequencies_hz = [60.0]
"""


def _mt(flux_kg_s=5e-3, duration_s=30.0, seed=0):
    """An m(t) as a balance reads it: grains falling at ``flux_kg_s``, reading noise, rounded."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, duration_s, 1 / RATE_HZ)
    grain_kg = 1e-6
    m = np.cumsum(rng.poisson(max(flux_kg_s, 0) / RATE_HZ / grain_kg, t.size)) * grain_kg
    m = m + rng.normal(0, 5e-6, t.size)
    return t, np.round(m / READABILITY_KG) * READABILITY_KG


def _findings(t, m, predicted=5e-3, **kw):
    fit = fit_flux(t, m, 2.0, grain_kg=1e-6)
    return repeat_findings(t, m, fit, predicted_flux_kg_s=predicted, transient_s=2.0, readability_kg=READABILITY_KG,
                           spec=kw.pop("spec", SPEC), **kw)


def test_a_clean_repeat_passes_every_gate():
    t, m = _mt()
    assert _findings(t, m, bed_estimate_kg=1.0, bed_known_kg=1.001, layer_kg=0.025) == []


def test_a_flat_m_t_where_the_model_expects_flow_is_a_hard_failure_naming_the_bed_estimate():
    t, m = _mt(flux_kg_s=0.0)
    found = _findings(t, m, bed_estimate_kg=1.27, layer_kg=0.025)
    assert [(f.gate, f.hard) for f in found] == [("flow", True)]
    assert "no flow" in found[0].text and "51 layers" in found[0].text


def test_no_flow_is_not_asked_of_a_point_the_model_expects_none_of():
    t, m = _mt(flux_kg_s=0.0)
    assert _findings(t, m, predicted=0.0) == []
    assert _findings(t, m, predicted=math.nan) == []


def test_a_reading_frozen_while_grains_fall_is_a_hard_failure():
    t, m = _mt()
    m[150:] = m[150]  # the pan jams 15 s in: the reading stays, as a stable one would
    gates = {f.gate for f in _findings(t, m) if f.hard}
    assert "frozen" in gates or "mass_gain" in gates or "flow" in gates
    m2 = _mt()[1]
    m2[100:150] = m2[100]  # 5 s frozen, then free again (a step as it catches up)
    assert any(f.hard for f in _findings(t, m2))


def test_a_bed_budget_off_by_more_than_a_few_layers_is_a_hard_failure():
    t, m = _mt()
    found = _findings(t, m, bed_estimate_kg=1.0, bed_known_kg=1.0 - 4 * 0.025, layer_kg=0.025)
    assert [(f.gate, f.hard) for f in found] == [("budget", True)]
    assert "+4.0 layers" in found[0].text
    assert _findings(t, m, bed_estimate_kg=1.0, bed_known_kg=1.0 - 2 * 0.025, layer_kg=0.025) == []


def test_a_mass_gain_that_does_not_match_flux_times_time_is_a_hard_failure():
    t, m = _mt()
    m[-3:] += 0.02  # 20 g on the pan at the very end (a knock, a clump): not grains through the hole
    found = [f for f in _findings(t, m) if f.gate == "mass_gain"]
    assert found and found[0].hard and "Φ × time" in found[0].text


def test_flux_far_from_the_model_is_a_soft_finding_within_the_rig_files_factor():
    t, m = _mt(flux_kg_s=2e-3)
    found = _findings(t, m, predicted=5e-3)
    assert [(f.gate, f.hard) for f in found] == [("model", False)]
    assert _findings(t, m, predicted=5e-3, spec=QualitySpec(model_factor=3.0)) == []


def test_repeats_scattering_in_excess_flag_the_point():
    stats = point_statistics([5e-3, 4e-3, 5.2e-3], [1e-5, 1e-5, 1e-5])
    assert [f.gate for f in point_findings(stats, SPEC)] == ["scatter"]
    stats = point_statistics([5e-3, 5.01e-3, 4.99e-3], [1e-5, 1e-5, 1e-5])
    assert point_findings(stats, SPEC) == []


def _rig(tmp_path, quality: str):
    path = tmp_path / "sim.toml"
    path.write_text(f"[quality]\n{quality}\n")
    return path


@pytest.mark.timeout(120)
def test_a_run_with_soft_findings_is_complete_with_warnings_everywhere(tmp_path, capsys):
    protocol = tmp_path / "p.toml"
    protocol.write_text(PROTOCOL)
    rig = _rig(tmp_path, "model_factor = 1.001")  # the model taken for the truth: every repeat is "far"
    assert main(["run", str(protocol), "--rig", str(rig), "--out", str(tmp_path / "runs"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "Quality: 3 repeats flagged (3 Φ far from the model)" in out
    run = labflux.open_run(next((tmp_path / "runs").iterdir()))
    assert run.status == "complete"
    assert run.warnings[-1] == "3 repeats flagged (3 Φ far from the model)"
    assert run.summary["quality"].tolist() == ["flagged"] and "the model's" in run.summary["quality_notes"][0]
    assert pd.read_csv(run.path / "summary.csv")["quality"].tolist() == ["flagged"]
    log = (run.path / "run.log").read_text()
    assert "WARNING labflux.quality: point 0 repeat 0: Φ =" in log
    records = [json.loads(line) for line in (run.path / "journal.jsonl").read_text().splitlines()]
    assert any(r["event"] == "log" and r.get("logger") == "labflux.quality" for r in records)
    assert run.mt(0, 0).attrs["labflux"]["quality"] == "flagged"
    assert main(["analyze", str(run.path), "--out", str(tmp_path / "analysis")]) == 0
    report = (tmp_path / "analysis" / "report.md").read_text()
    assert "### Flagged points" in report and f"`{run.path.name}` point 0: r0: Φ =" in report


@pytest.mark.timeout(120)
def test_a_clean_run_flags_nothing(tmp_path, capsys):
    protocol = tmp_path / "p.toml"
    protocol.write_text(PROTOCOL)
    run = labflux.run(protocol, out=tmp_path / "runs", progress=False)
    assert run.warnings == [] and run.summary["quality"].tolist() == ["ok"]


@pytest.mark.timeout(120)
def test_a_hard_failure_on_the_simulated_rig_stops_the_run_like_a_fault_and_says_how_to_resume(tmp_path, capsys):
    protocol = tmp_path / "p.toml"
    protocol.write_text(PROTOCOL)
    rig = _rig(tmp_path, "no_flow_fraction = 0.99999")  # any Φ below the model's is "no flow"
    rc = main(["run", str(protocol), "--rig", str(rig), "--out", str(tmp_path / "runs"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3
    assert "no flow" in err and "simulated rig" in err and "Resume with:" in err
    run_dir = next((tmp_path / "runs").iterdir())
    assert f"--resume {run_dir}" in err
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "failed" and "QualityFault" in manifest["reason"]
    events = [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]
    abandoned = [e for e in events if e["event"] == "repeat_abandoned"]
    assert len(abandoned) == 1 and abandoned[0]["gates"] == ["flow"] and abandoned[0]["recovery"] == "stop"
    # the failed repeat is not kept as good: no data file under its name, its attempt set aside
    stem = f"p000_r{abandoned[0]['repeat']:02d}"
    assert not (run_dir / "data" / f"{stem}.parquet").exists()
    assert (run_dir / "data" / f"{stem}.abandoned1.part").exists()


def test_the_quality_section_is_checked_in_the_rig_file(tmp_path, capsys):
    rig = _rig(tmp_path, "model_factor = 0.5")
    rc = main(["run", "quickstart", "--rig", str(rig), "--dry-run"])
    err = capsys.readouterr().err
    assert rc == 2 and "model_factor" in err


def test_repeats_after_a_resume_that_do_not_match_those_before_flag_the_point():
    from labflux.analysis.quality import discontinuity_findings
    from labflux.store.records import RepeatRecord

    def repeat(k: int, flux_kg_s: float, segment: int) -> RepeatRecord:
        return RepeatRecord(step=k, point=0, repeat=k, flux_kg_s=flux_kg_s, flux_stderr_kg_s=1e-5, segment=segment)

    before = [repeat(0, 1.46e-3, 0), repeat(1, 1.47e-3, 0)]
    after = [repeat(2, 0.9e-3, 1)]
    found = discontinuity_findings(before + after, SPEC)
    assert [(f.gate, f.hard) for f in found] == [("discontinuity", False)] and "after resume 1" in found[0].text
    same = [repeat(2, 1.45e-3, 1)]
    assert discontinuity_findings(before + same, SPEC) == []
    assert discontinuity_findings(before, SPEC) == []  # one segment: nothing to compare


def test_the_longest_frozen_reading_is_the_longest_run_of_unchanged_readings_in_rig_seconds():
    from labflux.analysis.quality import _longest_frozen_s

    t = np.arange(12) * 0.5
    m = np.array([0, 1, 1, 1, 2, 3, 3, 4, 5, 5, 5, 5], dtype=float)  # runs: 1.0 s, 0.5 s, then 1.5 s to the end
    assert _longest_frozen_s(t, m) == 1.5
    assert _longest_frozen_s(t[:8], m[:8]) == 1.0  # a run closed by a change
    assert _longest_frozen_s(t, np.arange(12.0)) == 0.0 and _longest_frozen_s(t[:1], m[:1]) == 0.0
    assert _longest_frozen_s(t, np.zeros(12)) == 5.5  # frozen throughout


def _gates(backend="sim", after_redos="stop", looked=False):
    """The runner's gates over fakes of the plan, the rig and the run's state."""
    from types import SimpleNamespace

    from labflux.running.quality import QualityGates

    plan = SimpleNamespace(rig=SimpleNamespace(quality=QualitySpec(after_redos=after_redos)),
                           protocol=SimpleNamespace(transient_s=2.0))
    rig = SimpleNamespace(backend=backend, description={"config": {"flux_model": "continuum"}},
                          balance=SimpleNamespace(readability_kg=READABILITY_KG))
    state = SimpleNamespace(quality_failures={(0, 1): 1} if looked else {})
    return QualityGates(plan, rig, state), SimpleNamespace(index=0, predicted_flux_kg_s=5e-3)


def _gate(gates, point, t, m, **bed):
    fit = fit_flux(t, m, 2.0, grain_kg=1e-6)
    return gates.gate_repeat(point, 1, {"t_s": t, "mass_kg": m}, fit, bed.get("estimate"), bed.get("known"), 0.025)


def test_the_runners_gate_stops_a_repeat_whose_bed_budget_does_not_close():
    from labflux.running.quality import QualityFault

    gates, point = _gates()
    t, m = _mt()
    assert _gate(gates, point, t, m, estimate=1.0, known=1.001) == []
    with pytest.raises(QualityFault) as got:
        _gate(gates, point, t, m, estimate=1.0, known=0.9)  # 4 layers went elsewhere
    assert [f.gate for f in got.value.findings] == ["budget"]


def test_on_hardware_a_flux_far_from_the_model_is_looked_at_once_then_stopped_or_kept_as_the_rig_file_says():
    from labflux.running.quality import QualityFault

    t, m = _mt(flux_kg_s=2e-3)
    gates, point = _gates(backend="hardware")
    with pytest.raises(QualityFault) as got:
        _gate(gates, point, t, m)
    assert [f.gate for f in got.value.findings] == ["model"] and str(got.value).startswith("point 0: Φ = ")
    gates, point = _gates(backend="hardware", after_redos="flag", looked=True)
    kept = _gate(gates, point, t, m)
    assert [f.gate for f in kept] == ["model"] and kept[0].text.endswith("; kept after the operator looked")
    gates, point = _gates(backend="hardware", after_redos="stop", looked=True)
    with pytest.raises(QualityFault):
        _gate(gates, point, t, m)
    gates, point = _gates(backend="sim")
    assert [f.gate for f in _gate(gates, point, t, m)] == ["model"]  # the simulated rig: flagged only


def test_the_runs_last_warnings_name_each_flagged_repeat_and_count_them_by_gate():
    from types import SimpleNamespace

    from labflux.analysis.quality import Finding

    gates, _ = _gates()
    flagged = SimpleNamespace(quality_notes=["Φ = 2 g/s is 0.40 × the model's"], quality_gates=["model"])
    clean = SimpleNamespace(quality_notes=[], quality_gates=[])
    gates.state.finished_repeats_of = lambda p: [((p, 0), flagged), ((p, 1), clean)]
    scatter = Finding("scatter", False, "the 2 repeats scatter 20 % of Φ")
    lines = gates.report([{"point": 0}, {"point": 1, "point_findings": [scatter]}])
    assert lines == [
        "point 0 repeat 0: Φ = 2 g/s is 0.40 × the model's",
        "point 1 repeat 0: Φ = 2 g/s is 0.40 × the model's",
        "point 1: the 2 repeats scatter 20 % of Φ",
        "3 repeats flagged (2 Φ far from the model, 1 scattering in excess)",
    ]


def test_each_finding_says_its_figures_in_grams_and_layers():
    """The words the operator's prompt, run.log and quality_notes carry, with their figures."""
    t, m = _mt(flux_kg_s=0.0)
    (flow,) = _findings(t, m, bed_estimate_kg=1.27, layer_kg=0.025)
    assert flow.text == (
        "no flow: m(t) falls at Φ = -7.118e-05 g/s where the model expects 5 g/s (the bed estimate is 51 layers, 1270 g)"
    )
    (flat,) = _findings(np.arange(0, 30, 0.1), np.zeros(300), bed_estimate_kg=1.27)  # no layer mass: no bed words
    assert flat.text == "no flow: m(t) is flat at Φ = 0 g/s where the model expects 5 g/s"
    t, m = _mt()
    m[-3:] += 0.02
    (gain,) = _findings(t, m)
    assert gain.text == (
        "the collector gained 158.23 g in 27.5 s where Φ × time is 138.32 g (± 2.28 g: a step or a jam on the pan)"
    )
    (model,) = _findings(*_mt(flux_kg_s=2e-3), predicted=5e-3)
    assert model.text == "Φ = 2.017 g/s is 0.40 × the model's 5 g/s (beyond its factor 2)"
    (scatter,) = point_findings(point_statistics([5e-3, 1.5e-3, 8.5e-3], [1e-5, 1e-5, 1e-5]), SPEC)
    assert scatter.text.startswith("the 3 repeats scatter 70 % of Φ beyond their own errors")


def test_a_coarse_balance_at_a_slow_flow_is_given_time_before_its_reading_counts_as_frozen():
    """The frozen limit is the longer of ``frozen_s`` and 20 readability steps at the no-flow floor:
    a 0.1 g balance at the floor of 5 g/s (0.25 g/s) takes 8 s for those; 4.9 s unchanged is not frozen."""
    t = np.arange(0, 60, 0.1)
    m = np.round(5e-3 * t / 1e-4) * 1e-4
    m[200:250] = m[200]  # 4.9 s unchanged (the 50th reading changes), then on again
    fit = fit_flux(t, m, 2.0, grain_kg=1e-6)

    def gates(readability_kg):
        found = repeat_findings(t, m, fit, predicted_flux_kg_s=5e-3, transient_s=2.0, readability_kg=readability_kg,
                                spec=SPEC)
        return found

    assert gates(1e-4) == []
    (frozen,) = gates(1e-5)  # a fine balance: 3 s (frozen_s) is the limit
    assert frozen.gate == "frozen" and frozen.text.startswith(
        f"the balance's reading did not change for 4.9 s while grains fall at {fit.flux_kg_s * 1e3:.4g} g/s"
    )


def test_a_point_of_two_repeats_names_the_other_repeat_and_each_sigma_counts_the_others_scatter():
    from labflux.analysis.quality import outlier_finding
    from labflux.store.records import RepeatRecord

    def rec(k, flux_g_s):
        return RepeatRecord(step=k, point=0, repeat=k, flux_kg_s=flux_g_s * 1e-3, flux_stderr_kg_s=1e-5)

    two = outlier_finding([rec(0, 5.0), rec(1, 3.0)], SPEC, predicted_flux_kg_s=5e-3)
    assert two.repeat == 1 and "from the other repeat (5 g/s;" in two.finding.text
    flux = [5.0e-3, 5.2e-3, 4.8e-3, 3.0e-3]
    four = outlier_finding([rec(k, f * 1e3) for k, f in enumerate(flux)], SPEC)
    others = np.array(flux[:3])
    ref = float(np.median(others))
    sigma = math.sqrt(1e-10 + (math.pi / 2) * 1e-10 / 3 + np.var(others, ddof=1) + (SPEC.scatter_floor_fraction * ref) ** 2)
    assert four.repeat == 3 and four.sigmas == pytest.approx(abs(flux[3] - ref) / sigma, rel=1e-9)


def test_a_resumed_points_repeats_are_compared_with_the_scatter_of_two_and_the_size_of_each_side():
    from labflux.analysis.quality import discontinuity_findings
    from labflux.store.records import RepeatRecord

    def recs(segment, *flux):
        return [RepeatRecord(step=10 * segment + k, point=0, repeat=10 * segment + k, flux_kg_s=f,
                             flux_stderr_kg_s=1e-5, segment=segment) for k, f in enumerate(flux)]

    # two repeats before that scatter widely: a third after, 1.7 away, is within their scatter
    assert discontinuity_findings(recs(0, 1.0, 2.0) + recs(1, 3.2), SPEC) == []
    # two and two that agree within each side: 0.4 apart is beyond 3 σ √(1/2 + 1/2)
    found = discontinuity_findings(recs(0, 1.0, 1.0) + recs(1, 1.4, 1.4), SPEC)
    assert [f.gate for f in found] == ["discontinuity"]
