"""Issue 30, the scatter gate: a point whose repeats scatter far beyond their stated errors
(``[quality] scatter_sigmas``, 5 σ) redoes its outlying repeat, up to the rig's redo limit, then
stops or flags as the rig file's ``[quality] after_redos`` says; an honest run redoes nothing.

The fault is what nothing measures independently: grains that miss the collector during one
repeat (the simulated world's ``collector_miss_fraction``, as ``--fault collector-miss`` sets it)."""

import json
import math
from types import SimpleNamespace

import pandas as pd
import pytest

from labflux.cli import main
from labflux.rigspec import QualitySpec
from labflux.sim.world import SimWorld
from labflux.store.records import RepeatRecord

PROTOCOL = """name = "scatter"
seed = 3
acquisition_s = 20
repeats = 3
[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91
[[sweep]]
kind = "frequency_gamma"
gammas = [4.0]
frequencies_hz = [60.0]
"""
#: the bed budget's gate is wider here: the grains of several spoilt attempts went beside the
#: collector, which that (hard) gate would otherwise stop on first
RIG = "[quality]\nbudget_layers = 20\n"


def outlier_finding(*args, **kw):
    from labflux.analysis.quality import outlier_finding  # when called: its absence fails each case

    return outlier_finding(*args, **kw)


def _rec(repeat, flux_g_s, err_g_s=0.01, step=None):
    return RepeatRecord(step=repeat if step is None else step, point=0, repeat=repeat, flux_kg_s=flux_g_s * 1e-3,
                        flux_stderr_kg_s=err_g_s * 1e-3)


def test_an_honest_point_has_no_outlier():
    honest = [4.20, 4.29, 4.25, 4.18, 4.31]  # 1.3 % scatter, errors of 0.2 %: the bed's own scatter
    assert outlier_finding([_rec(r, f) for r, f in enumerate(honest)], QualitySpec()) is None


def test_the_repeat_far_from_the_median_of_the_others_is_the_outlier():
    spoilt = [4.20, 4.29, 3.40, 4.18, 4.31]  # repeat 2 at -20 % (a pan that stuck for a while)
    found = outlier_finding([_rec(r, f) for r, f in enumerate(spoilt)], QualitySpec())
    assert found is not None and found.repeat == 2 and found.sigmas > 5
    assert found.finding.gate == "outlier" and "median of the 4 others" in found.finding.text


def test_two_repeats_that_disagree_name_the_one_further_from_the_model():
    pair = [_rec(0, 4.25), _rec(1, 2.80)]
    found = outlier_finding(pair, QualitySpec(), predicted_flux_kg_s=4.3e-3)
    assert found is not None and found.repeat == 1
    assert outlier_finding(pair[:1], QualitySpec()) is None  # one repeat: nothing to compare with


def test_the_floor_and_the_threshold_are_the_rig_files():
    spoilt = [_rec(0, 4.20), _rec(1, 4.29), _rec(2, 3.90)]  # -8 %
    assert outlier_finding(spoilt, QualitySpec()) is None  # within 5 σ of a 2 % floor
    assert outlier_finding(spoilt, QualitySpec(scatter_floor_fraction=0.005)) is not None


def _miss(monkeypatch, point, repeat, fraction, times):
    """Grains miss the collector during (point, repeat)'s first ``times`` attempts."""
    seed = SimWorld.seed_repeat
    hits = []

    def seed_repeat(world, key):
        seed(world, key)
        hit = tuple(key[1:]) == (point, repeat) and len(hits) < times
        if hit:
            hits.append(key)
        world.collector_miss_fraction = fraction if hit else 0.0

    monkeypatch.setattr(SimWorld, "seed_repeat", seed_repeat)
    return hits


def _run(tmp_path, rig_extra="", resume=None):
    proto = tmp_path / "p.toml"
    proto.write_text(PROTOCOL)
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG + rig_extra)
    argv = ["run", str(proto), "--rig", str(rig), "--quiet"]
    argv += ["--out", str(tmp_path / "out")] if resume is None else ["--resume", str(resume)]
    rc = main(argv)
    run = resume or next((tmp_path / "out").iterdir())
    events = [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()]
    return rc, run, events, json.loads((run / "manifest.json").read_text())


@pytest.mark.timeout(120)
def test_an_outlying_repeat_is_set_aside_and_acquired_again(tmp_path, monkeypatch):
    hits = _miss(monkeypatch, 0, 1, 0.3, times=1)
    rc, run, events, manifest = _run(tmp_path)
    assert hits and rc == 0 and manifest["status"] == "complete"
    redone = [e for e in events if e["event"] == "point_redone"]
    assert [(e["point"], e["repeats"]) for e in redone] == [(0, [1])] and "scatter gate" in redone[0]["reason"]
    assert [(e["point"], e["repeat"]) for e in events if e["event"] == "repeat_redone"] == [(0, 1)]
    assert (run / "data" / "p000_r01.outlier1.parquet").exists()  # what was measured is kept, not counted
    summary = pd.read_csv(run / "summary.csv")
    assert summary["quality"].tolist() == ["ok"] and summary["n_repeats"].tolist() == [3]
    assert summary["flux_std_kg_s"][0] < 0.05 * summary["flux_kg_s"][0]  # the spoilt Φ (-30 %) is not among the kept
    assert "scatter gate sets repeat 1 aside" in (run / "run.log").read_text()


