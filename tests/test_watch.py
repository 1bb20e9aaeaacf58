"""The live view (``labflux watch``, ``labflux run --live``) reads a run folder, finished or in
progress, without changing it, and tolerates what a writer in flight leaves (a torn journal
line, a half-written m(t) row)."""

import io
import json
import math
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest

from conftest import ROOT, labflux_cmd, run_labflux, sigint_default
from journal_edits import hold_run_lock, write_chained
from labflux.cli import main as labflux_main
from labflux.store import read_journal, read_mt, read_mt_partial, read_summary
from labflux.watch import LiveView, read_frame, render_text


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    assert labflux_main(["run", "quickstart", "--out", str(out), "--quiet", "--acquisition-s", "12",
                         "--repeats", "2"]) == 0
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    return run


def folder_state(run: Path) -> dict:
    return {str(p.relative_to(run)): (p.stat().st_size, p.stat().st_mtime_ns) for p in run.rglob("*")}


@pytest.mark.timeout(60)
def test_once_prints_a_frame_of_a_finished_run_with_every_points_flux_and_changes_nothing(finished_run):
    before = folder_state(finished_run)
    res = run_labflux("watch", finished_run, "--once", timeout=60)
    assert res.returncode == 0, res.stderr
    assert folder_state(finished_run) == before
    summary = read_summary(finished_run)
    table = res.stdout[res.stdout.index("point  f (Hz)"):]
    for row in summary.itertuples():
        assert f"{row.flux_kg_s * 1e3:8.3f} {row.flux_std_kg_s * 1e3:7.3f}" in table, row
    assert "status complete" in res.stdout
    assert f"repeats done {len(summary) * 2}/{len(summary) * 2}" in res.stdout
    assert "\x1b[" not in res.stdout  # no colour codes when the output is not a terminal
    # numbered from 0, as the files: the last repeat of the last point (Φ0) is p003_r01
    assert "point 3 of 0–3, repeat 1 of 0–1 (p003_r01, finished)" in res.stdout


def test_frame_of_a_finished_run_has_the_summary_and_the_last_repeat_fit(finished_run):
    frame = read_frame(finished_run)
    summary = read_summary(finished_run)
    assert [p.point for p in frame.points] == list(summary["point"])
    assert [p.flux_kg_s for p in frame.points] == pytest.approx(list(summary["flux_kg_s"]))
    assert [p.vmax_m_s for p in frame.points] == pytest.approx(list(summary["vmax_m_s"]))
    mt = pd.read_parquet(finished_run / "data" / "p003_r01.parquet")
    c = frame.current
    assert (c.point, c.repeat, c.in_progress) == (3, 1, False)
    assert len(c.t_s) == len(mt)
    _, meta = read_mt(finished_run / "data" / "p003_r01.parquet")
    assert c.fit.flux_kg_s == pytest.approx(meta["flux_kg_s"])  # the runner's fit of that repeat
    assert frame.eta_s == 0.0 and frame.lab_done_s > 0


