"""The store writes its data contract and reads it back: one declaration of the columns serves
the writers and the readers."""

import json
import os

import numpy as np
import pandas as pd
import pytest

from labflux.errors import UserError
from labflux.store import (
    MT_COLUMNS,
    REQUIRED_SUMMARY_COLUMNS,
    SUMMARY_COLUMNS,
    RunStore,
    mt_path,
    read_mt,
    read_summary,
)


def _row(point: int, vibrated: bool) -> dict:
    return dict(point=point, setup=0, label=f"p{point}", hole_diameter_m=6.4e-3, grain_diameter_m=9.1e-4,
                bulk_density_kg_m3=1500.0, vibrated=vibrated, frequency_hz=50.0 if vibrated else 0.0,
                gamma=2.5 if vibrated else 0.0, gamma_measured=2.49, amplitude_m=2.5e-4, vmax_m_s=0.08,
                flux_kg_s=5e-3, flux_std_kg_s=1e-4, flux_sem_kg_s=4e-5, n_repeats=5, acquisition_s=120.0,
                transient_s=5.0, not_a_column=1)


@pytest.fixture
def store(tmp_path):
    store = RunStore(tmp_path / "run")
    store.data_dir.mkdir(parents=True)
    return store


def _written_elsewhere(store):
    """The run's files as another tool left them: the journal keeps no checksum of them, so an
    edit is read as it is (a file whose checksum is journaled is refused once edited)."""
    store.close()
    kept = [e for e in store.events() if e["event"] != "file"]
    store.journal_path.write_text("".join(json.dumps(e) + "\n" for e in kept))


@pytest.fixture
def full_disk_at(monkeypatch):
    """Files of these names fill the disk: every write to them fails with ENOSPC (as /dev/full)."""
    from labflux import safefile

    real_open_new = safefile.open_new

    def install(*names):
        def open_new(path, read_back=False):
            if os.path.basename(path) in names:
                return open("/dev/full", "w+b" if read_back else "wb")
            return real_open_new(path, read_back)

        monkeypatch.setattr(safefile, "open_new", open_new)
        from labflux.store import writer

        monkeypatch.setattr(writer, "open_new", open_new)

    return install


def test_mt_written_then_read_in_both_formats(store):
    w = store.repeat_writer(3, 1, {"point": 3, "gamma": 2.5})
    t = np.arange(6) * 0.5
    w.append(t[:3], 1e-3 * t[:3], [False, True, True], 2.5, 2.4)
    w.append(t[3:], 1e-3 * t[3:], [True, True, True], 2.6, 2.5)
    w.finalize({"flux_kg_s": 1e-3}, durable=False)
    assert mt_path(store.run_dir, 3, 1) == w.parquet_path
    pq_df, pq_meta = read_mt(w.parquet_path)
    csv_df, csv_meta = read_mt(w.csv_path)
    assert pq_meta == {"point": 3, "gamma": 2.5, "flux_kg_s": 1e-3}
    assert csv_meta == {"point": 3, "gamma": 2.5}  # the CSV's header is written when streaming starts
    for df in (pq_df, csv_df):
        assert tuple(df.columns) == MT_COLUMNS
        assert df["t_s"].tolist() == t.tolist()
        assert df["stable"].tolist() == [False, True, True, True, True, True]
        assert df["gamma_a"].tolist() == [2.5] * 3 + [2.6] * 3
    w.parquet_path.unlink()
    assert mt_path(store.run_dir, 3, 1) == w.csv_path
    assert mt_path(store.run_dir, 3, 2) is None


