"""Campaigns: protocols run in order as one resumable unit (``labflux campaign run``,
``labflux.campaign``), surviving kill -9, with the visits to the bench planned in the dry run."""

import json
import os
import signal
import time
from pathlib import Path

import pandas as pd
import pytest

import labflux
from conftest import popen_labflux, run_labflux
from labflux.errors import UserError

pytestmark = pytest.mark.timeout(240)

PAPER = """
name = "paper"
[[run]]
protocol = "quickstart"
[[run]]
protocol = "fig1_hole_diameter"
[[run]]
protocol = "fig3_frequency_sweep"
"""


def _campaign_file(tmp_path: Path, text: str = PAPER, name: str = "campaign.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _only_folder(out: Path) -> Path:
    (folder,) = [p for p in out.iterdir() if p.is_dir()]
    return folder


def _events(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "campaign.jsonl").read_text().splitlines()]


def _data(folder: Path) -> dict[str, pd.DataFrame]:
    """Each run's summary (minus its UTC times) by protocol, in the campaign's order."""
    out = {}
    started = {e["index"]: e["run_dir"] for e in _events(folder) if e["event"] == "run_started"}
    for run_dir in (folder / started[i] for i in sorted(started)):
        summary = pd.read_csv(run_dir / "summary.csv")
        out[json.loads((run_dir / "manifest.json").read_text())["protocol"]["name"]] = summary.drop(
            columns=[c for c in summary.columns if "utc" in c]
        )
    return out


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The paper's campaign of quickstart, fig1 and fig3, run to its end without a stop."""
    tmp = tmp_path_factory.mktemp("campaign")
    res = run_labflux("campaign", "run", _campaign_file(tmp), "--out", tmp / "out", "--quiet", timeout=200)
    assert res.returncode == 0, res.stderr
    return _only_folder(tmp / "out")


def test_a_campaign_runs_its_protocols_in_order_to_the_end(uninterrupted):
    events = _events(uninterrupted)
    assert [e["event"] for e in events][0] == "campaign_started"
    assert events[-1]["event"] == "campaign_finished"
    finished = [e["index"] for e in events if e["event"] == "run_finished" and e["status"] == "complete"]
    assert finished == [0, 1, 2]
    assert list(_data(uninterrupted)) == ["quickstart", "fig1_hole_diameter", "fig3_frequency_sweep"]
    assert (uninterrupted / "campaign.toml").read_text() == PAPER
    for run_dir in (uninterrupted / "runs").iterdir():
        assert json.loads((run_dir / "manifest.json").read_text())["status"] == "complete"


def test_a_campaign_killed_mid_run_resumes_to_the_same_data(tmp_path, uninterrupted):
    campaign = _campaign_file(tmp_path)
    out = tmp_path / "out"
    child = popen_labflux("campaign", "run", campaign, "--out", out, "--quiet")
    try:
        deadline_polls = 4000  # progress, not wall time: fig3's journal growing
        journal = None
        for _ in range(deadline_polls):
            runs = out.glob("*/runs/fig3_frequency_sweep-*/journal.jsonl")
            journal = next(iter(runs), None)
            if journal is not None and journal.read_text().count('"step_done"') >= 40:
                break
            assert child.poll() is None, "the campaign ended before it could be killed"
            time.sleep(0.01)
        assert journal is not None
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    folder = _only_folder(out)
    assert _events(folder)[-1]["event"] != "campaign_finished"
    res = run_labflux("campaign", "run", campaign, "--resume", folder, "--quiet", timeout=200)
    assert res.returncode == 0, res.stderr
    events = _events(folder)
    assert "campaign_resumed" in [e["event"] for e in events] and events[-1]["event"] == "campaign_finished"
    fig3_journal = next(folder.glob("runs/fig3_frequency_sweep-*/journal.jsonl")).read_text()
    assert '"resumed"' in fig3_journal  # the killed run was resumed, not started again
    assert len(list((folder / "runs").iterdir())) == 3
    again, first = _data(folder), _data(uninterrupted)
    assert list(again) == list(first)
    # the repeat the kill cut is acquired again after a settle from rest, as a resumed rig does: its
    # bed starts a few mg from where the uninterrupted run's did, which moves Φ by about 1e-6
    # (inside the default rtol of 1e-5) and the repeats' χ², which squares their differences over
    # their errors, by up to 3e-4 (seen once: 245.196 against 245.134)
    # (their tail probability, tiny there, by more: compared to 1e-6 absolute)
    scatter = ["repeat_chi2_dof", "repeat_excess_fraction"]
    for name in first:
        a, b = again[name], first[name]
        pd.testing.assert_frame_equal(a.drop(columns=[*scatter, "repeat_excess_p"]), b.drop(columns=[*scatter, "repeat_excess_p"]))
        pd.testing.assert_frame_equal(a[scatter], b[scatter], rtol=1e-3)
        pd.testing.assert_series_equal(a["repeat_excess_p"], b["repeat_excess_p"], rtol=0, atol=1e-6)