@pytest.mark.timeout(180)
def test_an_outlier_past_the_redo_limit_stops_the_run_which_resume_finishes(tmp_path, monkeypatch, capsys):
    _miss(monkeypatch, 0, 1, 0.3, times=5)  # the first attempt, all 3 redos, and the first resume's
    rc, run, events, manifest = _run(tmp_path)
    err = capsys.readouterr().err
    assert rc == 3 and manifest["status"] == "failed" and "Traceback" not in err
    assert "after 3 redos (the simulated rig's limit) the point's repeats still disagree" in err
    assert len([e for e in events if e["event"] == "repeat_redone"]) == 3
    assert not (run / "data" / "p000_r01.parquet").exists()  # the outlier set aside, not kept as good
    assert (run / "data" / "p000_r01.outlier4.parquet").exists()
    rc, run, events, manifest = _run(tmp_path, resume=run)  # still off: the limit holds over the resume
    assert rc == 3 and len([e for e in events if e["event"] == "repeat_redone"]) == 4
    rc, run, events, manifest = _run(tmp_path, resume=run)  # the collector put right: no miss now
    assert rc == 0 and manifest["status"] == "complete"
    assert pd.read_csv(run / "summary.csv")["quality"].tolist() == ["ok"]


@pytest.mark.timeout(180)
def test_an_outlier_past_the_redo_limit_is_kept_flagged_when_the_rig_file_says_flag(tmp_path, monkeypatch):
    _miss(monkeypatch, 0, 1, 0.3, times=4)
    rc, run, events, manifest = _run(tmp_path, 'after_redos = "flag"\n')
    assert rc == 0 and manifest["status"] == "complete"
    summary = pd.read_csv(run / "summary.csv")
    assert summary["quality"].tolist() == ["flagged"] and "r1: Φ = " in summary["quality_notes"][0]
    assert any("far from the point's other repeats" in w for w in manifest["warnings"])


@pytest.mark.timeout(120)
def test_an_honest_quickstart_redoes_nothing(tmp_path):
    rc = main(["run", "quickstart", "--out", str(tmp_path / "out"), "--quiet"])
    run = next((tmp_path / "out").iterdir())
    events = [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()]
    assert rc == 0 and not [e for e in events if e["event"] in ("point_redone", "repeat_abandoned")]


