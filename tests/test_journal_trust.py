"""Issue 30, data you can trust: the journal as the root of trust (its hash chain and head), a
lost journal never taken for a fresh start, a torn last line set aside, a complete run's damaged
repeat redone (sim) or refused (hardware), and readers that say "incomplete" (files missing) and
"stopped" (its process gone) instead of "complete" and "running".

Each case plants the damage in a copy of one finished simulated run (the small protocol, 3
points × 3 repeats) and asks every reader: ``labflux verify``, ``open_run``, ``analyze``,
``watch``'s frame, the web list's row and ``run --resume``; a refused resume changes no byte."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import time
from pathlib import Path

import pandas as pd
import pytest

import labflux
from conftest import SMALL_PROTOCOL, popen_labflux, run_labflux, sigint_default
from journal_edits import delete_record, edit_record, index_of, journal_lines, swap_records, write_lines
from labflux.cli import main
from labflux.store import SUMMARY_UTC_COLUMNS, RunStore, read_journal
from labflux.store.verify import verify_run
from labflux.watch import read_frame
from labflux.web.catalog import Catalog
from labflux.web.views import read_row


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished simulated run of the small protocol, and its protocol file."""
    base = tmp_path_factory.mktemp("finished")
    proto = base / "small.toml"
    proto.write_text(SMALL_PROTOCOL)
    res = run_labflux("run", proto, "--out", base / "runs", "--quiet")
    assert res.returncode == 0, res.stderr
    (run,) = (base / "runs").iterdir()
    return run, proto


@pytest.fixture
def run_copy(finished, tmp_path):
    run, _ = finished
    return Path(shutil.copytree(run, tmp_path / "runs" / run.name, symlinks=True))


def _hashes(run: Path) -> dict[str, str]:
    """Every file of the folder, by path, with its SHA-256."""
    return {p.relative_to(run).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run.rglob("*")) if p.is_file()}


def _row(run: Path) -> dict:
    (ref,) = [r for r in Catalog([run.parent]).runs() if r.run_id == run.name]
    return read_row(ref)


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def _first_acquire(run: Path) -> int:
    return index_of(run, lambda e: e.get("event") == "step_done" and e.get("kind") == "acquire")


def _edit_flux(run: Path) -> None:
    k = _first_acquire(run)
    flux = json.loads(journal_lines(run)[k])["flux_kg_s"]
    edit_record(run, k, flux_kg_s=flux * 10)


def _delete_a_repeat(run: Path) -> None:
    delete_record(run, _first_acquire(run))


def _insert_a_line(run: Path) -> None:
    lines = journal_lines(run)
    lines.insert(5, json.dumps({"event": "log", "utc": "2026-12-25T00:00:00+00:00", "text": "by hand"}).encode())
    write_lines(run, lines)


def _reorder(run: Path) -> None:
    swap_records(run, _first_acquire(run))


def _checksums_deleted_then_data_doubled(run: Path) -> None:
    """Issue 30: deleting the checksum records and doubling a repeat's masses in both its files
    passed everything."""
    write_lines(run, [line for line in journal_lines(run) if json.loads(line)["event"] != "file"])
    mt = run / "data" / "p000_r00.parquet"
    frame = pd.read_parquet(mt)
    frame["mass_kg"] *= 2
    frame.to_parquet(mt)
    csv = run / "data" / "p000_r00.csv"
    head, body = csv.read_text().split("\n", 1)
    table = pd.read_csv(csv, comment="#")
    table["mass_kg"] *= 2
    csv.write_text(head + "\n" + table.to_csv(index=False))


def _cut_the_tail(run: Path) -> None:
    write_lines(run, journal_lines(run)[:-6])


def _emptied(run: Path) -> None:
    (run / "journal.jsonl").write_bytes(b"")


def _deleted(run: Path) -> None:
    (run / "journal.jsonl").unlink()