def test_the_dry_run_prints_the_visits_and_their_count_both_ways(tmp_path):
    text = PAPER + '\n[visits]\nbatch = true\nhours = "08:00-20:00"\nstart = "08:00"\n'
    res = run_labflux("campaign", "run", _campaign_file(tmp_path, text), "--dry-run", timeout=120)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    fig3 = next(line for line in lines if line.startswith("2. fig3_frequency_sweep"))
    as_needed, batched = (int(fig3.split("visits ")[1].split(" as needed")[0]), int(fig3.split(", ")[-1].split()[0]))
    assert batched < as_needed
    assert any(line.startswith("  day 1 08:00") for line in lines)  # the first visit at the start
    assert any("waited" in line for line in lines)  # a visit due in the night waits for 08:00
    assert "Dry run: nothing was driven" in lines[-1]
    assert not (tmp_path / "campaigns").exists()


@pytest.mark.parametrize(
    "text, words",
    [
        ('name = "x"\n[[run]]\nprotocol = "quickstart"\nspeed = 3\n', "speed"),
        ('name = "x"\n[[run]]\nprotocol = "no_such_protocol"\n', "no_such_protocol"),
        ('name = "x"\n', "run"),
        ('name = "a/b"\n[[run]]\nprotocol = "quickstart"\n', "name"),
        ('name = "x"\nbackend = "hardware"\n[[run]]\nprotocol = "quickstart"\n', "rig"),
    ],
)
def test_a_bad_campaign_file_is_one_line_and_exit_2(tmp_path, text, words):
    res = run_labflux("campaign", "run", _campaign_file(tmp_path, text), "--out", tmp_path / "out")
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and words in res.stderr
    assert not (tmp_path / "out").exists()


def test_a_campaign_resumes_only_with_its_own_file_and_not_twice(tmp_path):
    small = 'name = "small"\n[[run]]\nprotocol = "quickstart"\nrepeats = 1\nacquisition_s = 10\n'
    campaign = _campaign_file(tmp_path, small)
    assert run_labflux("campaign", "run", campaign, "--out", tmp_path / "out", "--quiet").returncode == 0
    folder = _only_folder(tmp_path / "out")
    other = _campaign_file(tmp_path, small.replace("repeats = 1", "repeats = 2"), "other.toml")
    res = run_labflux("campaign", "run", other, "--resume", folder)
    assert res.returncode == 2 and "not the campaign file this campaign started with" in res.stderr
    res = run_labflux("campaign", "run", campaign, "--resume", folder)
    assert res.returncode == 2 and "already complete" in res.stderr


def test_a_torn_last_line_of_the_campaign_journal_is_kept_aside(tmp_path):
    from labflux.campaigns.journal import CampaignEvent, CampaignJournal

    journal = CampaignJournal(tmp_path)
    journal.append(CampaignEvent.STARTED, name="x", sha256="0")
    with open(journal.path, "a") as f:
        f.write('{"event": "run_sta')  # the crash came mid-line
    assert [e["event"] for e in journal.events()] == ["campaign_started"]
    journal.append(CampaignEvent.RUN_STARTING, index=0)
    assert [e["event"] for e in journal.events()] == ["campaign_started", "run_starting"]
    assert (tmp_path / "campaign.jsonl.torn").read_text() == '{"event": "run_sta'


