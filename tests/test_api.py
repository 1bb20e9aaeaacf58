"""labflux from Python: run, open, read, analyse and list runs without the CLI; metadata,
numbering, and an analysis that finishes a `run && analyze` chain."""

from __future__ import annotations

import json
import signal
import threading

import pandas as pd
import pytest

import labflux
from conftest import SMALL_PROTOCOL, run_labflux
from labflux.store import SUMMARY_COLUMNS


@pytest.mark.timeout(120)
def test_a_python_script_runs_opens_reads_analyses_and_lists_a_run(tmp_path):
    out = tmp_path / "runs"
    run = labflux.run("quickstart", out=out, repeats=2, acquisition_s=20, progress=False)
    assert isinstance(run, labflux.Run) and run.status == "complete"
    again = labflux.open_run(run.path)
    summary = again.summary
    assert tuple(summary.columns) == SUMMARY_COLUMNS and len(summary) == 4
    assert summary["point"].tolist() == [0, 1, 2, 3] and (summary["n_repeats"] == 2).all()
    assert [p["point"] for p in again.points] == [0, 1, 2, 3]
    mt = again.mt(1, 0)  # numbered as in the file name p001_r00
    assert len(mt) == 20 * 10 and mt["mass_kg"].iloc[-1] > mt["mass_kg"].iloc[0]
    assert mt.attrs["labflux"]["point"] == 1 and mt.attrs["labflux"]["repeat"] == 0
    fits = again.analyze()
    assert fits["phi0"] and len(fits["flux_ratio"]) == 3  # Φ0 and Φ/Φ0 of the three drives
    assert 0.2 < fits["flux_ratio"][0]["value"] < 0.45  # 20 Hz, Γ = 4: v_max 0.31 m/s
    listed = labflux.runs(out)
    assert listed["id"].tolist() == [run.path.name]
    assert listed.loc[0, "status"] == "complete" and listed.loc[0, "protocol"] == "quickstart"
    assert listed.loc[0, "points"] == 4


def test_bad_input_from_python_raises_the_message_the_cli_prints(tmp_path):
    with pytest.raises(labflux.UserError, match="repeats must be between 1 and 100"):
        labflux.run("quickstart", out=tmp_path, repeats=0, progress=False)
    with pytest.raises(labflux.UserError, match="no shipped protocol of that name"):
        labflux.load_protocol("no_such_protocol")
    with pytest.raises(labflux.UserError, match="not a labflux run folder"):
        labflux.open_run(tmp_path)
    assert not list(tmp_path.iterdir())


@pytest.mark.timeout(120)
def test_a_run_from_another_thread_completes(tmp_path, write_protocol):
    proto = write_protocol(SMALL_PROTOCOL)
    result = {}

    def work():
        try:
            result["run"] = labflux.run(proto, out=tmp_path / "runs", repeats=1, progress=False)
        except BaseException as exc:  # noqa: BLE001 - reported below
            result["error"] = exc

    t = threading.Thread(target=work)
    t.start()
    t.join(timeout=100)
    assert "error" not in result, result.get("error")
    assert result["run"].status == "complete" and len(result["run"].summary) == 3


@pytest.mark.timeout(120)
def test_keyboard_interrupt_stops_a_python_run_safely_and_it_resumes(tmp_path, write_protocol):
    proto = write_protocol(SMALL_PROTOCOL)

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, interrupt)
    try:
        signal.setitimer(signal.ITIMER_REAL, 1.0)
        with pytest.raises(KeyboardInterrupt):
            labflux.run(proto, out=tmp_path / "runs", speed=40.0, progress=False)  # 9 × 20 s paced: ~5 s
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    (folder,) = (tmp_path / "runs").iterdir()
    run = labflux.open_run(folder)
    assert run.status == "interrupted"
    last = json.loads((folder / "journal.jsonl").read_text().splitlines()[-1])
    assert last["event"] == "interrupted" and last["shaker_state"] == "off"
    done = labflux.run(proto, out=tmp_path / "runs", resume=folder, progress=False)
    assert done.path == folder and done.status == "complete" and (done.summary["n_repeats"] == 3).all()


METADATA_PROTOCOL = (
    SMALL_PROTOCOL
    + """
[metadata]
operator = "A. Bench"
bead_batch = "GB-2026-07"
humidity_percent = 31.5
"""
)