def test_summary_written_in_contract_order_then_read_typed(store):
    store.write_summary([_row(0, False), _row(1, True)])
    header = (store.run_dir / "summary.csv").read_text().splitlines()[0]
    assert tuple(json.loads(f"[{header}]")) == SUMMARY_COLUMNS  # pyarrow quotes each name
    for name in ("summary.parquet", "summary.csv"):
        if name == "summary.csv":
            (store.run_dir / "summary.parquet").unlink()
        df = read_summary(store.run_dir)
        assert tuple(df.columns) == SUMMARY_COLUMNS
        assert df["vibrated"].tolist() == [False, True]
        assert pd.api.types.is_float_dtype(df["flux_kg_s"])


def test_summary_lacking_a_required_column_is_refused_by_name(store):
    store.write_summary([_row(0, False)])
    _written_elsewhere(store)
    df = pd.read_parquet(store.run_dir / "summary.parquet").drop(columns=["gamma", "n_repeats"])
    df.to_parquet(store.run_dir / "summary.parquet")
    with pytest.raises(UserError, match=r"summary lacks column\(s\) gamma, n_repeats"):
        read_summary(store.run_dir)
    path = store.run_dir / "summary.parquet"
    for column in REQUIRED_SUMMARY_COLUMNS:  # each one the reader needs, when it is missing, is named
        store.write_summary([_row(0, False)])
        _written_elsewhere(store)
        pd.read_parquet(path).drop(columns=[column]).to_parquet(path)
        with pytest.raises(UserError, match=rf"summary lacks column\(s\) {column}$"):
            read_summary(store.run_dir)
    optional = [c for c in SUMMARY_COLUMNS if c not in REQUIRED_SUMMARY_COLUMNS and c != "label"]
    store.write_summary([_row(0, False)])
    _written_elsewhere(store)
    pd.read_parquet(path).drop(columns=optional).to_parquet(path)
    assert read_summary(store.run_dir)["flux_kg_s"].tolist() == [5e-3]  # the others may be missing


def test_missing_or_unreadable_files_are_user_errors(store, tmp_path):
    with pytest.raises(UserError, match="no summary.parquet or summary.csv"):
        read_summary(store.run_dir)
    (store.run_dir / "summary.parquet").write_bytes(b"not parquet")
    with pytest.raises(UserError, match="unreadable summary"):
        read_summary(store.run_dir)
    bad = store.data_dir / "p000_r00.parquet"
    bad.write_bytes(b"nope")
    with pytest.raises(UserError, match="unreadable m\\(t\\) file"):
        read_mt(bad)


def test_a_torn_last_journal_line_is_skipped_and_the_rest_read(store):
    """A crash mid-write leaves half a line at the end of journal.jsonl; ``--resume`` reads on."""
    store.journal("started", first_step=0)
    store.journal("step_done", step=0, kind="prepare")
    store.close()
    with open(store.journal_path, "a", encoding="utf-8") as fh:
        fh.write('{"event": "step_done", "step": 1, "kind": "acq')  # no newline: torn by the crash
    events = store.events()
    assert [e["event"] for e in events] == ["started", "step_done"]
    assert events[1]["step"] == 0
    # and the journal goes on after it: the next event is a line of its own
    store.journal("resumed", first_step=1)
    assert [e["event"] for e in store.events()][-1] == "resumed"


def test_an_abandoned_attempt_is_kept_beside_the_repeat_which_is_then_redone_under_its_own_name(store):
    from labflux.store import read_mt_partial

    w = store.repeat_writer(3, 1, {"point": 3})
    w.append([0.0, 0.1], [1e-3, 2e-3], [True, True], 2.5, 2.4)
    kept = w.set_aside(2)
    assert kept == store.data_dir / "p003_r01.abandoned2.part" and not w.part_path.exists()
    df, meta = read_mt_partial(kept)
    assert df["mass_kg"].tolist() == [1e-3, 2e-3] and meta == {"point": 3}
    again = store.repeat_writer(3, 1, {"point": 3})
    again.append([0.0], [5e-4], [True], 2.5, 2.4)
    again.finalize({}, durable=False)
    assert read_mt(again.parquet_path)[0]["mass_kg"].tolist() == [5e-4]
    w.abort()  # closed already: nothing more to do


