"""A run folder written before the journal's typed schema keeps working: read, verified, watched,
served and resumed by this code.

The fixture (``fixtures/old_run/``, see ``fixtures/README.md``) was written by commit 43c1164
(``fixtures/make_old_run.py``): a simulated run of ``fixtures/old_run.toml`` with
``--acquisition-s 20``, stopped by Ctrl-C during its fourth acquisition (point 1, repeat 1):
three repeats finished, the fourth's m(t) kept as ``.csv.part``; a schema 1 journal (no
``schema`` field). Each test works on a copy of it.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import pandas as pd
import pytest

import labflux
from labflux.cli import main
from labflux.protocol.labtime import LabTime
from labflux.protocol.plan import make_plan
from labflux.protocol.spec import load_protocol
from labflux.protocol.summary import summary_rows
from labflux.rigspec import RigSpec
from labflux.store import SUMMARY_COLUMNS, SUMMARY_UTC_COLUMNS, read_journal
from labflux.store.contract import BUDGET_COLUMNS
from labflux.store.records import (
    BEGIN_EVENTS,
    SCHEMA_VERSION,
    UNVERSIONED_SCHEMA,
    Event,
    RepeatRecord,
    RunBegun,
    RunStopped,
    parse_event,
    steps_done,
)
from labflux.watch import read_frame

FIXTURES = Path(__file__).resolve().parent / "fixtures"
PROTOCOL = FIXTURES / "old_run.toml"
#: the options the fixture's run was started with (a resume must give the same)
OPTIONS = ["--acquisition-s", "20"]
ACQUISITION_S = 20.0
FINISHED = {(0, 0), (0, 1), (1, 0)}  #: the repeats finished before the Ctrl-C


@pytest.fixture
def old_run(tmp_path) -> Path:
    """A copy of the fixture's run folder, in a folder of its own (as ``labflux serve`` lists)."""
    (src,) = [p for p in (FIXTURES / "old_run").iterdir() if p.is_dir()]
    dst = tmp_path / "runs" / src.name
    shutil.copytree(src, dst)
    return dst


def _events(run_dir: Path) -> list[dict]:
    return read_journal(run_dir)


def _summary_without_utc(run_dir: Path) -> list[list[str]]:
    rows = [line.split(",") for line in (run_dir / "summary.csv").read_text().splitlines()]
    drop = [i for i, name in enumerate(rows[0]) if name.strip('"') in SUMMARY_UTC_COLUMNS]
    return [[cell for i, cell in enumerate(row) if i not in drop] for row in rows]


def test_the_fixture_is_a_schema_1_journal_of_an_interrupted_run():
    """What the tests below rely on: the fixture is what the old code wrote, unchanged."""
    (run_dir,) = [p for p in (FIXTURES / "old_run").iterdir() if p.is_dir()]
    events = _events(run_dir)
    assert not any("schema" in e for e in events)
    (begun,) = [parse_event(e) for e in events if e["event"] in BEGIN_EVENTS]
    assert begun.schema == UNVERSIONED_SCHEMA == 1
    assert json.loads((run_dir / "manifest.json").read_text())["commit"].startswith("43c1164")
    assert (run_dir / "data" / "p001_r01.csv.part").is_file()
    end = parse_event(events[-1])
    assert isinstance(end, RunStopped) and end.event == Event.INTERRUPTED and end.shaker_state == "off"


def test_it_is_read_as_typed_records_and_as_a_run(old_run):
    events = _events(old_run)
    (begun,) = [parse_event(e) for e in events if e["event"] in BEGIN_EVENTS]
    assert begun == RunBegun(first_step=0, n_steps=7, schema=1)
    repeats = {r.key: r for r in steps_done(events) if isinstance(r, RepeatRecord)}
    assert set(repeats) == FINISHED
    assert all(isinstance(r, RepeatRecord) and r.flux_kg_s > 0 and r.file == f"p{p:03d}_r{k:02d}"
               and r.segment == 0 and r.quality == "ok" for (p, k), r in repeats.items())
    # the summary this code makes of the old records is the one the old code wrote
    plan = make_plan(load_protocol(PROTOCOL).with_overrides(acquisition_s=ACQUISITION_S), RigSpec())
    rows = pd.DataFrame(summary_rows(plan, repeats)).drop(columns=["point_findings"])
    written = pd.read_csv(old_run / "summary.csv")
    # ... with the uncertainty budget's columns besides (labflux.analysis.budget), which it predates
    assert tuple(rows.columns) == SUMMARY_COLUMNS
    assert tuple(written.columns) == tuple(c for c in SUMMARY_COLUMNS if c not in BUDGET_COLUMNS)
    rows = rows[list(written.columns)]
    rows["quality_notes"] = rows["quality_notes"].astype(float)  # None: an empty cell, read back as NaN
    pd.testing.assert_frame_equal(rows.drop(columns=list(SUMMARY_UTC_COLUMNS)),
                                  written.drop(columns=list(SUMMARY_UTC_COLUMNS)), check_dtype=False)
    # lab time: the prepare step, and three repeats with the settles they measured
    lab = LabTime.of_journal(events, ACQUISITION_S)
    assert lab.acquiring_s == 3 * ACQUISITION_S and lab.operator_s == 600.0
    assert lab.settling_s == pytest.approx(repeats[(1, 0)].settle_s)

    run = labflux.open_run(old_run)
    assert run.status == "interrupted"
    assert run.summary["n_repeats"].tolist() == [2, 1, 0]
    mt = run.mt(point=1, repeat=0)
    assert len(mt) == 200 and mt.attrs["labflux"]["flux_kg_s"] == repeats[(1, 0)].flux_kg_s
    with pytest.raises(labflux.UserError, match="no m.t. file for point 1, repeat 1"):
        run.mt(point=1, repeat=1)  # only its .csv.part: the repeat did not finish