#: (plant, what verify names in the journal); the line numbers are 1-based
CHAIN_CASES = {
    "record edited": (_edit_flux, r"line \d+ edited \(line \d+ links to another record\)"),
    "record deleted": (_delete_a_repeat, r"record \d+ deleted before line \d+"),
    "line inserted": (_insert_a_line, r"line 6 has no link to the record before it"),
    "records reordered": (_reorder, r"line \d+ is out of place: it follows line \d+ in the chain"),
    "checksums deleted, data doubled": (_checksums_deleted_then_data_doubled, r"record.* deleted"),
    "tail cut": (_cut_the_tail, r"cut short: it holds \d+ whole line\(s\) where manifest.json counted \d+"),
}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("case", list(CHAIN_CASES))
def test_a_journal_edited_by_hand_is_named_by_verify_and_refused_by_every_reader(run_copy, finished, case, capsys):
    _, proto = finished
    plant, named = CHAIN_CASES[case]
    plant(run_copy)
    before = _hashes(run_copy)

    report = verify_run(run_copy)
    assert not report.intact
    problems = [what for name, what in report.problems if name == "journal.jsonl"]
    assert any(re.search(named, p) for p in problems), report.lines()
    assert main(["verify", str(run_copy)]) == 1
    capsys.readouterr()

    with pytest.raises(labflux.DataError, match="broken hash chain"):
        labflux.open_run(run_copy)
    with pytest.raises(labflux.DataError, match="broken hash chain"):
        read_frame(run_copy)
    row = _row(run_copy)
    assert row["status"] == "unreadable" and "broken hash chain" in row["error"]
    assert main(["analyze", str(run_copy), "--no-mt-figures"]) == 2
    assert "broken hash chain" in _one_line(capsys)
    assert main(["watch", "--once", str(run_copy)]) == 2
    assert "broken hash chain" in _one_line(capsys)
    assert main(["run", str(proto), "--resume", str(run_copy), "--quiet"]) == 2
    assert "broken hash chain" in _one_line(capsys)
    assert _hashes(run_copy) == before  # nothing written, nothing overwritten


@pytest.mark.timeout(300)
@pytest.mark.parametrize("plant, what", [(_deleted, "missing"), (_emptied, "empty (0 bytes)")])
def test_a_lost_journal_beside_finished_files_is_damage_never_a_fresh_start(run_copy, finished, plant, what, capsys):
    _, proto = finished
    store = RunStore.open_existing(run_copy)
    store.update_manifest(status="interrupted")  # resumable, as a run stopped at its end would be
    store.close()
    plant(run_copy)
    before = _hashes(run_copy)
    assert main(["run", str(proto), "--resume", str(run_copy), "--quiet"]) == 2
    line = _one_line(capsys)
    assert line.startswith(f"labflux: error: --resume {run_copy}: journal.jsonl is {what} beside 20 finished data "
                           f"file(s) (summary.parquet, summary.csv, data/p000_r00.csv and 17 more)"), line
    assert "nothing was changed" in line
    assert _hashes(run_copy) == before
    assert main(["verify", str(run_copy)]) == 1
    out = capsys.readouterr().out
    assert f"journal.jsonl: {what}, beside 20 finished data file(s): the run's record is lost" in out


@pytest.mark.timeout(300)
def test_resume_keeps_every_finished_file_whatever_was_planted(finished, tmp_path, capsys):
    """Every planted case, on the sim rig: refused in one line with no byte changed, or (a data
    file deleted) redone with every other file's bytes kept; the counts are the issue's figures."""
    run, proto = finished
    cases = {**{k: v[0] for k, v in CHAIN_CASES.items()}, "journal deleted": _deleted, "journal emptied": _emptied}
    caught, kept, files, missed = 0, 0, 0, []
    for n, (case, plant) in enumerate(cases.items()):
        copy = Path(shutil.copytree(run, tmp_path / f"c{n}" / run.name, symlinks=True))
        store = RunStore.open_existing(copy)
        store.update_manifest(status="interrupted")
        store.close()
        plant(copy)
        before = _hashes(copy)
        code = main(["run", str(proto), "--resume", str(copy), "--quiet"])
        capsys.readouterr()
        caught += code == 2
        if code != 2:
            missed.append(case)
        after = _hashes(copy)
        finished_files = [p for p in before if p.startswith("data/") or p.startswith("summary")]
        files += len(finished_files)
        kept += sum(after.get(p) == before[p] for p in finished_files)
    print(f"planted {len(cases)}, refused {caught}; finished files kept byte for byte: {kept} of {files}")
    assert (caught, kept) == (len(cases), files), (missed, kept, files)
    # a finished repeat's file deleted: redone on the sim rig, the others' bytes all kept
    copy = Path(shutil.copytree(run, tmp_path / "deleted" / run.name, symlinks=True))
    store = RunStore.open_existing(copy)
    store.update_manifest(status="interrupted")
    store.close()
    (copy / "data" / "p002_r01.csv").unlink()
    before = _hashes(copy)
    assert main(["run", str(proto), "--resume", str(copy), "--quiet"]) == 0
    after = _hashes(copy)
    kept_bytes = set(after.values())
    assert all(h in kept_bytes for p, h in before.items() if p.startswith("data/")), "a finished file was lost"
    assert verify_run(copy).intact