def test_a_writer_that_holds_its_chunks_leaves_a_readable_part_and_writes_them_all_when_stopped(store):
    """The unpaced simulated rig's writer (``flush_after_s``) writes its chunks at the repeat's
    end: until then the ``.csv.part`` reads as the repeat's metadata and no rows; stopped
    mid-repeat (Ctrl-C, a fault: ``abort``), it keeps every chunk appended."""
    from labflux.store import read_mt_partial

    w = store.repeat_writer(0, 1, {"point": 0}, flush_after_s=3600.0)
    df, meta = read_mt_partial(w.part_path)
    assert len(df) == 0 and meta == {"point": 0}
    w.append([0.0, 0.1], [1e-3, 2e-3], [True, True], 2.5, 2.4, 0.05)
    w.append([0.2], [3e-3], [False], 2.6, 2.5, 0.15)
    assert len(read_mt_partial(w.part_path)[0]) == 0  # held
    w.abort()
    df, meta = read_mt_partial(w.part_path)
    assert df["mass_kg"].tolist() == [1e-3, 2e-3, 3e-3] and df["gamma_a"].tolist() == [2.5, 2.5, 2.6]
    assert df["gamma_t_s"].tolist() == [0.05, 0.05, 0.15] and meta == {"point": 0}


def test_a_writer_that_holds_its_chunks_writes_the_same_files_as_one_writing_each(store, tmp_path):
    from labflux.store import RunStore

    other = RunStore(tmp_path / "other")
    other.data_dir.mkdir(parents=True)
    rng = np.random.default_rng(3)
    chunks = [(np.round(np.arange(k * 100, (k + 1) * 100) * 0.1, 6), np.round(rng.random(100) * 1e-3, 8),
               rng.random(100) > 0.5, float(rng.random()), float(rng.random()), round(float(rng.random()), 6))
              for k in range(12)]
    chunks[-1] = (*chunks[-1][:3], float("nan"), float("nan"), float("nan"))  # Γ not read
    writers = [store.repeat_writer(0, 0, {"point": 0}), other.repeat_writer(0, 0, {"point": 0}, flush_after_s=3600.0)]
    for w in writers:
        for chunk in chunks:
            w.append(*chunk)
        w.finalize({"flux_kg_s": 1e-3}, durable=False)
    each, held = writers
    assert each.csv_path.read_bytes() == held.csv_path.read_bytes()
    assert each.parquet_path.read_bytes() == held.parquet_path.read_bytes()
    assert len(read_mt(held.csv_path)[0]) == 1200


def test_a_writer_that_holds_its_chunks_writes_them_once_they_waited_long_enough(store, monkeypatch):
    from labflux.store import read_mt_partial, writer

    now = [100.0]
    monkeypatch.setattr(writer, "_wall_s", lambda: now[0])
    w = store.repeat_writer(0, 0, {}, flush_after_s=1.0)
    w.append([0.0], [1e-3], [True], 2.5, 2.4)
    now[0] += 0.5
    w.append([0.1], [2e-3], [True], 2.5, 2.4)
    assert len(read_mt_partial(w.part_path)[0]) == 0
    now[0] += 0.5  # a second since the last write: both chunks written (a costly flux model's repeat)
    w.append([0.2], [3e-3], [True], 2.5, 2.4)
    assert read_mt_partial(w.part_path)[0]["mass_kg"].tolist() == [1e-3, 2e-3, 3e-3]
    w.finalize({}, durable=False)
    assert read_mt(w.csv_path)[0]["mass_kg"].tolist() == [1e-3, 2e-3, 3e-3]


def test_an_abandoned_attempt_that_cannot_be_kept_is_a_storage_fault_naming_the_file(store):
    from labflux.errors import StorageFault

    w = store.repeat_writer(0, 0, {})
    (store.data_dir / "p000_r00.abandoned1.part").mkdir()  # something in the way
    with pytest.raises(StorageFault, match=r"cannot write the abandoned m\(t\) file .*p000_r00\.abandoned1\.part: "):
        w.set_aside(1)