def _in_progress_copy(finished_run: Path, dest: Path, whole_steps: int) -> Path:
    """The finished run as it was mid-way: ``whole_steps`` steps journalled, the next repeat's
    CSV still a ``.part`` cut in the middle of a row, and a torn last journal line."""
    run = dest / finished_run.name
    shutil.copytree(finished_run, run)
    manifest = json.loads((run / "manifest.json").read_text())
    manifest.update(status="running", finished_utc=None)
    (run / "manifest.json").write_text(json.dumps(manifest))
    for name in ("summary.csv", "summary.parquet"):
        (run / name).unlink()
    events = read_journal(run)
    kept = [e for e in events if e["event"] == "started"] + [e for e in events if e["event"] == "step_done"][:whole_steps]
    next_step = [e for e in events if e["event"] == "step_done"][whole_steps:]
    next_step = next(e for e in next_step if e.get("kind") == "acquire")
    write_chained(run, kept, tail=b'{"event": "step_done", "step": 9, "kin')  # torn by a write in flight
    hold_run_lock(run)  # as the process writing it would
    done_files = {e["file"] for e in kept if e.get("kind") == "acquire"}
    for p in (run / "data").iterdir():
        if p.name.split(".")[0] not in done_files:
            p.unlink()
    csv = (finished_run / "data" / f"{next_step['file']}.csv").read_text()
    lines = csv.splitlines(keepends=True)
    cut = "".join(lines[:40]) + lines[40][: len(lines[40]) // 2]  # metadata, header, 38 rows, half a row
    (run / "data" / f"{next_step['file']}.csv.part").write_text(cut)
    return run


@pytest.mark.timeout(60)
def test_a_run_in_progress_with_a_torn_journal_line_and_a_half_written_row(finished_run, tmp_path):
    run = _in_progress_copy(finished_run, tmp_path, whole_steps=4)  # prepare, 3 repeats
    before = folder_state(run)
    frame = read_frame(run)
    assert frame.status == "running" and frame.acquisitions_done == 3
    c = frame.current
    assert (c.point, c.repeat, c.in_progress, c.stem) == (1, 1, True, "p001_r01")
    assert len(c.t_s) == 38 and c.fit is not None and c.fit.flux_kg_s > 0
    assert c.gamma_a.shape == c.t_s.shape and c.vibrated and c.gamma == 4.0
    # Φ so far: point 0 from both its repeats, point 1 from its first one (no std yet)
    assert [(p.point, p.n_repeats) for p in frame.points] == [(0, 2), (1, 1)]
    assert math.isnan(frame.points[1].flux_std_kg_s)
    assert 0 < frame.lab_done_s < frame.lab_estimate_s
    res = run_labflux("watch", run, "--once", timeout=60)
    assert res.returncode == 0, res.stderr
    assert "status running" in res.stdout
    assert "point 1 of 0–3, repeat 1 of 0–1 (p001_r01, acquiring" in res.stdout
    assert f"{frame.points[0].flux_kg_s * 1e3:8.3f}" in res.stdout
    assert folder_state(run) == before



def test_a_repeat_put_in_place_between_the_journal_and_its_part_is_shown_finished(finished_run, tmp_path, monkeypatch):
    """A run renames a finished repeat's .csv.part after journaling it; a view that read the
    journal before the record and lists the .part just before the rename shows the repeat it
    became, not "no repeat started yet"."""
    from labflux.watch import frame as frame_module

    run = _in_progress_copy(finished_run, tmp_path, whole_steps=1)  # prepare only: no repeat journaled
    part = run / "data" / "p000_r00.csv.part"
    shutil.copy(finished_run / "data" / "p000_r00.csv", part)
    original = frame_module.read_mt_partial

    def renamed_meanwhile(path):
        os.replace(path, run / "data" / "p000_r00.csv")  # the writer puts it in place, now
        return original(path)

    monkeypatch.setattr(frame_module, "read_mt_partial", renamed_meanwhile)
    monkeypatch.setattr(frame_module, "check_existing_files", lambda run_dir: None)  # the copy's digests differ
    c = read_frame(run).current
    assert c is not None and (c.stem, c.in_progress) == ("p000_r00", False)
    assert len(c.t_s) == len(read_mt(finished_run / "data" / "p000_r00.csv")[0])

def test_a_partial_csv_reads_whole_rows_only(tmp_path):
    part = tmp_path / "p000_r00.csv.part"
    part.write_text('# labflux: {"point": 0}\n"t_s","mass_kg","stable","gamma_a","gamma_b"\n'
                    "0,0.001,true,4,4.1\n0.1,0.0015,true,4,4.1\n0.2,0.00")
    data, meta = read_mt_partial(part)
    assert meta == {"point": 0}
    assert list(data["t_s"]) == [0.0, 0.1] and list(data["stable"]) == [True, True]
    part.write_text('# labflux: {"point": 0}\n"t_s","mass')  # not even the header yet
    data, meta = read_mt_partial(part)
    assert meta == {"point": 0} and len(data) == 0 and "mass_kg" in data.columns


def test_a_run_before_its_first_sample_is_a_frame(finished_run, tmp_path):
    run = _in_progress_copy(finished_run, tmp_path, whole_steps=0)
    for p in (run / "data").iterdir():
        p.unlink()
    frame = read_frame(run)
    assert frame.current is None and frame.points == []
    text = render_text(frame, 100, 30)
    assert "no repeat started yet" in text and "no point finished yet" in text


@pytest.mark.timeout(60)
def test_a_folder_that_is_not_a_run_is_one_line_and_exit_2(tmp_path):
    res = run_labflux("watch", tmp_path, "--once", timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "not a labflux run folder" in res.stderr
    assert res.stdout == ""
    res = run_labflux("watch", tmp_path / "missing", "--once", timeout=60)
    assert res.returncode == 2 and "not a folder" in res.stderr


def test_bad_interval_is_exit_2(finished_run, capsys):
    assert labflux_main(["watch", str(finished_run), "--once", "--interval", "0"]) == 2
    assert "--interval 0: must be between" in capsys.readouterr().err


def test_window_without_a_display_says_so_in_one_line_and_prints_the_frame(finished_run, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    assert labflux_main(["watch", str(finished_run), "--once", "--window"]) == 0
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and "no display here" in err
    assert "point  f (Hz)" in out


def test_a_matplotlib_figure_of_the_frame(finished_run, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from labflux.watch.render import draw_figure

    fig = plt.figure()
    run = _in_progress_copy(finished_run, tmp_path, whole_steps=4)  # acquiring p001_r01, vibrated
    draw_figure(read_frame(run), fig)
    ax_mt, ax_flux, ax_gamma = fig.axes
    assert len(ax_mt.lines) == 3  # m(t), its fit, the end of the transient
    assert len(ax_gamma.lines) == 3  # sensor a, sensor b, the set-point
    plt.close(fig)


@pytest.mark.timeout(30)
def test_live_view_thread_draws_the_run_and_stops(finished_run):
    from rich.console import Console

    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=100, height=30)
    view = LiveView(finished_run, interval_s=0.05, console=console).start()
    for _ in range(2000):  # until it drew a frame (was a 0.3 s sleep: a busy machine drew none by then)
        if "status complete" in buf.getvalue():
            break
        time.sleep(0.01)
    view.stop()
    assert not view._thread.is_alive() and view.error is None
    assert "status complete" in buf.getvalue()


@pytest.mark.timeout(120)
def test_run_live_runs_and_writes_the_same_data(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "FORCE_COLOR": "1"}  # as in a terminal
    res = subprocess.run(labflux_cmd("run", "quickstart", "--out", tmp_path, "--live", "--acquisition-s", "6",
                                     "--repeats", "1", "--speed", "50"),
                         capture_output=True, text=True, timeout=120, env=env, preexec_fn=sigint_default)
    assert res.returncode == 0, res.stderr
    (run,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert json.loads((run / "manifest.json").read_text())["status"] == "complete"
    assert "labflux watch" in res.stdout  # the view was drawn
    assert len(read_summary(run)) == 4


@pytest.mark.timeout(120)
def test_watch_a_run_going_on_in_another_process(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(labflux_cmd("run", "quickstart", "--out", tmp_path, "--quiet", "--speed", "20",
                                        "--acquisition-s", "20", "--repeats", "2"),
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)
    try:
        deadline = time.monotonic() + 90
        part = None
        while time.monotonic() < deadline and proc.poll() is None:
            runs = [p for p in tmp_path.iterdir() if p.is_dir()]
            parts = list((runs[0] / "data").glob("*.csv.part")) if runs else []
            if parts and parts[0].stat().st_size > 500:
                part = parts[0]
                break
            time.sleep(0.1)
        assert part is not None, "the run wrote no partial repeat"
        res = run_labflux("watch", runs[0], "--once", timeout=60)
        assert res.returncode == 0, res.stderr
        assert "status running" in res.stdout or "status complete" in res.stdout
        assert "(p0" in res.stdout
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