@pytest.mark.timeout(300)
def test_a_torn_last_line_is_set_aside_on_resume_and_the_run_verifies_intact(run_copy, finished, capsys):
    _, proto = finished
    store = RunStore.open_existing(run_copy)
    store.update_manifest(status="interrupted")
    store.close()
    torn = b'{"event": "step_done", "utc": "2026-12-25T06:00:00+00:00", "step": 4, "ki'
    with open(run_copy / "journal.jsonl", "ab") as fh:
        fh.write(torn)  # a crash in the middle of a write
    assert main(["run", str(proto), "--resume", str(run_copy), "--quiet"]) == 0
    assert (run_copy / "journal.jsonl.torn").read_bytes() == torn
    assert "its last line was torn by a crash" in (run_copy / "run.log").read_text()
    assert torn not in (run_copy / "journal.jsonl").read_bytes()
    report = verify_run(run_copy)
    assert report.intact, report.lines()
    assert not any("torn" in n for n in report.notes)
    assert labflux.open_run(run_copy).status == "complete"


def _overwrite_64_bytes(path: Path, offset: int = 200) -> None:
    data = bytearray(path.read_bytes())
    data[offset:offset + 64] = b"\x7f" * 64
    path.write_bytes(bytes(data))


@pytest.mark.timeout(300)
def test_a_complete_run_with_a_damaged_repeat_is_repaired_on_the_sim_rig(run_copy, finished, capsys):
    reference, proto = finished
    damaged = run_copy / "data" / "p002_r01.parquet"
    _overwrite_64_bytes(damaged)
    bad = damaged.read_bytes()
    with pytest.raises(labflux.DataError, match="p002_r01.parquet"):
        labflux.open_run(run_copy)  # damaged: refused by the readers until it is redone
    assert main(["run", str(proto), "--resume", str(run_copy), "--quiet"]) == 0
    assert (run_copy / "data" / "p002_r01.damaged1.parquet").read_bytes() == bad  # kept, never deleted
    report = verify_run(run_copy)
    assert report.intact, report.lines()
    pd.testing.assert_frame_equal(
        pd.read_parquet(run_copy / "summary.parquet").drop(columns=list(SUMMARY_UTC_COLUMNS)),
        pd.read_parquet(reference / "summary.parquet").drop(columns=list(SUMMARY_UTC_COLUMNS)))
    assert [e["damaged"] for e in read_journal(run_copy) if e["event"] == "rewound"] == [["data/p002_r01.parquet"]]
    assert labflux.open_run(run_copy).status == "complete"


@pytest.mark.timeout(120)
def test_a_complete_run_with_a_damaged_repeat_on_hardware_is_refused_naming_the_repeat(run_copy, finished, tmp_path,
                                                                                           capsys):
    _, proto = finished
    store = RunStore.open_existing(run_copy)
    store.update_manifest(backend="hardware")
    store.close()
    _overwrite_64_bytes(run_copy / "data" / "p001_r02.parquet")
    before = _hashes(run_copy)
    argv = ["run", str(proto), "--backend", "hardware", "--rig", str(tmp_path / "no-rig.toml"), "--resume",
            str(run_copy)]
    assert main(argv) == 2
    assert _one_line(capsys) == (
        f"labflux: error: --resume {run_copy}: this run is complete but its repeat point 1, repeat 2 "
        f"(data/p001_r02.parquet) is damaged: its SHA-256 is not the one the run recorded; on hardware a damaged "
        f"repeat is not redone by itself (labflux verify {run_copy} lists the damage)")
    assert _hashes(run_copy) == before


def _drop_data(run: Path) -> None:
    shutil.rmtree(run / "data")