def test_the_metadata_alone_is_read_from_either_format_with_colons_in_its_values(store):
    from labflux.store import read_mt_metadata

    meta = {"point": 3, "label": "f = 40 Hz: Γ = 2.5", "note": "a:b:c"}
    w = store.repeat_writer(3, 0, meta)
    w.append([0.0], [0.0], [True], 2.5, 2.4)
    w.finalize({"flux_kg_s": 1e-3}, durable=False)
    assert read_mt_metadata(w.parquet_path) == {**meta, "flux_kg_s": 1e-3}
    assert read_mt_metadata(w.csv_path) == meta
    plain = store.data_dir / "plain.csv"
    plain.write_text("t_s,mass_kg\n0,0\n")
    assert read_mt_metadata(plain) == {} and read_mt(plain)[1] == {}
    import pyarrow as pa
    import pyarrow.parquet as pq

    bare = store.data_dir / "bare.parquet"
    pq.write_table(pa.table({"t_s": [0.0]}), bare)
    assert read_mt_metadata(bare) == {} and read_mt(bare)[1] == {}
    broken = store.data_dir / "broken.csv"
    broken.write_text("# labflux: {not json\nt_s\n0\n")
    with pytest.raises(UserError, match=r"broken\.csv: unreadable m\(t\) metadata"):
        read_mt_metadata(broken)


def test_a_repeat_being_written_reads_as_its_whole_rows_and_its_metadata(store):
    from labflux.store import read_mt_partial

    part = store.data_dir / "p000_r00.csv.part"
    part.write_bytes(b"")  # cut before its header: no rows yet
    df, meta = read_mt_partial(part)
    assert len(df) == 0 and meta == {}
    part.write_bytes(b't_s,mass_kg\n0.0,0.001\n0.1,0.00')  # no metadata line; the last row being written
    df, meta = read_mt_partial(part)
    assert df["mass_kg"].tolist() == [0.001] and meta == {}
    part.write_bytes(b'# labflux: {"label": "\xff"}\nt_s,mass_kg\n0.0,0.001\n')  # a stray byte: replaced, not fatal
    assert read_mt_partial(part)[1] == {"label": "\ufffd"}
    part.write_bytes(b"# labflux: {torn\nt_s\n0\n")
    with pytest.raises(UserError, match=r"p000_r00\.csv\.part: unreadable m\(t\) metadata"):
        read_mt_partial(part)
    part.write_bytes(b't_s,mass_kg\n"0.0,0.001\n')  # a quote never closed
    with pytest.raises(UserError, match=r"p000_r00\.csv\.part: unreadable m\(t\) file"):
        read_mt_partial(part)
    with pytest.raises(UserError, match=r"missing\.csv\.part: unreadable m\(t\) file"):
        read_mt_partial(store.data_dir / "missing.csv.part")


def test_a_run_folder_is_made_under_a_new_nested_out_folder_and_resumed_only_when_whole(tmp_path):
    from labflux.store import read_manifest

    store = RunStore.create(tmp_path / "new" / "nested", "my run", {"protocol": "p.toml"})
    assert store.run_dir.parent == tmp_path / "new" / "nested" and store.run_dir.name.startswith("my_run-")
    assert read_manifest(store.run_dir)["protocol"] == "p.toml" and store.data_dir.is_dir()
    w = store.repeat_writer(0, 0, {})
    assert {k: v.size for k, v in w.arrays().items()} == dict.fromkeys(MT_COLUMNS, 0)  # nothing acquired yet
    w.abort()
    assert [e["event"] for e in store.events()] == ["file"]  # the manifest's checksum
    store.close()
    store.journal_path.unlink()
    with pytest.raises(UserError, match=r"--resume .*: not a labflux run folder \(no manifest.json and journal.jsonl\)"):
        RunStore.open_existing(store.run_dir)  # a manifest but no journal
    store.journal("started", first_step=0)
    assert [e["event"] for e in RunStore.open_existing(store.run_dir).events()] == ["started"]


