"""Files that prove they are intact: every file a run puts in place has its SHA-256 journaled;
``labflux verify`` checks a run folder against them; the readers (``open_run``, ``Run.mt``,
``labflux analyze``, ``labflux watch``) refuse a damaged file by name; ``--resume`` redoes a
damaged repeat on the simulated rig; no write goes through a symbolic link planted in the folder;
and a damaged input of any kind is one line and exit 2, never a traceback."""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import labflux
from conftest import SMALL_PROTOCOL, run_labflux
from journal_edits import as_before_the_chain
from labflux.store import SUMMARY_UTC_COLUMNS, RunStore, read_journal


def _one_error_line(res) -> str:
    """The stderr of a command that refused its input: one line, no traceback."""
    assert "Traceback" not in res.stderr, res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    return lines[0]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished simulated run of the small protocol (3 points × 3 repeats), and its protocol."""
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
    return Path(shutil.copytree(run, tmp_path / run.name, symlinks=True))


def _overwrite_64_bytes(path: Path, offset: int = 200) -> None:
    data = bytearray(path.read_bytes())
    data[offset:offset + 64] = b"\x7f" * 64  # as 0x7f7f… doubles: 1.4e306, a value no balance reads
    path.write_bytes(bytes(data))


def _forget_checksums(run: Path) -> None:
    """The run as one written before checksums were journaled (and before the journal's chain)."""
    as_before_the_chain(run)
    kept = [e for e in read_journal(run) if e["event"] != "file"]
    (run / "journal.jsonl").write_text("".join(json.dumps(e) + "\n" for e in kept))


def test_every_file_put_in_place_has_its_checksum_journaled_and_verify_says_intact(finished):
    run, _ = finished
    records = {e["path"]: e for e in read_journal(run) if e["event"] == "file"}
    on_disk = {p.relative_to(run).as_posix() for p in run.rglob("*")
               if p.is_file() and p.suffix in (".json", ".parquet", ".csv")}
    assert set(records) == on_disk  # manifest, summary pair, and 9 repeats × (Parquet, CSV)
    assert len([n for n in records if n.startswith("data/")]) == 18
    assert records["manifest.json"]["bytes"] == (run / "manifest.json").stat().st_size
    assert read_journal(run)[-1]["event"] == "finished"  # the journal still ends with how the run ended
    res = run_labflux("verify", run)
    assert res.returncode == 0 and res.stderr == ""
    assert res.stdout.splitlines() == [f"{run}: intact (21 file(s) match their checksums)"]
    report = labflux.verify(run)
    assert report.intact and report.n_checked == 21 and report.problems == []


def test_verify_names_each_damaged_or_missing_file_and_what_is_wrong_with_exit_1(run_copy):
    _overwrite_64_bytes(run_copy / "data" / "p001_r01.parquet")
    (run_copy / "data" / "p002_r00.csv").unlink()
    with open(run_copy / "summary.csv", "a") as fh:
        fh.write("1,2,3\n")
    res = run_labflux("verify", run_copy)
    assert res.returncode == 1 and "Traceback" not in res.stderr + res.stdout
    lines = res.stdout.splitlines()
    assert lines[0] == f"{run_copy}: 3 problem(s)"
    assert "  data/p001_r01.parquet: damaged: its SHA-256 is not the one the run recorded" in lines
    assert "  data/p002_r00.csv: missing" in lines
    assert any(line.startswith("  summary.csv: damaged: ") and "bytes where the run wrote" in line for line in lines)
    problems = dict(labflux.verify(run_copy).problems)
    assert set(problems) == {"data/p001_r01.parquet", "data/p002_r00.csv", "summary.csv"}


def test_verify_compares_each_csv_with_its_parquet_copy_where_no_checksum_was_recorded(run_copy):
    _forget_checksums(run_copy)
    res = run_labflux("verify", run_copy)
    assert res.returncode == 0
    assert res.stdout.splitlines()[0] == f"{run_copy}: no damage found, but not proven intact (no checksum to check against)"
    csv = run_copy / "data" / "p000_r02.csv"
    lines = csv.read_text().splitlines(keepends=True)
    row = lines[10].split(",")
    row[1] = repr(float(row[1]) + 1e-3)  # one mass 1 g off
    lines[10] = ",".join(row)
    csv.write_text("".join(lines))
    res = run_labflux("verify", run_copy)
    assert res.returncode == 1
    assert "  data/p000_r02.csv: differs from p000_r02.parquet: mass_kg at row 8: " in res.stdout


def test_verify_refuses_a_path_that_is_no_run_folder_in_one_line(tmp_path):
    res = run_labflux("verify", tmp_path / "nowhere")
    assert res.returncode == 2 and _one_error_line(res) == f"labflux: error: {tmp_path / 'nowhere'}: not a folder"
    res = run_labflux("verify", tmp_path)
    assert res.returncode == 2 and "not a labflux run folder" in _one_error_line(res)


def test_a_parquet_file_with_64_bytes_overwritten_is_refused_never_read_as_1e307(run_copy):
    path = run_copy / "data" / "p001_r01.parquet"
    _overwrite_64_bytes(path)
    with pytest.raises(labflux.DataError, match=r"p001_r01\.parquet: damaged: its SHA-256 is not the one the run"):
        labflux.Run(run_copy).mt(point=1, repeat=1)
    with pytest.raises(labflux.DataError, match=r"1 damaged file\(s\): data/p001_r01\.parquet \(damaged"):
        labflux.open_run(run_copy)
    assert labflux.Run(run_copy).mt(point=1, repeat=0)["mass_kg"].abs().max() < 1.0  # the others read


def test_without_a_checksum_64_overwritten_bytes_never_read_back_as_values_no_balance_gives(run_copy):
    """A run written before checksums: the reader's own check of the values (finite, a balance's
    range, time forward) refuses what the overwrite makes of the numbers, wherever it lands."""
    _forget_checksums(run_copy)
    path = run_copy / "data" / "p001_r01.parquet"
    good = path.read_bytes()
    refused = 0
    for offset in range(4, len(good) - 64, 61):
        path.write_bytes(good)
        _overwrite_64_bytes(path, offset)
        try:
            df = labflux.Run(run_copy).mt(point=1, repeat=1)
        except labflux.UserError:
            refused += 1
            continue
        values = df[["t_s", "mass_kg", "gamma_a", "gamma_b"]].to_numpy(dtype=float)
        assert np.nanmax(np.abs(values)) <= 1e3, offset
    assert refused > 0


def test_analyze_and_watch_refuse_a_damaged_file_in_one_line_naming_it(run_copy):
    _overwrite_64_bytes(run_copy / "data" / "p002_r02.parquet")  # the repeat watch shows, not one analyze fits
    for args in (("analyze", run_copy, "--no-mt-figures"), ("watch", "--once", run_copy)):
        res = run_labflux(*args)
        assert res.returncode == 2, (args, res.stderr)
        line = _one_error_line(res)
        assert line.startswith(f"labflux: error: {run_copy}: 1 damaged file(s): data/p002_r02.parquet (damaged")
    assert not (run_copy / "analysis").exists()


@pytest.mark.timeout(120)
def test_resume_on_the_sim_backend_redoes_a_damaged_repeat_and_every_step_after_it(finished, run_copy):
    reference, proto = finished
    _overwrite_64_bytes(run_copy / "data" / "p001_r01.parquet")
    (run_copy / "data" / "p002_r00.csv").unlink()
    store = RunStore.open_existing(run_copy)
    store.update_manifest(status="interrupted")  # as a run stopped at its end would be
    store.close()
    res = run_labflux("run", proto, "--resume", run_copy, "--quiet")
    assert res.returncode == 0, res.stderr
    events = read_journal(run_copy)
    (rewound,) = [e for e in events if e["event"] == "rewound"]
    assert rewound["damaged"] == ["data/p001_r01.parquet", "data/p002_r00.csv"]
    assert "damaged repeat file(s)" in (run_copy / "run.log").read_text()
    assert run_labflux("verify", run_copy).returncode == 0

    def data(run):
        return pd.read_parquet(run / "summary.parquet").drop(columns=list(SUMMARY_UTC_COLUMNS))

    pd.testing.assert_frame_equal(data(run_copy), data(reference))  # the redone repeats are the same data
    for stem in ("p001_r01", "p002_r02"):
        pd.testing.assert_frame_equal(pd.read_parquet(run_copy / "data" / f"{stem}.parquet"),
                                      pd.read_parquet(reference / "data" / f"{stem}.parquet"))
    store = RunStore.open_existing(run_copy)  # a later resume replays the rewound journal in order
    store.update_manifest(status="interrupted")
    store.close()
    res = run_labflux("run", proto, "--resume", run_copy, "--quiet")
    assert res.returncode == 0, res.stderr


def test_resume_on_hardware_refuses_a_damaged_repeat_before_anything_is_opened(run_copy, finished, tmp_path):
    _, proto = finished
    store = RunStore.open_existing(run_copy)
    store.update_manifest(status="interrupted", backend="hardware")
    store.close()
    _overwrite_64_bytes(run_copy / "data" / "p001_r01.parquet")
    before = (run_copy / "journal.jsonl").read_bytes()
    res = run_labflux("run", proto, "--backend", "hardware", "--rig", tmp_path / "no-rig.toml", "--resume", run_copy)
    assert res.returncode == 2
    assert _one_error_line(res) == (
        f"labflux: error: --resume {run_copy}: data/p001_r01.parquet is damaged: its SHA-256 is not the one the run "
        f"recorded; on hardware a damaged repeat is not redone by itself (labflux verify {run_copy} lists the damage)")
    assert (run_copy / "journal.jsonl").read_bytes() == before  # nothing written (the rig file was not even read)


@pytest.mark.parametrize("damage, message", [
    (lambda m: m.write_text("[1, 2]"), "manifest.json: unreadable manifest (not a JSON object)"),
    (lambda m: m.write_text(json.dumps({k: v for k, v in json.loads(m.read_text()).items() if k != "protocol"})),
     "manifest.json: not a labflux manifest (no 'protocol' key)"),
    (lambda m: m.write_bytes(m.read_bytes().replace(b'"backend"', b'"b\xffckend"', 1)),
     "manifest.json: unreadable manifest (not UTF-8 text: byte "),
])
def test_a_damaged_manifest_is_one_line_and_exit_2_for_every_command(run_copy, finished, damage, message):
    _, proto = finished
    _forget_checksums(run_copy)  # so that each reader's own check of the content is what speaks
    damage(run_copy / "manifest.json")
    before = {p: p.read_bytes() for p in run_copy.rglob("*") if p.is_file()}
    for args in (("watch", "--once", run_copy), ("analyze", run_copy, "--no-mt-figures"),
                 ("run", proto, "--resume", run_copy, "--quiet")):
        res = run_labflux(*args)
        assert res.returncode == 2, (args, res.stderr)
        assert _one_error_line(res).startswith(f"labflux: error: {run_copy / message}"), args
    res = run_labflux("verify", run_copy)
    assert res.returncode == 1 and f"  {message}" in res.stdout and "Traceback" not in res.stderr
    with pytest.raises(labflux.DataError, match=message.replace("(", r"\(").replace(")", r"\)")):
        labflux.open_run(run_copy)
    assert {p: p.read_bytes() for p in run_copy.rglob("*") if p.is_file()} == before  # nothing written
    assert labflux.runs(run_copy.parent).empty  # not listed as a run


@pytest.mark.parametrize("garble, message", [
    (bytes(range(256)) * 8, "unreadable m(t) file (Error tokenizing data"),
    (b"\x8f\x00garbage,more\n1,2\n", "damaged m(t) file: no t_s or mass_kg column in its header"),
    (b"# labflux: " + b"[" * 100_000 + b"\n\"t_s\",\"mass_kg\"\n0,0\n", "unreadable m(t) metadata (maximum recursion"),
    (b'# labflux: {"point": 2}\n"t_s","mass_kg"\n0.1,1e307\n', "damaged m(t) file: mass_kg = 1e+307 at row 0"),
    (b'# labflux: [1]\n"t_s","mass_kg"\n0.1,0.001\n', "unreadable m(t) metadata (not a JSON object)"),
])
def test_watch_once_on_a_garbled_csv_part_is_one_line_and_exit_2(run_copy, garble, message):
    store = RunStore.open_existing(run_copy)
    store.update_manifest(status="running")
    store.close()
    for name in ("p002_r02.parquet", "p002_r02.csv"):
        (run_copy / "data" / name).unlink()
    (run_copy / "data" / "p002_r02.csv.part").write_bytes(garble)
    res = run_labflux("watch", "--once", run_copy)
    assert res.returncode == 2
    assert _one_error_line(res).startswith(f"labflux: error: {run_copy / 'data' / 'p002_r02.csv.part'}: {message}")


def test_resume_refuses_a_symbolic_link_planted_in_the_run_folder_and_writes_nothing_through_it(
        run_copy, finished, tmp_path):
    _, proto = finished
    store = RunStore.open_existing(run_copy)
    store.update_manifest(status="interrupted")
    store.close()
    outside = tmp_path / "outside.txt"
    outside.write_text("not the run's")
    for planted in ("journal.jsonl", "run.log", "data/p001_r01.csv"):
        victim = run_copy / planted
        kept = victim.read_bytes() if victim.is_file() else None
        victim.unlink(missing_ok=True)
        victim.symlink_to(outside)
        res = run_labflux("run", proto, "--resume", run_copy, "--quiet")
        assert res.returncode == 2
        assert _one_error_line(res) == (f"labflux: error: --resume {run_copy}: {planted} is a symbolic link "
                                        f"(to {outside}), not the run's own file; remove it and resume again")
        assert outside.read_text() == "not the run's"
        victim.unlink()
        if kept is not None:
            victim.write_bytes(kept)


def test_the_store_replaces_a_planted_link_instead_of_writing_through_it(tmp_path):
    store = RunStore.create(tmp_path / "runs", "demo", {"protocol": {}})
    outside = tmp_path / "outside.txt"
    outside.write_text("keep me")
    for name in ("p000_r00.csv.part", "p000_r00.parquet.tmp", "p000_r00.parquet", "p000_r00.csv"):
        (store.data_dir / name).symlink_to(outside)
    (store.run_dir / "manifest.json.tmp").symlink_to(outside)
    (store.run_dir / "summary.parquet.tmp").symlink_to(outside)
    w = store.repeat_writer(0, 0, {"point": 0})
    w.append([0.0, 0.1], [0.0, 1e-4], [True, True], np.nan, np.nan)
    w.finalize({}, durable=False)
    store.update_manifest(status="running")
    store.close()
    assert outside.read_text() == "keep me"
    for name in ("p000_r00.parquet", "p000_r00.csv"):
        assert not (store.data_dir / name).is_symlink()
    assert labflux.Run(store.run_dir).mt(0, 0)["mass_kg"].tolist() == [0.0, 1e-4]


def test_protocols_copy_never_writes_through_a_link(tmp_path):
    outside = tmp_path / "outside.toml"
    outside.write_text("keep me")
    (tmp_path / "dest").mkdir()
    link = tmp_path / "dest" / "quickstart.toml"
    link.symlink_to(outside)
    res = run_labflux("protocols", "copy", "quickstart", tmp_path / "dest")
    assert res.returncode == 2 and _one_error_line(res) == f"labflux: error: {link} exists; give --force to overwrite it"
    link.unlink()
    link.symlink_to(tmp_path / "nowhere.toml")  # a link to nothing is something there too
    assert run_labflux("protocols", "copy", "quickstart", tmp_path / "dest").returncode == 2
    assert not (tmp_path / "nowhere.toml").exists()
    res = run_labflux("protocols", "copy", "quickstart", tmp_path / "dest", "--force")
    assert res.returncode == 0, res.stderr
    assert not link.is_symlink() and link.read_text().startswith(("#", "name", '"'))
    assert outside.read_text() == "keep me" and not (tmp_path / "nowhere.toml").exists()


def test_resume_on_a_folder_it_cannot_write_is_one_line_and_exit_2_with_nothing_driven(
        run_copy, finished, monkeypatch, capsys):
    from labflux import safefile
    from labflux.cli import main
    from labflux.store import writer

    _, proto = finished
    store = RunStore.open_existing(run_copy)
    store.update_manifest(status="interrupted")
    store.close()
    before = {p: p.read_bytes() for p in run_copy.rglob("*") if p.is_file()}
    real_open_new = safefile.open_new

    def read_only(path, read_back=False):  # as a folder mounted read-only (root ignores chmod)
        if str(path).startswith(str(run_copy)):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open_new(path, read_back)

    monkeypatch.setattr(writer, "open_new", read_only)
    assert main(["run", str(proto), "--resume", str(run_copy), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert [line for line in err.splitlines() if line.strip()] == [
        f"labflux: error: --resume {run_copy}: cannot write in {run_copy}: Read-only file system"]
    assert {p: p.read_bytes() for p in run_copy.rglob("*") if p.is_file()} == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a read-only folder")
def test_resume_on_a_read_only_folder_is_one_line_and_exit_2(run_copy, finished):
    _, proto = finished
    for folder in (run_copy, run_copy / "data"):
        folder.chmod(0o555)
    try:
        res = run_labflux("run", proto, "--resume", run_copy, "--quiet")
    finally:
        for folder in (run_copy, run_copy / "data"):
            folder.chmod(0o755)
    assert res.returncode == 2 and "cannot write in" in _one_error_line(res)


def test_a_damaged_summary_is_refused_even_for_a_run_that_has_not_finished(run_copy):
    store = RunStore.open_existing(run_copy)
    store.update_manifest(status="interrupted")  # a summary it lacks would read as empty
    store.close()
    _overwrite_64_bytes(run_copy / "summary.parquet", offset=100)
    with pytest.raises(labflux.DataError, match=r"summary\.parquet: damaged: its SHA-256"):
        labflux.Run(run_copy).summary  # noqa: B018 - reading it is what raises


def test_verify_names_a_journal_line_that_is_not_a_record_and_notes_a_torn_last_one(run_copy):
    journal = run_copy / "journal.jsonl"
    lines = journal.read_bytes().split(b"\n")
    lines[3] = lines[3][:20] + b"\x00" * 10 + lines[3][30:]
    journal.write_bytes(b"\n".join(lines) + b'{"event": "step_do')
    res = run_labflux("verify", run_copy)
    assert res.returncode == 1
    assert "  journal.jsonl: line(s) 4 are not JSON records (damaged)" in res.stdout.splitlines()
    assert "  note: journal.jsonl: its last line is torn (a crash while it was written)" in res.stdout.splitlines()


def test_a_journaled_repeat_beside_its_place_or_redone_whole_is_not_called_damaged(tmp_path):
    """A stop between a repeat's journal line and its rename leaves its files beside their place
    (``.parquet.tmp``, ``.csv.part``): a resume puts them there, so the check before it (the
    hardware resume's refusal, the sim rewind) must not call them missing; and a point redone
    whole after a resume sets its earlier repeats aside (``.supersededN``) until each is redone."""
    from labflux.store.integrity import damaged_repeats, finished_repeats

    data = tmp_path / "data"
    data.mkdir()
    (data / "p000_r00.parquet.tmp").write_bytes(b"prepared")
    (data / "p000_r00.csv.part").write_text("t_s,mass_kg\n")
    events = [{"event": "step_done", "kind": "acquire", "step": 1, "point": 0, "repeat": 0, "flux_kg_s": 5e-3,
               "file": "p000_r00"}]
    assert damaged_repeats(tmp_path, events) == []
    (data / "p000_r00.parquet.tmp").unlink()  # neither in place nor beside it: missing
    assert damaged_repeats(tmp_path, events) == [(1, "data/p000_r00.parquet", "missing")]
    events += [{"event": "step_done", "kind": "acquire", "step": 2, "point": 0, "repeat": 1, "flux_kg_s": 5e-3,
                "file": "p000_r01"},
               {"event": "point_redone", "step": 2, "point": 0, "repeats": [0]}]
    assert finished_repeats(events) == {"p000_r01": 2}
    events.append({"event": "repeat_redone", "step": 2, "point": 0, "repeat": 0, "flux_kg_s": 5e-3, "file": "p000_r00"})
    assert finished_repeats(events) == {"p000_r01": 2, "p000_r00": 2}


def test_a_resume_rewound_to_a_damaged_repeat_no_longer_counts_that_repeat_finished():
    """``rewound`` at step N redoes the steps from N on: the repeat journaled at N itself (the
    damaged one) is no longer finished, the ones before it still are (the files' mutation run:
    ``s <= rec.step`` kept it)."""
    from labflux.store.integrity import finished_repeats

    events = [{"event": "step_done", "kind": "acquire", "step": s, "point": 0, "repeat": r, "flux_kg_s": 5e-3,
               "file": f"p000_r{r:02d}"} for s, r in ((1, 0), (2, 1), (3, 2))]
    events.append({"event": "rewound", "step": 2, "damaged": ["data/p000_r01.parquet"]})
    assert finished_repeats(events) == {"p000_r00": 1}


def test_a_files_digest_counts_every_byte_and_never_follows_a_symbolic_link(tmp_path):
    """The size beside a digest is the whole file's, past the first 1 MiB read; a symbolic link
    at the file's name is an ``OSError``, not the digest of what it points to (a link put in
    place between a check and the read)."""
    import hashlib
    import os

    from labflux.store.integrity import file_digest

    big = tmp_path / "p000_r00.parquet"
    payload = os.urandom((3 << 20) + 17)  # three reads and a bit
    big.write_bytes(payload)
    assert file_digest(big) == (hashlib.sha256(payload).hexdigest(), len(payload))
    link = tmp_path / "p000_r01.parquet"
    link.symlink_to(big)
    with pytest.raises(OSError):
        file_digest(link)


def test_a_finished_repeat_without_a_checksum_is_judged_by_being_there_as_a_file(tmp_path):
    """A run written before checksums were journaled: its repeats' files, there as files, are not
    damaged (a resume keeps them); one replaced by a symbolic link is not the file the run wrote."""
    from labflux.store.integrity import damaged_repeats

    data = tmp_path / "data"
    data.mkdir()
    for suffix in (".parquet", ".csv"):
        (data / f"p000_r00{suffix}").write_bytes(b"written by the run")
    events = [{"event": "step_done", "kind": "acquire", "step": 1, "point": 0, "repeat": 0, "flux_kg_s": 5e-3,
               "file": "p000_r00"}]
    assert damaged_repeats(tmp_path, events) == []
    (tmp_path / "elsewhere.csv").write_bytes(b"not the run's")
    (data / "p000_r00.csv").unlink()
    (data / "p000_r00.csv").symlink_to(tmp_path / "elsewhere.csv")
    assert damaged_repeats(tmp_path, events) == [(1, "data/p000_r00.csv", "missing")]


def test_verify_says_what_is_wrong_with_a_manifest_it_cannot_read_whole(tmp_path):
    """A manifest without a checksum that is not UTF-8: verify names it and why, the words after
    its path kept whole (they hold a colon of their own)."""
    from labflux.store.verify import verify_run

    (tmp_path / "manifest.json").write_bytes(b'{"protocol": "\xff"}')
    problems = dict(verify_run(tmp_path).problems)
    assert problems["manifest.json"] == "unreadable manifest (not UTF-8 text: byte 14)"


def test_verify_names_each_schema_a_journal_was_written_in_where_it_changes():
    """A journal begun by an old labflux and resumed by others: each schema is said where it
    changes (an attempt in the same schema as the one before adds nothing), older and newer alike."""
    from labflux.store.records import SCHEMA_VERSION
    from labflux.store.verify import _schema_note

    def begun(event, first_step, schema):
        return {"event": event, "first_step": first_step, "n_steps": 7, "schema": schema}

    note = _schema_note([begun("started", 0, 1), begun("resumed", 3, 1), begun("resumed", 5, SCHEMA_VERSION)])
    assert note == (
        "schema 1 (written before labflux declared its journal's schema), read as such; "
        f"schema {SCHEMA_VERSION} from its resume at step 5"
    )
    older, newer = SCHEMA_VERSION - 1, SCHEMA_VERSION + 1
    assert _schema_note([begun("started", 0, older), begun("resumed", 2, newer)]) == (
        f"schema {older} (older than this labflux's {SCHEMA_VERSION}), read as such; schema {newer} (newer than "
        f"this labflux's {SCHEMA_VERSION}: fields it does not know are not checked) from its resume at step 2"
    )
    assert _schema_note([begun("started", 0, SCHEMA_VERSION), begun("resumed", 2, SCHEMA_VERSION)]) is None


def test_verify_in_python_refuses_a_folder_that_is_no_run_and_names_a_missing_repeat(tmp_path):
    from labflux.errors import UserError
    from labflux.store.verify import verify_run

    with pytest.raises(UserError, match=f"^{tmp_path}: not a labflux run folder "):
        verify_run(tmp_path)
    step = {"event": "step_done", "kind": "acquire", "step": 1, "point": 0, "repeat": 0, "flux_kg_s": 5e-3,
            "file": "p000_r00"}
    (tmp_path / "journal.jsonl").write_text(json.dumps(step) + "\n")
    problems = dict(verify_run(tmp_path).problems)
    assert problems["data/p000_r00.parquet"] == "missing" and problems["data/p000_r00.csv"] == "missing"


def test_verify_in_python_names_a_journal_that_is_a_folder_and_its_lines_that_are_no_records(tmp_path):
    """What verify says of the journal itself (the files' mutation run: "missing" for a folder,
    the damaged lines not said, " ..." after two of them)."""
    from labflux.store.verify import verify_run

    (tmp_path / "manifest.json").write_text("{}")
    (tmp_path / "journal.jsonl").mkdir()
    assert dict(verify_run(tmp_path).problems)["journal.jsonl"] == "a folder, not a file"
    (tmp_path / "journal.jsonl").rmdir()
    (tmp_path / "journal.jsonl").write_text("not json\n{also not\n")
    assert dict(verify_run(tmp_path).problems)["journal.jsonl"] == "line(s) 1, 2 are not JSON records (damaged)"
    (tmp_path / "journal.jsonl").write_text("not json\n" * 7)
    assert dict(verify_run(tmp_path).problems)["journal.jsonl"] == (
        "line(s) 1, 2, 3, 4, 5 ... are not JSON records (damaged)"
    )


def test_verify_in_python_says_the_journals_schema_the_files_without_checksums_and_a_pair_that_differs(tmp_path):
    """A journal begun by the first labflux (schema 1) is said so; three files without a
    checksum are named, no "and 0 more"; a repeat's CSV that holds other values than its
    Parquet is named (the files' mutation run left each unsaid)."""
    import hashlib

    import pyarrow as pa
    import pyarrow.parquet as pq

    from labflux.store.verify import verify_run

    (tmp_path / "manifest.json").write_text("{}")
    data = tmp_path / "data"
    data.mkdir()
    pq.write_table(pa.table({"t_s": [0.0, 1.0], "mass_kg": [0.0, 0.001]}), data / "p000_r00.parquet")
    (data / "p000_r00.csv").write_text("t_s,mass_kg\n0.0,0.0\n1.0,0.002\n")
    summary = b"point,flux_kg_s\n0,0.001\n"
    (tmp_path / "summary.csv").write_bytes(summary)
    events = [
        {"event": "started", "first_step": 0, "n_steps": 2, "schema": 1},
        {"event": "file", "path": "summary.csv", "sha256": hashlib.sha256(summary).hexdigest(), "bytes": len(summary)},
        {"event": "step_done", "kind": "acquire", "step": 1, "point": 0, "repeat": 0, "flux_kg_s": 1e-3,
         "file": "p000_r00"},
    ]
    (tmp_path / "journal.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    report = verify_run(tmp_path)
    assert any(n.startswith("journal.jsonl: schema 1 (written before labflux declared") for n in report.notes)
    (unproven,) = [n for n in report.notes if n.startswith("no checksum recorded for ")]
    assert unproven.startswith(
        "no checksum recorded for manifest.json, data/p000_r00.parquet, data/p000_r00.csv (written before"
    ), unproven
    assert dict(report.problems)["data/p000_r00.csv"].startswith("differs from p000_r00.parquet: ")


def test_verify_says_a_csv_differs_where_it_holds_a_value_and_its_parquet_none(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from labflux.store.verify import _same_content

    pq.write_table(pa.table({"t_s": [0.0, 0.1], "mass_kg": [1e-3, None]}), tmp_path / "x.parquet")
    (tmp_path / "x.csv").write_text("t_s,mass_kg\n0.0,0.001\n0.1,\n")
    assert _same_content(tmp_path / "x.parquet", tmp_path / "x.csv", mt=False) is None
    (tmp_path / "x.csv").write_text("t_s,mass_kg\n0.0,0.001\n0.1,0.002\n")
    assert _same_content(tmp_path / "x.parquet", tmp_path / "x.csv", mt=False) == (
        "mass_kg at row 1: 0.002 where the Parquet file has None"
    )