def test_a_run_folder_made_before_its_start_was_journaled_is_resumed_not_doubled(tmp_path):
    """A campaign killed between a run's folder and its run_started record: the folder is found."""
    small = 'name = "small"\n[[run]]\nprotocol = "quickstart"\nrepeats = 2\nacquisition_s = 10\n'
    campaign = _campaign_file(tmp_path, small)
    assert run_labflux("campaign", "run", campaign, "--out", tmp_path / "out", "--quiet").returncode == 0
    folder = _only_folder(tmp_path / "out")
    lines = (folder / "campaign.jsonl").read_text().splitlines()
    keep = [line for line in lines if json.loads(line)["event"] in ("campaign_started", "run_starting")]
    (folder / "campaign.jsonl").write_text("\n".join(keep) + "\n")
    res = run_labflux("campaign", "run", campaign, "--resume", folder, "--quiet")
    assert res.returncode == 0, res.stderr
    assert len(list((folder / "runs").iterdir())) == 1
    events = [e["event"] for e in _events(folder)]
    assert events[-3:] == ["run_started", "run_finished", "campaign_finished"]


def test_the_python_api_runs_a_campaign(tmp_path):
    small = (
        'name = "api"\n[[run]]\nprotocol = "quickstart"\nrepeats = 1\nacquisition_s = 10\n'
        '[[run]]\nprotocol = "quickstart"\nrepeats = 2\nacquisition_s = 10\nseed = 3\n'
    )
    done = labflux.campaign(_campaign_file(tmp_path, small), out=tmp_path / "out", progress=False)
    assert done.status == "complete" and len(done.runs) == 2
    assert [len(r.summary) for r in done.runs] == [4, 4]
    assert [int(r.summary["n_repeats"].iloc[0]) for r in done.runs] == [1, 2]
    assert done.runs[1].manifest["seed"] == 3


# -- the campaign's resume, in process (the runner's decisions, over real runs of the sim rig) -----
SMALL = (
    'name = "small"\n[[run]]\nprotocol = "quickstart"\nrepeats = 1\nacquisition_s = 10\n'
    '[[run]]\nprotocol = "quickstart"\nrepeats = 1\nacquisition_s = 10\nseed = 3\n'
)


def _execute(prepared, *, out, announce):
    from labflux.running.progress import NullProgress
    from labflux.running.session import execute_run

    return execute_run(prepared, out=out, announce=announce, progress=NullProgress())


def _interrupted_at(index: int, journal_start: bool = True):
    """An ``execute`` that runs the campaign's runs and is stopped at run ``index``: before it
    starts (``journal_start``) or after it completed, its folder never journaled (killed between)."""
    calls = []

    def execute(prepared, *, out, announce):
        calls.append(prepared)
        if len(calls) - 1 == index:
            if journal_start:
                raise KeyboardInterrupt
            _execute(prepared, out=out, announce=lambda run_dir: None)
            raise RuntimeError("killed after the run, before its start was journaled")
        return _execute(prepared, out=out, announce=announce)

    return execute


def test_a_campaign_stopped_at_a_run_says_why_and_how_to_resume_and_resumes_only_what_is_left(tmp_path):
    from labflux.campaigns.runner import run_campaign

    campaign = _campaign_file(tmp_path, SMALL)
    said: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        run_campaign(campaign, out=tmp_path / "out", execute=_interrupted_at(1), say=said.append)
    folder = _only_folder(tmp_path / "out")
    assert said[-1] == f"Campaign stopped at run 1. Resume the campaign with:\n  labflux campaign run {campaign} --resume {folder}"
    stopped = _events(folder)[-1]
    assert stopped["event"] == "campaign_stopped" and stopped["index"] == 1 and stopped["why"] == "interrupted"
    assert (folder / "campaign.toml").read_bytes() == campaign.read_bytes()
    first = [e["run_dir"] for e in _events(folder) if e["event"] == "run_started"]
    assert len(first) == 1
    said.clear()
    done = run_campaign(campaign, resume=folder, execute=_execute, say=said.append)
    assert done.status == "complete" and len(done.run_dirs) == 2 and done.run_dirs[0] == folder / first[0]
    assert f"0. complete already: {folder / first[0]}" in said and said[-1] == f"Campaign complete: 2 runs in {folder}"
    events = [e["event"] for e in _events(folder)]
    assert events.count("campaign_resumed") == 1 and events.count("campaign_finished") == 1
    assert events.count("run_starting") == 3 and len(list((folder / "runs").iterdir())) == 2
    with pytest.raises(UserError, match="already complete"):
        run_campaign(campaign, resume=folder, execute=_execute)