MISSING_CASES = {
    "an m(t) file": (lambda run: (run / "data" / "p001_r00.csv").unlink(), "1 file missing (data/p001_r00.csv)"),
    "data/": (_drop_data, "19 files missing (data/, data/p000_r00.parquet, data/p000_r00.csv and 16 more)"),
    "the journal": (_deleted, "1 file missing (journal.jsonl)"),
    "the summaries": (lambda run: [(run / n).unlink() for n in ("summary.csv", "summary.parquet")],
                      "2 files missing (summary.parquet, summary.csv)"),
}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("case", list(MISSING_CASES))
def test_a_complete_run_missing_files_is_incomplete_for_every_reader(run_copy, case, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")  # watch cuts its lines to the terminal's width
    plant, text = MISSING_CASES[case]
    plant(run_copy)
    run = labflux.open_run(run_copy)
    assert run.status == "incomplete"
    assert run.standing.text() == f"incomplete: {text}"
    frame = read_frame(run_copy)
    assert frame.status == "incomplete" and frame.status_text == f"incomplete: {text}"
    row = _row(run_copy)
    assert row["status"] == "incomplete" and row["status_text"] == f"incomplete: {text}"
    assert main(["watch", "--once", str(run_copy)]) == 0
    assert f"status incomplete: {text}" in capsys.readouterr().out
    if case == "an m(t) file":
        assert main(["analyze", str(run_copy), "--no-mt-figures", "--out", str(run_copy.parent / "an")]) == 0
        assert f"labflux: warning: {run_copy}: incomplete: {text}" in capsys.readouterr().err
        assert f"incomplete: {text}" in (run_copy.parent / "an" / "report.md").read_text()
    assert main(["verify", str(run_copy)]) == 1


@pytest.mark.timeout(300)
def test_a_run_killed_by_sigkill_is_stopped_not_running_with_its_resume_command(finished, tmp_path, capsys,
                                                                                monkeypatch):
    """A real child process runs the protocol paced (slow enough to be killed mid-way); kill -9
    leaves its manifest ``running``; every reader says "stopped (its process is gone)" with the
    resume command, never an ETA, and the command resumes it."""
    _, proto = finished
    out = tmp_path / "runs"
    child = popen_labflux("run", proto, "--out", out, "--speed", "20", "--quiet")
    try:
        run = None
        while child.poll() is None:  # the run's progress is the deadline: its first repeat journaled
            runs = list(out.glob("*/journal.jsonl"))
            if runs and any(e.get("event") == "step_done" and e.get("kind") == "acquire"
                            for e in _events_so_far(runs[0])):
                run = runs[0].parent
                break
            time.sleep(0.05)
        assert run is not None, "the child ended before its first repeat"
        frame = read_frame(run)
        assert frame.status == "running" and frame.eta_s is not None  # live: its process holds the lock
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=30)
    assert json.loads((run / "manifest.json").read_text())["status"] == "running"  # as kill -9 left it
    frame = read_frame(run)
    assert frame.status == "stopped" and frame.eta_s is None and frame.idle_s is None
    command = frame.resume_command
    assert command is not None and command.startswith("labflux run ") and command.endswith(f"--resume {run}")
    assert frame.status_text == f"stopped (its process is gone; resume with: {command})"
    assert labflux.open_run(run).status == "stopped"
    row = _row(run)
    assert row["status"] == "stopped" and row["eta_s"] is None and "its process is gone" in row["reason"]
    monkeypatch.setenv("COLUMNS", "400")  # watch cuts its lines to the terminal's width
    assert main(["watch", "--once", str(run)]) == 0
    shown = capsys.readouterr().out
    assert f"status stopped (its process is gone; resume with: {command})" in shown
    assert "ETA" not in shown and "not running" in shown
    words = command.split()[1:]
    assert main([*words, "--quiet"]) == 0  # the command it shows resumes it
    assert labflux.open_run(run).status == "complete" and verify_run(run).intact


def _events_so_far(journal: Path) -> list[dict]:
    try:
        return read_journal(journal)
    except labflux.UserError:
        return []


@pytest.mark.timeout(120)
def test_a_run_folder_another_process_runs_is_refused_by_a_second_resume(run_copy, finished, capsys):
    """The lock that tells readers a run is live keeps a second ``--resume`` from writing the
    same folder beside it (two writers would fork the journal)."""
    _, proto = finished
    store = RunStore.open_existing(run_copy)
    store.update_manifest(status="interrupted")
    store.close()
    from labflux.store.run_lock import RunLock

    lock = RunLock(run_copy).acquire()  # as the process running it holds it
    try:
        before = _hashes(run_copy)
        assert main(["run", str(proto), "--resume", str(run_copy), "--quiet"]) == 2
        line = _one_line(capsys)
        assert line.startswith(f"labflux: error: {run_copy}: run by labflux process {os.getpid()} on "), line
        assert _hashes(run_copy) == before
    finally:
        lock.release()
    assert main(["run", str(proto), "--resume", str(run_copy), "--quiet"]) == 0  # once it is free