def test_a_manifest_that_is_missing_unreadable_or_not_an_object_is_named(tmp_path):
    from labflux.store import read_manifest

    with pytest.raises(UserError, match=r"not a labflux run folder \(no manifest.json\)"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{torn")
    with pytest.raises(UserError, match=r"manifest.json: unreadable manifest \("):
        read_manifest(tmp_path)
    with pytest.raises(UserError, match=r"manifest.json: unreadable manifest \("):
        RunStore(tmp_path).read_manifest()
    (tmp_path / "manifest.json").write_text("[1, 2]")
    with pytest.raises(UserError, match=r"manifest.json: unreadable manifest \(not a JSON object\)"):
        read_manifest(tmp_path)


@pytest.fixture
def frozen_utc(monkeypatch):
    """The store's clock stopped at 2026-12-15 05:00:07 UTC (another hour in any other zone)."""
    import datetime as real
    import types

    from labflux.store import writer

    at = real.datetime(2026, 12, 15, 5, 0, 7, tzinfo=real.timezone.utc)

    class Stopped(real.datetime):
        @classmethod
        def now(cls, tz=None):
            return at if tz is real.timezone.utc else (at + real.timedelta(hours=1)).replace(tzinfo=None)

    monkeypatch.setattr(writer, "_dt", types.SimpleNamespace(datetime=Stopped, timezone=real.timezone))
    return at


def test_run_folders_are_named_from_the_protocol_and_the_utc_second_and_never_reused(tmp_path, frozen_utc):
    from labflux.store import read_manifest

    runs = [RunStore.create(tmp_path, "Fig 3/α sweep", {"protocol": {}}) for _ in range(3)]
    names = [r.run_dir.name for r in runs]
    assert names == ["Fig_3_sweep-20261215-050007", "Fig_3_sweep-20261215-050007-2", "Fig_3_sweep-20261215-050007-3"]
    assert [read_manifest(r.run_dir)["run_id"] for r in runs] == names
    runs[0].journal("started", first_step=0)
    assert runs[0].events()[-1]["utc"] == "2026-12-15T05:00:07+00:00"
    for n in range(4, 1001):
        (tmp_path / f"Fig_3_sweep-20261215-050007-{n}").mkdir()
    with pytest.raises(UserError, match="--out .*: cannot find a free run folder name"):
        RunStore.create(tmp_path, "Fig 3/α sweep", {})


def test_the_manifest_that_cannot_be_written_is_a_storage_fault_naming_it(store):
    from labflux.errors import StorageFault

    store.manifest_path.mkdir()  # something in the way
    with pytest.raises(StorageFault, match=r"cannot write the manifest .*manifest\.json: "):
        store.write_manifest({"status": "running"})


def test_the_journal_is_synced_to_disk_where_the_runner_asks_not_at_every_event(store, monkeypatch):
    import os

    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    store.journal("step_done", step=0)
    assert synced == []
    store.journal("finished", sync=True)
    assert len(synced) == 1


def test_the_summary_carries_optional_columns_and_the_protocols_metadata_and_refuses_a_row_without_a_required_one(store):
    from labflux.errors import StorageFault

    row = {**_row(0, True), "flux_weighted_kg_s": 4.9e-3, "operator": "ana"}  # the protocol's [metadata]
    store.write_summary([row], extra_columns=("operator", "gamma"))  # a metadata key that is a column: once
    df = read_summary(store.run_dir)
    assert tuple(df.columns) == (*SUMMARY_COLUMNS, "operator")
    assert (df["flux_weighted_kg_s"].iloc[0], df["operator"].iloc[0]) == (4.9e-3, "ana")
    assert pd.isna(df["bed_kg_mean"].iloc[0])  # an optional column the row lacks: empty
    lacking = _row(1, True)
    del lacking["flux_kg_s"]
    with pytest.raises(KeyError):
        store.write_summary([lacking])
    (store.run_dir / "summary.parquet").unlink()
    (store.run_dir / "summary.parquet").mkdir()  # something in the way
    with pytest.raises(StorageFault, match=r"cannot write the summary .*summary\.parquet: "):
        store.write_summary([row])


def test_readings_given_as_integers_are_stored_in_the_contracts_types(store):
    w = store.repeat_writer(0, 0, {})
    w.append([0, 1, 2], [0, 1, 2], [1, 0, 1], 2, 3)
    w.append([3], [3], [1], 2, 3, gamma_t_s=4)
    w.finalize({}, durable=False)
    df, _ = read_mt(w.parquet_path)
    assert df["t_s"].dtype == np.float64 and df["mass_kg"].tolist() == [0.0, 1.0, 2.0, 3.0]
    assert df["stable"].tolist() == [True, False, True, True]
    assert df["gamma_a"].tolist() == [2.0] * 4 and df["gamma_b"].tolist() == [3.0] * 4
    assert np.isnan(df["gamma_t_s"].iloc[:3]).all() and df["gamma_t_s"].iloc[3] == 4.0  # held Γ's time: unknown


def test_an_m_t_file_that_cannot_be_created_is_a_storage_fault_naming_it(store):
    from labflux.errors import StorageFault

    (store.data_dir / "p002_r04.csv.part").mkdir()  # something in the way
    with pytest.raises(StorageFault, match=r"cannot write the m\(t\) file .*p002_r04\.csv\.part: "):
        store.repeat_writer(2, 4, {})


needs_dev_full = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux)")


@needs_dev_full
def test_a_full_disk_while_streaming_or_finishing_a_repeat_is_a_storage_fault_naming_the_file(store, full_disk_at):
    from labflux.errors import StorageFault

    full_disk_at("p000_r00.csv.part", "p001_r00.parquet.tmp")  # every write there: no space left
    w = store.repeat_writer(0, 0, {})
    with pytest.raises(StorageFault, match=r"cannot write the m\(t\) file .*p000_r00\.csv\.part: No space left"):
        w.append([0.0], [0.0], [True], 2.5, 2.4)
    w = store.repeat_writer(1, 0, {})
    w.append([0.0], [0.0], [True], 2.5, 2.4)
    with pytest.raises(StorageFault, match=r"cannot write the m\(t\) file .*p001_r00\.parquet: "):
        w.finalize({}, durable=False)
    assert not (store.data_dir / "p001_r00.parquet.tmp").exists()  # no temporary file left behind


def test_a_finished_repeat_is_synced_to_disk_unless_asked_not_to_be_and_may_be_empty(store, monkeypatch):
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    w = store.repeat_writer(0, 0, {})
    w.append([0.0], [0.0], [True], 2.5, 2.4)
    w.finalize({})
    assert len(synced) == 2  # the CSV and the Parquet, before each is renamed into place
    empty = store.repeat_writer(1, 0, {})  # stopped before its first chunk
    empty.finalize({}, durable=False)
    assert len(synced) == 2
    df, _ = read_mt(empty.parquet_path)
    assert tuple(df.columns) == MT_COLUMNS and len(df) == 0


def test_a_summary_csv_written_elsewhere_reads_its_true_false_words(store):
    store.write_summary([_row(i, True) for i in range(6)])
    _written_elsewhere(store)
    (store.run_dir / "summary.parquet").unlink()
    csv = store.run_dir / "summary.csv"
    df = pd.read_csv(csv)
    df["vibrated"] = ["True", " yes", "1", "false", "0", "No"]  # a spreadsheet's words for it
    df.to_csv(csv, index=False)
    assert read_summary(store.run_dir)["vibrated"].tolist() == [True, True, True, False, False, False]


def test_a_journal_with_a_stray_byte_reads_its_other_lines_and_one_that_is_not_a_file_is_named(store):
    from labflux.store import read_journal

    store.journal_path.write_bytes(b'{"event": "started"}\n{"event": "log", "text": "\xff"}\n{"event": "step_done"}\n')
    assert [e["event"] for e in read_journal(store.run_dir)] == ["started", "log", "step_done"]
    store.journal_path.unlink()
    store.journal_path.mkdir()
    with pytest.raises(UserError, match=r"journal\.jsonl: unreadable journal \("):
        read_journal(store.run_dir)


def test_a_journal_that_cannot_be_written_is_a_storage_fault_and_one_torn_after_a_byte_goes_on(store):
    from labflux.errors import StorageFault

    store.journal_path.write_bytes(b"{")  # a crash after the first byte of the first event
    store.journal("resumed", first_step=0)
    assert [e["event"] for e in store.events()] == ["resumed"]
    store.close()
    store.journal_path.unlink()
    store.journal_path.mkdir()  # something in the way
    with pytest.raises(StorageFault, match=r"cannot write the journal .*journal\.jsonl: "):
        store.journal("started")


def test_a_summary_csv_with_a_comment_and_a_cell_that_is_no_number_reads(store):
    store.write_summary([_row(0, True), _row(1, True)])
    _written_elsewhere(store)
    (store.run_dir / "summary.parquet").unlink()
    csv = store.run_dir / "summary.csv"
    df = pd.read_csv(csv)
    df["flux_kg_s"] = df["flux_kg_s"].astype(object)
    df.loc[1, "flux_kg_s"] = "abc"  # not a number pandas knows as missing
    csv.write_text("# edited by hand\n" + df.to_csv(index=False))
    out = read_summary(store.run_dir)
    assert out["flux_kg_s"].iloc[0] == 5e-3 and np.isnan(out["flux_kg_s"].iloc[1])


def test_an_out_folder_that_cannot_be_made_is_named(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match=r"--out .*file.*: cannot create the folder"):
        RunStore.create(tmp_path / "file" / "runs", "x", {})


def test_arrow_columns_built_from_buffers_are_what_pyarrow_infers():
    """The writer builds its Arrow columns without ``pyarrow.array`` (which imports pandas):
    they must be the arrays pyarrow itself makes, nulls, NaN and odd text included."""
    import numpy as np
    import pyarrow as pa

    from labflux.store.arrow_columns import column, numeric_column, table_from_rows

    for values in ([1.5, None, float("nan"), -0.0], [1, None, 3], [1, 2.5], [True, None, False], [None, None],
                   ["Φ0 é", None, "", "a,b\"c"], [], [2**63], [1, "x"], [True, 1], [{"a": 1}]):
        try:
            expected = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, OverflowError) as exc:
            with pytest.raises(type(exc)):
                column(values)
            continue
        got = column(values)  # repr: NaN is not equal to itself, and -0.0 keeps its sign there
        assert (got.type, got.null_count, repr(got.to_pylist())) == (
            expected.type, expected.null_count, repr(expected.to_pylist())), values
    for arr in (np.array([0.1, np.nan, np.inf]), np.array([3, -1]), np.array([True, False, True] * 5)):
        assert repr(numeric_column(arr).to_pylist()) == repr(pa.array(arr).to_pylist())
        assert numeric_column(arr).type == pa.array(arr).type
    with pytest.raises(TypeError):
        numeric_column(np.array(["a"]))
    rows = [{"a": 1.0, "b": "x"}, {"a": None}]
    assert table_from_rows(rows, ("a", "b")).equals(pa.Table.from_pylist([{"a": 1.0, "b": "x"}, {"a": None, "b": None}]))