def test_a_run_that_failed_stops_the_campaign_with_its_error_and_a_run_done_before_its_start_was_journaled_is_kept(
    tmp_path,
):
    from labflux.campaigns.runner import run_campaign

    campaign = _campaign_file(tmp_path, SMALL)
    with pytest.raises(RuntimeError):
        run_campaign(campaign, out=tmp_path / "out", execute=_interrupted_at(0, journal_start=False))
    folder = _only_folder(tmp_path / "out")
    stopped = _events(folder)[-1]
    assert stopped["why"] == "RuntimeError: killed after the run, before its start was journaled"
    (orphan,) = (folder / "runs").iterdir()
    (folder / "runs" / "not-a-run").mkdir()  # a stray folder beside it is no run of the campaign
    said: list[str] = []
    runs_executed = []

    def execute(prepared, *, out, announce):
        runs_executed.append(prepared.resume_dir)
        return _execute(prepared, out=out, announce=announce)

    done = run_campaign(campaign, resume=folder, execute=execute, say=said.append)
    assert done.run_dirs[0] == orphan and len(runs_executed) == 1 and runs_executed[0] is None  # only run 1 ran
    assert f"0. complete already: {orphan}" in said
    started = [e for e in _events(folder) if e["event"] in ("run_started", "run_finished") and e["index"] == 0]
    assert [(e["event"], e.get("run_dir"), e.get("status")) for e in started] == [
        ("run_started", str(orphan.relative_to(folder)), None),
        ("run_finished", None, "complete"),
    ]


def test_a_run_stopped_in_its_folder_is_resumed_in_that_folder_and_the_campaign_s_journal_names_its_runs(tmp_path):
    from datetime import datetime

    from labflux.campaigns.runner import run_campaign

    campaign = _campaign_file(tmp_path, SMALL)
    calls = []

    def stopped_in_its_folder(prepared, *, out, announce):
        calls.append(prepared)
        if len(calls) < 2:
            return _execute(prepared, out=out, announce=announce)

        from labflux.running.progress import NullProgress
        from labflux.running.session import execute_run

        class CtrlC(NullProgress):
            def repeat_done(self, point, repeat, flux_kg_s):
                raise KeyboardInterrupt  # Ctrl-C after the run's first repeat

        return execute_run(prepared, out=out, announce=announce, progress=CtrlC())

    with pytest.raises(KeyboardInterrupt):
        run_campaign(campaign, out=tmp_path / "out", execute=stopped_in_its_folder)
    folder = _only_folder(tmp_path / "out")
    started = {e["index"]: e["run_dir"] for e in _events(folder) if e["event"] == "run_started"}
    assert sorted(started) == [0, 1]
    resumed = []

    def execute(prepared, *, out, announce):
        resumed.append(prepared.resume_dir)
        return _execute(prepared, out=out, announce=announce)

    done = run_campaign(campaign, resume=folder, execute=execute)
    assert resumed == [folder / started[1]] and done.run_dirs == [folder / started[0], folder / started[1]]
    assert len(list((folder / "runs").iterdir())) == 2  # resumed in its folder, never started again
    events = _events(folder)
    assert events[-1]["event"] == "campaign_finished" and events[-1]["runs"] == [started[0], started[1]]
    first = events[0]
    assert first["event"] == "campaign_started" and first["name"] == "small" and first["source"] == str(campaign)
    assert first["runs"] == ["quickstart", "quickstart"] and len(first["sha256"]) == 64
    assert all(datetime.fromisoformat(e["utc"]).tzinfo is not None for e in events)


def test_a_campaign_s_rig_file_beside_it_is_the_rig_its_runs_are_prepared_on(tmp_path):
    from labflux.campaigns.runner import Campaign

    (tmp_path / "rigs").mkdir()
    (tmp_path / "rigs" / "bench.toml").write_text("[uncertainty]\nhole_diameter_tolerance_mm = 0.0\n")
    campaign = Campaign.load(_campaign_file(tmp_path, 'name = "x"\nrig = "rigs/bench.toml"\n' + SMALL.split("\n", 1)[1]))
    assert campaign.rig == str((tmp_path / "rigs" / "bench.toml").resolve())
    prepared = campaign.prepare(campaign.entries[0])
    assert prepared.backend.spec.uncertainty.hole_diameter_tolerance_mm == 0.0
    default = Campaign.load(_campaign_file(tmp_path, SMALL, "plain.toml"))
    assert default.rig is None and default.prepare(default.entries[0]).backend.spec.uncertainty.hole_diameter_tolerance_mm > 0