def test_the_web_list_and_a_run_page_hear_of_a_run_whose_process_ended(run_copy):
    """The list and a run's page are sent again when what they show changes: the end of the
    process that held a run's lock is such a change, though no file of the run changes."""
    from labflux.store.run_lock import RunLock
    from labflux.watch.frame import folder_signature

    catalog = Catalog([run_copy.parent])
    lock = RunLock(run_copy).acquire()
    live = catalog.signature(), folder_signature(run_copy)
    lock.release()  # as the kernel releases it when the process dies
    gone = catalog.signature(), folder_signature(run_copy)
    assert live[0] != gone[0] and live[1] != gone[1]


def _chained_bytes(n: int, old: int = 0) -> list[bytes]:
    """A journal of ``old`` lines written before the chain, then ``n`` chained ones, as the store
    writes them."""
    from labflux.store.chain import GENESIS, line_hash

    lines = [json.dumps({"event": "log", "text": f"old {k}"}).encode() for k in range(old)]
    head = line_hash(lines[-1]) if lines else GENESIS
    for k in range(old, old + n):
        line = json.dumps({"event": "log", "text": f"new {k}", "seq": k, "prev": head}).encode()
        lines.append(line)
        head = line_hash(line)
    return lines


@pytest.mark.parametrize("edit, named", [
    (lambda ls: ls.pop(0), "the journal's first 1 record(s) deleted"),
    (lambda ls: ls.__delitem__(slice(3, 5)), "records 3-4 deleted before line 4"),
    (lambda ls: ls.__setitem__(2, ls[2].replace(b"new 2", b"new X")), "line 3 edited (line 4 links to another record)"),
    (lambda ls: ls.__setitem__(2, ls[2].replace(b'"seq": 2', b'"seq": 7')), "line 3: its number (seq 7) edited"),
    (lambda ls: ls.insert(2, ls[0]), "line 3 claims to be the journal's first record"),
    # the first record's own link changed: line 1 is named, never a "line 0" that does not exist
    (lambda ls: ls.__setitem__(0, ls[0].replace(b'"prev": "', b'"prev": "0')), "line 1 edited"),
])
def test_the_chain_names_what_was_done_to_a_journal(edit, named):
    from labflux.store.chain import check_chain

    lines = _chained_bytes(8)
    assert check_chain(b"".join(line + b"\n" for line in lines)).problems == []
    edit(lines)
    problems = check_chain(b"".join(line + b"\n" for line in lines)).problems
    assert problems and problems[0].startswith(named), problems


def test_an_old_journal_resumed_is_chained_from_its_first_new_line_and_its_last_old_line_is_covered():
    from labflux.store.chain import check_chain

    lines = _chained_bytes(4, old=3)
    chain = check_chain(b"".join(line + b"\n" for line in lines))
    assert chain.problems == [] and chain.n_unchained == 3
    assert chain.note() == "lines 1-3 not chained (written before v3); chained from line 4 on"
    lines[2] = lines[2].replace(b"old 2", b"old X")  # the last old line: the first new one links to it
    assert check_chain(b"".join(line + b"\n" for line in lines)).problems == [
        "line 3 edited (line 4 links to another record)"]


def test_a_link_planted_at_the_run_lock_is_one_line_never_followed(tmp_path):
    from labflux.store.run_lock import LOCK_NAME, RunLock

    target = tmp_path / "elsewhere"
    target.write_text("keep")
    run = tmp_path / "run"
    run.mkdir()
    (run / LOCK_NAME).symlink_to(target)
    with pytest.raises(labflux.UserError, match="cannot take the run's lock"):
        RunLock(run).acquire()
    assert target.read_text() == "keep"


def test_a_run_of_before_the_lock_is_judged_by_its_process_on_this_host_only(tmp_path):
    """No lock file (a labflux before the lock): the manifest's process on this host says live or
    gone; another host's, or no process id, is unknown (never "stopped" on a guess)."""
    import socket
    import subprocess
    import sys

    from labflux.store.standing import liveness

    host = socket.gethostname()
    assert liveness(tmp_path, {"pid": os.getpid(), "host": host}) == "live"
    ended = subprocess.Popen([sys.executable, "-c", "pass"], preexec_fn=sigint_default)
    ended.wait(timeout=60)
    assert liveness(tmp_path, {"pid": ended.pid, "host": host}) == "gone"
    assert liveness(tmp_path, {"pid": os.getpid(), "host": host + "-elsewhere"}) == "unknown"
    assert liveness(tmp_path, {"pid": True, "host": host}) == "unknown" and liveness(tmp_path, {}) == "unknown"