def test_it_verifies_intact_as_a_schema_1_journal(old_run, capsys):
    assert main(["verify", str(old_run)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == [f"{old_run}: intact (9 file(s) match their checksums)",
                   "  note: journal.jsonl: schema 1 (written before labflux declared its journal's schema), "
                   "read as such",
                   "  note: journal.jsonl: not chained (written before v3): an edited or deleted record cannot be "
                   "found"]


def test_it_is_watched(old_run, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # the frame's lines unbroken
    frame = read_frame(old_run)
    assert (frame.status, frame.acquisitions_done, frame.n_acquisitions) == ("interrupted", 3, 6)
    assert frame.current is not None and (frame.current.point, frame.current.repeat) == (1, 1)
    assert frame.current.in_progress  # the .csv.part the Ctrl-C left
    assert [(p.point, p.n_repeats) for p in frame.points] == [(0, 2), (1, 1)]
    assert frame.flagged == [] and frame.operator_wait is None
    assert frame.lab_done_s == pytest.approx(LabTime.of_journal(_events(old_run), ACQUISITION_S).total_s
                                             + float(frame.current.t_s[-1]))
    assert frame.wall_elapsed_s is not None and frame.eta_s is None
    assert main(["watch", str(old_run), "--once"]) == 0
    out = capsys.readouterr().out
    assert "status interrupted (interrupted by the user)" in out and "repeats done 3/6" in out


def test_it_is_served(old_run):
    pytest.importorskip("starlette", reason="labflux[web] is not installed")
    pytest.importorskip("httpx", reason="httpx (the test extra) is not installed")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from starlette.testclient import TestClient
    from labflux.web.app import create_app

    token = "t0k3n-" + "b" * 40
    app = create_app([old_run.parent], token, 8765, False)
    with TestClient(app, base_url="http://127.0.0.1:8765") as client:
        headers = {"Authorization": f"Bearer {token}"}
        (row,) = client.get("/api/runs", headers=headers).json()["runs"]
        assert (row["id"], row["status"], row["acquisitions_done"]) == (old_run.name, "interrupted", 3)
        detail = client.get(f"/api/runs/{old_run.name}", headers=headers)
        assert detail.status_code == 200
        body = detail.json()
        assert [(p["point"], p["n_repeats"]) for p in body["points"]] == [(0, 2), (1, 1)]
        assert body["current"]["stem"] == "p001_r01" and body["current"]["in_progress"]
        assert body["operator_waiting"] is False and body["flagged"] == []
        assert client.get(f"/runs/{old_run.name}", headers=headers).status_code == 200


def test_it_resumes_to_the_summary_of_an_uninterrupted_run_and_its_journal_reads_schema_1_then_2(old_run, tmp_path,
                                                                                                  capsys):
    kept = {p.name: p.read_bytes() for p in (old_run / "data").glob("*.parquet")}
    assert main(["run", str(PROTOCOL), *OPTIONS, "--resume", str(old_run), "--quiet"]) == 0
    assert main(["run", str(PROTOCOL), *OPTIONS, "--out", str(tmp_path / "ref"), "--quiet"]) == 0
    (ref,) = (tmp_path / "ref").iterdir()
    assert json.loads((old_run / "manifest.json").read_text())["status"] == "complete"
    for name, data in kept.items():  # the old repeats kept as they were, not acquired again
        assert (old_run / "data" / name).read_bytes() == data
    assert _summary_without_utc(old_run) == _summary_without_utc(ref)
    pd.testing.assert_frame_equal(
        pd.read_parquet(old_run / "summary.parquet").drop(columns=list(SUMMARY_UTC_COLUMNS)),
        pd.read_parquet(ref / "summary.parquet").drop(columns=list(SUMMARY_UTC_COLUMNS)))

    events = _events(old_run)
    begun = [parse_event(e) for e in events if e["event"] in BEGIN_EVENTS]
    assert [(b.event, b.schema, b.first_step) for b in begun] == [(Event.STARTED, 1, 0),
                                                                 (Event.RESUMED, SCHEMA_VERSION, 4)]
    assert {r.key for r in steps_done(events) if isinstance(r, RepeatRecord)} == {(p, r) for p in range(3) for r in range(2)}
    assert parse_event(events[-1]).EVENT == Event.FINISHED
    capsys.readouterr()
    assert main(["verify", str(old_run)]) == 0
    assert capsys.readouterr().out.splitlines()[1:] == [
        "  note: journal.jsonl: schema 1 (written before labflux declared its journal's schema), read as such; "
        f"schema {SCHEMA_VERSION} from its resume at step 4",
        "  note: journal.jsonl: lines 1-19 not chained (written before v3); chained from line 20 on"]