def test_the_dry_run_in_process_says_each_run_the_campaign_its_visits_and_their_summary(tmp_path):
    from labflux.campaigns.runner import Campaign, campaign_timetable, dry_run

    text = PAPER + '\n[visits]\nbatch = true\nhours = "08:00-20:00"\nstart = "08:00"\n'
    said: list[str] = []
    dry_run(_campaign_file(tmp_path, text), said.append)
    table = campaign_timetable(Campaign.load(tmp_path / "campaign.toml"))
    assert table.visits_summary and said[-2] == table.visits_summary and said[-1].startswith("Dry run: nothing")
    assert said[: len(table.run_lines)] == table.run_lines and "Timetable of visits:" in said
    fig3 = table.run_lines[2]
    as_needed, batched = (int(fig3.split("visits ")[1].split(" as needed")[0]), int(fig3.split(", ")[-1].split()[0]))
    assert fig3.startswith("2. fig3_frequency_sweep") and batched < as_needed
    assert table.campaign_line.startswith("Campaign paper: 3 runs, ")
    assert table.to_json() == {"schema": 1, "runs": table.run_lines, "campaign": table.campaign_line,
                               "visits": table.visit_lines, "summary": table.visits_summary}
    quiet = campaign_timetable(Campaign.load(_campaign_file(tmp_path, SMALL, "small.toml")))
    if not quiet.visit_lines:  # no visit planned: no summary, null in the page's JSON
        assert quiet.to_json()["summary"] is None


def test_a_campaign_writes_its_timetable_and_each_campaign_gets_its_own_folder(tmp_path):
    import re

    from labflux.campaigns.runner import Campaign, _new_folder, campaign_timetable, run_campaign

    campaign = _campaign_file(tmp_path, SMALL)
    done = run_campaign(campaign, out=tmp_path / "out", execute=_execute)
    table = json.loads((done.path / "timetable.json").read_text())
    now = campaign_timetable(Campaign.load(campaign)).to_json()  # its clock starts now: times may differ
    assert (table["schema"], table["runs"], table["campaign"]) == (now["schema"], now["runs"], now["campaign"])
    assert len(table["visits"]) == len(now["visits"]) > 1 and table["summary"].split(":")[0] == now["summary"].split(":")[0]
    assert re.fullmatch(r"small-\d{8}-\d{6}", done.path.name)
    again = _new_folder(tmp_path / "out", "small")  # the same out folder, maybe the same second
    assert again != done.path and again.parent == tmp_path / "out"
    assert re.fullmatch(r"small-\d{8}-\d{6}(-\d+)?", again.name)


def test_the_campaign_s_end_is_told_to_the_rig_s_notify_channels(tmp_path, monkeypatch):
    from types import SimpleNamespace

    import labflux.running.notify as notify
    from labflux.campaigns.runner import Campaign, _tell_the_end

    told = []

    class Recorder:
        def __init__(self, store, spec):
            told.append(("opened", spec))

        def tell(self, title, body):
            told.append((title, body))

        def close(self):
            told.append("closed")

    monkeypatch.setattr(notify, "Notifications", Recorder)
    campaign = Campaign.load(_campaign_file(tmp_path, SMALL))
    channels = SimpleNamespace(urls=["json://localhost"])
    _tell_the_end(campaign, tmp_path / "folder", 2, SimpleNamespace(notify=channels))
    assert told == [("opened", channels), ("campaign small complete", f"2 runs in {tmp_path / 'folder'}"), "closed"]
    told.clear()
    _tell_the_end(campaign, tmp_path / "folder", 2, SimpleNamespace(notify=SimpleNamespace(urls=[])))
    assert told == []  # no channel: nothing opened


def test_a_damaged_line_of_the_campaign_journal_is_named(tmp_path):
    from labflux.campaigns.journal import CampaignEvent, CampaignJournal
    from labflux.errors import DataError

    journal = CampaignJournal(tmp_path)
    journal.append(CampaignEvent.STARTED, name="x", sha256="0")
    with open(journal.path, "a") as f:
        f.write("not json\n")
    with pytest.raises(DataError, match=r"campaign.jsonl: line 2 is not JSON: the campaign journal is damaged"):
        journal.events()
    journal.path.write_text('{"event": "campaign_started"}\n[1, 2]\n')
    with pytest.raises(DataError, match=r"campaign.jsonl: line 2 is not a campaign event"):
        journal.state()