def test_the_scatter_gate_keys_are_checked_in_the_rig_file(tmp_path, capsys):
    proto = tmp_path / "p.toml"
    proto.write_text(PROTOCOL)
    rig = tmp_path / "rig.toml"
    rig.write_text('[quality]\nafter_redos = "ignore"\n')
    assert main(["run", str(proto), "--rig", str(rig), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "quality.after_redos" in err and "Traceback" not in err
    assert math.isclose(QualitySpec().scatter_sigmas, 5.0)


@pytest.mark.timeout(180)
def test_on_the_emulated_bench_a_repeat_partly_beside_the_collector_is_not_kept(tmp_path):
    """The issue's case: grains miss the collector for part of one repeat (Φ some 30 % low, inside
    the model band); the run completes with that repeat redone, none of its kept repeats low."""
    import threading
    import time

    from labflux.sim.emulated_rig import EmulatedRig

    emu = EmulatedRig(time_scale=25.0, seed=4)
    try:
        def inject():
            deadline = time.monotonic() + 60
            while emu.balance.commands.count("SIR") < 2 and time.monotonic() < deadline:
                time.sleep(0.002)
            emu.clock.sleep(2.5)  # 2.5 s into the second acquisition, for 4 rig s
            emu.start_fault("collector-miss")
            emu.clock.sleep(4.0)
            emu.end_fault("collector-miss")

        threading.Thread(target=inject, daemon=True).start()
        proto = tmp_path / "p.toml"
        proto.write_text(PROTOCOL.replace("acquisition_s = 20", "acquisition_s = 10"))
        rig = emu.write_rig(tmp_path / "rig.toml")
        rc = main(["run", str(proto), "--backend", "hardware", "--rig", str(rig), "--out", str(tmp_path / "out"),
                   "--quiet"])
    finally:
        emu.close()
    run = next((tmp_path / "out").iterdir())
    events = [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()]
    assert rc == 0 and [k for _, k, _ in emu.fault_log] == ["collector-miss", "collector-miss"]
    set_aside = [e for e in events if e["event"] in ("point_redone", "repeat_abandoned")]
    assert set_aside and all(e.get("repeat", 1) == 1 or e.get("repeats") == [1] for e in set_aside)
    summary = pd.read_csv(run / "summary.csv")
    assert summary["quality"].tolist() == ["ok"] and summary["flux_std_kg_s"][0] < 0.05 * summary["flux_kg_s"][0]


def _gate(after_redos="stop", events=(), flux_model="continuum", backend="sim", recovery=None):
    """The scatter gate over fakes of its collaborators, which record what it asked of them."""
    from types import SimpleNamespace

    from labflux.running.scatter_gate import ScatterGate

    asked = SimpleNamespace(journaled=[], set_aside=[])
    plan = SimpleNamespace(rig=SimpleNamespace(quality=QualitySpec(after_redos=after_redos)), steps=[], points=[])
    if recovery is not None:
        plan.rig.recovery = recovery
    rig = SimpleNamespace(backend=backend, description={"config": {"flux_model": flux_model}})
    store = SimpleNamespace(events=lambda: list(events),
                            journal=lambda event, sync=False, **fields: asked.journaled.append((event, fields)))
    redo = SimpleNamespace(set_aside=lambda p, repeats, kind, first: asked.set_aside.append((p, repeats, kind, first)))
    state = SimpleNamespace(scatter_redos={}, skipped_points=set())
    return ScatterGate(redo, plan, rig, store, state), asked


def _outlier():
    from labflux.analysis.quality import Finding, Outlier

    return Outlier(1, 7.5, Finding("outlier", False, "r1: Φ = 3.5 g/s lies 7.5 σ from the median of the 2 others"))


def test_the_redos_a_point_had_are_counted_from_the_journal_one_each():
    events = [
        {"event": "point_redone", "step": 4, "point": 0, "repeats": [1], "reason": "scatter gate: r1 off"},
        {"event": "point_redone", "step": 6, "point": 0, "repeats": [1], "reason": "scatter gate: r1 off again"},
        {"event": "point_redone", "step": 6, "point": 0, "repeats": [0, 1, 2], "reason": "the operator redid it"},
        {"event": "point_redone", "step": 9, "point": 1, "repeats": [0], "reason": "scatter gate: r0 off"},
    ]
    gate, _ = _gate(events=events)
    assert gate._redos_of(0) == 2 and gate._redos_of(1) == 1 and gate._redos_of(2) == 0


def test_spent_redos_flagged_say_how_many_and_whose_limit(caplog):
    gate, asked = _gate(after_redos="flag")
    with caplog.at_level("WARNING", logger="labflux.quality"):
        gate._spent(7, 0, _outlier())
    assert "after 3 redos (the simulated rig's limit): kept, flagged" in caplog.text
    assert asked.set_aside == [] and asked.journaled == []


def test_spent_redos_stopping_set_the_outlier_aside_and_name_its_finding():
    from labflux.running.quality import QualityFault

    gate, asked = _gate(after_redos="stop")
    outlier = _outlier()
    with pytest.raises(QualityFault) as got:
        gate._spent(7, 0, outlier)
    assert got.value.findings == (outlier.finding,)
    assert asked.set_aside == [(0, [1], "outlier", 1)]
    assert asked.journaled[0][1]["repeats"] == [1] and "redos spent" in asked.journaled[0][1]["reason"]


def test_only_the_simulated_rig_on_the_dem_may_clog():
    from types import SimpleNamespace

    from labflux.running.quality import may_clog

    def rig(backend, model):
        return SimpleNamespace(backend=backend, description={"config": {"flux_model": model}})

    assert may_clog(rig("sim", "dem")) and not may_clog(rig("sim", "continuum"))
    assert not may_clog(rig("hardware", "dem")) and not may_clog(SimpleNamespace(backend="sim", description={}))


def test_the_redo_limit_is_the_rig_files_where_it_has_a_recovery_section(caplog):
    from types import SimpleNamespace

    gate, _ = _gate(after_redos="flag", recovery=SimpleNamespace(max_redos_per_repeat=1))
    assert gate.limit == 1
    with caplog.at_level("WARNING", logger="labflux.quality"):
        gate._spent(7, 0, _outlier())
    assert "after 1 redo ([recovery] max_redos_per_repeat): kept, flagged" in caplog.text


def test_two_repeats_are_judged_only_at_the_points_last_planned_repeat():
    """With two repeats done the gate waits while a third is planned (the median of the others
    then tells which is off); at the point's last planned repeat two are judged."""
    from labflux.protocol.plan import AcquireStep

    gate, _ = _gate()
    gate.plan.points = [SimpleNamespace(predicted_flux_kg_s=5e-3)]
    gate.plan.steps = [AcquireStep(0, 0), AcquireStep(0, 1), AcquireStep(0, 2)]
    done = [_rec(0, 5.0), _rec(1, 3.0)]
    gate.state.finished_repeats_of = lambda p: [((p, r.repeat), r) for r in done]
    assert gate._outlier(1, 0) is None  # repeat 2 still to come
    gate.plan.steps = gate.plan.steps[:2]
    assert gate._outlier(1, 0).repeat == 1