@pytest.mark.timeout(120)
def test_metadata_and_note_reach_the_manifest_and_the_summary(tmp_path, write_protocol):
    proto = write_protocol(METADATA_PROTOCOL)
    res = run_labflux("run", proto, "--out", tmp_path / "runs", "--quiet", "--repeats", "1", "--note", "new plate")
    assert res.returncode == 0, res.stderr
    (folder,) = (tmp_path / "runs").iterdir()
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["protocol"]["metadata"] == {
        "operator": "A. Bench",
        "bead_batch": "GB-2026-07",
        "humidity_percent": 31.5,
        "note": "new plate",
    }
    summary = pd.read_parquet(folder / "summary.parquet")
    assert tuple(summary.columns[: len(SUMMARY_COLUMNS)]) == SUMMARY_COLUMNS
    assert (summary["operator"] == "A. Bench").all() and (summary["humidity_percent"] == 31.5).all()
    assert (summary["note"] == "new plate").all()
    # every repeat has its UTC start; the summary its first and last
    starts = []
    for csv in sorted((folder / "data").glob("*.csv")):
        meta = json.loads(csv.read_text().splitlines()[0].removeprefix("# labflux: "))
        starts.append(pd.Timestamp(meta["start_utc"]))
        assert starts[-1].tz is not None
    assert len(starts) == 3
    assert pd.Timestamp(summary["first_start_utc"].min()) == min(starts)
    assert pd.Timestamp(summary["last_start_utc"].max()) == max(starts)


def test_bad_metadata_is_one_message_naming_the_key(tmp_path, write_protocol):
    proto = write_protocol(SMALL_PROTOCOL + '\n[metadata]\n"Humidity %" = 30\n')
    res = run_labflux("run", proto, "--out", tmp_path / "o")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "metadata.Humidity %" in res.stderr and not (tmp_path / "o").exists()
    clash = write_protocol(SMALL_PROTOCOL + "\n[metadata]\nflux_kg_s = 1\n", name="clash.toml")
    res = run_labflux("run", clash, "--out", tmp_path / "o")
    assert res.returncode == 2 and "summary has a column of that name" in res.stderr


def test_points_and_repeats_are_numbered_from_zero_as_in_the_files(tmp_path):
    res = run_labflux("run", "fig3_frequency_sweep", "--dry-run")
    assert res.returncode == 0, res.stderr
    assert "before point 0 repeat 0: Fit the D = 6.4 mm hole plate" in res.stdout
    from labflux.protocol.plan import make_plan
    from labflux.rigspec import RigSpec
    from labflux.running.progress import RichProgress

    plan = make_plan(labflux.load_protocol("quickstart"), RigSpec())
    shown = RichProgress()
    shown.plan = plan
    shown._progress, shown._task = type("P", (), {"update": lambda *a, **k: None})(), 0
    shown.repeat_started(plan.points[0], 0)
    assert shown._where == "point 0 (of 0–3) repeat 0 (of 0–4)"


@pytest.mark.timeout(120)
def test_run_then_analyze_is_a_chain_that_exits_0_with_phi0_and_ratios(tmp_path):
    out = tmp_path / "runs"
    assert run_labflux("run", "quickstart", "--out", out, "--quiet", "--repeats", "2").returncode == 0
    (folder,) = out.iterdir()
    res = run_labflux("analyze", folder, "--no-mt-figures")
    assert res.returncode == 0, res.stderr
    assert "Φ0 depth-corrected (D = 6.4 mm, d = 0.91 mm)" in res.stdout and "Φ/Φ0 at 3 vibrated point(s)" in res.stdout
    fits = json.loads((folder / "analysis" / "fits.json").read_text())
    assert fits["phi0"][0]["source"] == "unvibrated" and len(fits["flux_ratio"]) == 3
    assert "no fit these runs support" not in res.stderr


@pytest.mark.timeout(120)
def test_a_point_of_one_repeat_prints_no_nan_and_analyses(tmp_path):
    out = tmp_path / "runs"
    res = run_labflux("run", "quickstart", "--out", out, "--repeats", "1", "--acquisition-s", "30", "--quiet")
    assert res.returncode == 0, res.stderr
    assert "nan" not in res.stdout.lower() and "one repeat" in res.stdout
    (folder,) = out.iterdir()
    res = run_labflux("analyze", folder, "--no-mt-figures")
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr
    assert "nan" not in res.stdout.lower() and "Φ0 depth-corrected (D = 6.4 mm, d = 0.91 mm)" in res.stdout
    assert "nan" not in (folder / "analysis" / "report.md").read_text().lower()