def test_a_stopped_runs_resume_command_is_made_from_its_manifest_when_its_start_recorded_none():
    from labflux.store.standing import RESUME_COMMAND_KEY, resume_command

    hardware = {"protocol_path": "/lab/my sweep.toml", "backend": "hardware"}
    assert resume_command("/runs/r 1", hardware) == (
        "labflux run '/lab/my sweep.toml' --backend hardware --rig RIG --resume '/runs/r 1'"
    )
    assert resume_command("/runs/r1", {"backend": "sim"}) == "labflux run PROTOCOL --resume /runs/r1"
    assert resume_command("/runs/r1", {}) == "labflux run PROTOCOL --resume /runs/r1"
    assert resume_command("/runs/r1", {RESUME_COMMAND_KEY: "labflux run x --resume y"}) == "labflux run x --resume y"


def test_a_manifest_without_a_status_stands_unknown(tmp_path):
    from labflux.store.standing import standing_of

    (tmp_path / "data").mkdir()
    (tmp_path / "journal.jsonl").write_text('{"event": "started"}\n')
    standing = standing_of(tmp_path, {}, [])
    assert (standing.status, standing.recorded, standing.text()) == ("unknown", "unknown", "unknown")


def test_a_run_whose_process_is_gone_stands_stopped_with_its_own_resume_command(tmp_path):
    import socket
    import subprocess
    import sys

    from labflux.store.standing import standing_of

    (tmp_path / "data").mkdir()
    (tmp_path / "journal.jsonl").write_text('{"event": "started"}\n')
    ended = subprocess.Popen([sys.executable, "-c", "pass"], preexec_fn=sigint_default)
    ended.wait(timeout=60)
    manifest = {"status": "running", "pid": ended.pid, "host": socket.gethostname(), "backend": "sim"}
    standing = standing_of(tmp_path, manifest, [])
    assert standing.status == "stopped"
    assert standing.text() == f"stopped (its process is gone; resume with: labflux run PROTOCOL --resume {tmp_path})"


def test_an_empty_journal_is_a_missing_one(tmp_path):
    from labflux.store.standing import missing_files

    (tmp_path / "data").mkdir()
    (tmp_path / "journal.jsonl").write_bytes(b"")
    assert missing_files(tmp_path, []) == ["journal.jsonl"]
    (tmp_path / "journal.jsonl").write_bytes(b"\n")
    assert missing_files(tmp_path, []) == []


def test_a_stray_byte_in_a_journal_line_leaves_the_record_readable():
    from labflux.store.chain import check_chain

    chain = check_chain(b'{"event": "started", "first_step": 0}\n{"event": "log", "text": "caf\xff"}\n')
    assert [r["event"] for r in chain.records] == ["started", "log"] and chain.unreadable == []


def test_a_head_record_with_a_count_but_no_digest_is_said_damaged():
    from labflux.store.chain import check_anchor, check_chain

    chain = check_chain(b'{"event": "started", "first_step": 0}\n')
    for recorded in ({"records": 1, "head_sha256": 5}, {"records": "1", "head_sha256": "ab"}, {"records": -1,
                                                                                               "head_sha256": "ab"}):
        assert check_anchor(chain, recorded, "summary.parquet") == "summary.parquet's record of the journal's head is damaged"
    assert check_anchor(chain, {"records": 0, "head_sha256": "ab"}, "summary.parquet") is None
    assert check_anchor(chain, {"records": 1, "head_sha256": chain.line_hashes[0]}, "summary.parquet") is None


def test_a_damaged_line_of_an_old_unchained_journal_is_named_and_the_records_after_it_still_read():
    from labflux.store.chain import check_chain

    chain = check_chain(b'{"event": "started", "first_step": 0}\ngarbage\n{"event": "step_done", "step": 0}\n')
    assert chain.unreadable == [2] and chain.problems == [] and chain.n_unchained == 3
    assert [r["event"] for r in chain.records] == ["started", "step_done"]
    assert chain.note() == "not chained (written before v3): an edited or deleted record cannot be found"


def test_a_record_number_edited_into_words_is_named_and_the_lines_after_it_are_still_checked():
    from labflux.store.chain import GENESIS, check_chain, line_hash

    lines, prev = [], GENESIS
    for seq in (0, "one", 2, 3):
        line = json.dumps({"event": "log", "seq": seq, "prev": prev}).encode()
        lines.append(line)
        prev = line_hash(line)
    chain = check_chain(b"\n".join(lines) + b"\n")
    assert chain.problems == ["line 2: its number (seq 'one') edited"] and len(chain.records) == 4
