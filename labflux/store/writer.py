"""Writing the run folder: manifest, append-only journal, m(t) files, summary — all crash-safe.

- ``manifest.json`` is rewritten atomically (temporary file, then rename).
- ``journal.jsonl`` gets one JSON line per event, flushed at once, each linked to the one
  before it by its hash (``labflux.store.chain``); it is the source of truth for ``--resume``.
  A last line torn by a crash is ignored on reading; the next writer sets it aside as
  ``journal.jsonl.torn`` (said in run.log) so the chain goes on from the last whole record.
  The manifest and the summary record the journal's head each time they are written.
- Each repeat's m(t) is streamed to ``data/pNNN_rRR.csv.part`` and flushed chunk by chunk while
  it is acquired, so a crash keeps what was measured; when the repeat ends the Parquet file is
  written to a temporary name and renamed, then the CSV is renamed into place. A writer given
  ``flush_after_s`` (the unpaced simulated rig: a repeat in milliseconds, nobody to watch it)
  holds its chunks until that much wall time passed since its last write, the repeat ends or
  it is stopped (``abort``): the file is the same, written in fewer, larger writes.
- ``summary.csv`` and ``summary.parquet`` are written atomically at the end of a run.
- Each file put in place (an m(t) file renamed, the manifest or the summary written) has its
  SHA-256 journaled (``labflux.store.integrity``), so a reader can prove it intact.
- No file is written through a symbolic link planted in the folder (``labflux.safefile``).

Names, columns and metadata come from ``labflux.store.contract``.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import logging
import os
import re
import threading
from contextlib import contextmanager
from pathlib import Path
from time import monotonic as _wall_s  # the wall clock the held chunks wait on
from typing import cast

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from labflux.errors import StorageFault, UserError
from labflux.provenance import file_identity
from labflux.safefile import atomic_write_bytes, open_append, open_new, remove_quietly
from labflux.store.arrow_columns import numeric_column, table_from_rows
from labflux.store.chain import ANCHOR_KEY, GENESIS, anchor, line_hash, split_lines
from labflux.store.contract import (
    COLUMN_UNITS,
    DATA_DIR_NAME,
    JOURNAL_NAME,
    MANIFEST_NAME,
    MT_COLUMNS,
    MT_CSV_METADATA_PREFIX,
    MT_METADATA_KEY,
    MT_SCHEMA,
    MT_SCHEMA_VERSION,
    REQUIRED_SUMMARY_COLUMNS,
    SUMMARY_COLUMNS,
    SUMMARY_CSV_NAME,
    SUMMARY_PARQUET_NAME,
    SUMMARY_SCHEMA_VERSION,
    repeat_stem,
)
from labflux.store.integrity import finished_files, relative_name, remember_digest
from labflux.store.reader import read_journal, read_manifest
from labflux.store.records import Event

#: The longest protocol name a run folder's name starts with (the rest: its UTC time).
RUN_NAME_MAX_CHARS = 120

#: the run's logger, by its name (``labflux.running.runlog.log``, which writes run.log)
log = logging.getLogger("labflux.run")

#: The run folder's own names: at ``--resume`` none may be a symbolic link.
_RUN_FILE_NAMES = (MANIFEST_NAME, JOURNAL_NAME, SUMMARY_PARQUET_NAME, SUMMARY_CSV_NAME, "run.log")


@contextmanager
def storage(path: Path, what: str):
    """Turn an OS error while writing ``path`` into a ``StorageFault`` naming the path and the
    cause (a full disk, a read-only folder, an I/O error): a fault like any other."""
    try:
        yield
    except StorageFault:
        raise
    except OSError as exc:
        cause = exc.strerror or str(exc) or type(exc).__name__
        raise StorageFault(f"cannot write the {what} {path}: {cause}") from exc


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _placed_nowhere(path: Path, sha256: str, size: int) -> None:
    pass


class RepeatWriter:
    """Streams one repeat's m(t) to CSV as it is acquired; finalizes Parquet and CSV atomically.

    ``on_placed(path, sha256, size)`` is told each file renamed into place (the journal's record).
    ``flush_after_s``: 0 (hardware, a paced simulation: ``labflux watch`` reads the ``.csv.part``
    live) writes and flushes every chunk as it is appended; above 0, chunks wait until that many
    wall seconds passed since the last write (``flush``), the repeat is prepared or aborted, and
    the metadata and header lines are flushed at once: the ``.csv.part`` is a readable m(t) of
    no rows until its chunks come."""

    def __init__(
        self, data_dir: Path, point: int, repeat: int, metadata: dict, on_placed=None, flush_after_s: float = 0.0
    ):
        self.on_placed = on_placed or _placed_nowhere
        self.stem = repeat_stem(point, repeat)
        self.csv_path = data_dir / f"{self.stem}.csv"
        self.parquet_path = data_dir / f"{self.stem}.parquet"
        self.part_path = data_dir / f"{self.stem}.csv.part"
        self.metadata = dict(metadata)
        self.flush_after_s = flush_after_s
        self._chunks: list[pa.RecordBatch] = []  # what was written to the CSV, as Arrow batches
        #: every chunk appended: numpy arrays, and a reading held over the chunk as one float
        self._columns: list[tuple[np.ndarray | float, ...]] = []
        self._written = 0  #: chunks of ``_columns`` written to the CSV
        #: (chunks, their columns joined): ``arrays`` of the repeat, which ``flush`` writes as they are
        self._joined_all: tuple[int, tuple[np.ndarray, ...]] = (0, ())
        self.closed = False
        with storage(self.part_path, "m(t) file"):
            self._fh = open_new(self.part_path, read_back=True)
            self._fh.write(f"{MT_CSV_METADATA_PREFIX} {json.dumps(self.metadata, sort_keys=True)}\n".encode())
            self._writer = pacsv.CSVWriter(self._fh, MT_SCHEMA)  # writes the header line
            if flush_after_s > 0:  # the chunks wait: which repeat this is shows at once
                self._fh.flush()
        self._flushed_at = _wall_s()

    def append(self, t_s, mass_kg, stable, gamma_a, gamma_b, gamma_t_s=np.nan) -> None:
        """One chunk of readings; Γ and its reading time held (or given per sample)."""
        n = len(t_s)
        self._columns.append(
            (
                np.array(t_s, np.float64),
                np.array(mass_kg, np.float64),
                np.array(stable, bool),
                _held(gamma_a, n),
                _held(gamma_b, n),
                _held(gamma_t_s, n),
            )
        )
        if self.flush_after_s <= 0 or _wall_s() - self._flushed_at >= self.flush_after_s:
            self.flush()

    def flush(self) -> None:
        """The chunks not written yet to the ``.csv.part``, in one batch, flushed to the OS."""
        pending = self._columns[self._written :]
        if not pending:
            return
        columns = self._all_joined() if self._written == 0 else _joined(pending)
        batch = pa.RecordBatch.from_arrays([numeric_column(c) for c in columns], schema=MT_SCHEMA)
        with storage(self.part_path, "m(t) file"):
            self._writer.write_batch(batch)
            self._fh.flush()
        self._chunks.append(batch)
        self._written = len(self._columns)
        self._flushed_at = _wall_s()

    def arrays(self) -> dict[str, np.ndarray]:
        """The repeat's readings so far, a numpy array a column (those appended, not read back
        from Arrow: its ``to_numpy`` imports pandas)."""
        if not self._columns:
            return {name: np.empty(0, dtype=bool if name == "stable" else np.float64) for name in MT_SCHEMA.names}
        return dict(zip(MT_SCHEMA.names, self._all_joined()))

    def _all_joined(self) -> tuple[np.ndarray, ...]:
        """Every chunk's columns joined (``_joined``), once for ``arrays`` and the unpaced
        rig's single ``flush`` together; read-only, as the CSV and Parquet files share them."""
        count, columns = self._joined_all
        if count != len(self._columns):
            columns = _joined(self._columns)
            for column in columns:
                column.setflags(write=False)
            self._joined_all = (len(self._columns), columns)
        return columns

    def finalize(self, extra_metadata: dict, durable: bool = True) -> None:
        """Parquet (with the point's parameters and the fit in its metadata), then the CSV.

        ``durable``: fsync both before renaming, so a power cut cannot leave an empty file.
        """
        self.prepare(extra_metadata, durable)
        self.commit()

    def prepare(self, extra_metadata: dict, durable: bool = True) -> None:
        """The finished repeat written beside its place (``.parquet.tmp``, the CSV still
        ``.csv.part``): ``commit`` puts both in place. A run journals the repeat between the
        two, so a file in place is always a journaled repeat (``--resume`` never acquires it
        again) and a journaled repeat's files are in place or ready (``complete_commit``)."""
        self.flush()
        with storage(self.parquet_path, "m(t) file"):
            self._finalize(extra_metadata, durable)
        self.closed = True

    def commit(self) -> None:
        """Both files renamed into place, each one's digest told to ``on_placed`` (journaled)."""
        with storage(self.parquet_path, "m(t) file"):
            for tmp, final, sha, size in self._prepared:
                put_in_place(tmp, final)
                self.on_placed(final, sha, size)

    def _finalize(self, extra_metadata: dict, durable: bool) -> None:
        self._writer.close()
        self._fh.flush()
        if durable:
            os.fsync(self._fh.fileno())
        self._fh.seek(0)  # the CSV's digest, from what is on disk under the open handle
        csv_sha, csv_size = hashlib.sha256(), 0
        while chunk := self._fh.read(1 << 20):
            csv_sha.update(chunk)
            csv_size += len(chunk)
        self._fh.close()
        meta = {**self.metadata, **extra_metadata}
        table = pa.Table.from_batches(self._chunks, schema=MT_SCHEMA).replace_schema_metadata(
            {MT_METADATA_KEY: json.dumps(meta, sort_keys=True)}
        )
        buf = pa.BufferOutputStream()
        pq.write_table(table, buf)
        data = buf.getvalue().to_pybytes()
        tmp = self.parquet_path.with_name(self.parquet_path.name + ".tmp")
        try:
            with open_new(tmp) as fh:  # never through a link planted at the temporary name
                fh.write(data)
                fh.flush()
                if durable:
                    os.fsync(fh.fileno())
        except BaseException:
            remove_quietly(tmp)
            raise
        self._prepared = [
            (tmp, self.parquet_path, hashlib.sha256(data).hexdigest(), len(data)),
            (self.part_path, self.csv_path, csv_sha.hexdigest(), csv_size),
        ]

    def abort(self) -> None:
        """Close the partial CSV where it is (``.csv.part``): what was measured survives."""
        if self.closed:
            return
        for close in (self.flush, self._writer.close, self._fh.close):  # the chunks held written first
            try:
                close()
            except Exception:  # noqa: BLE001 - broken by the fault being handled (a full disk)
                pass
        self.closed = True

    def set_aside(self, attempt: int) -> Path:
        """Close an abandoned attempt and keep its partial CSV as ``pNNN_rRR.abandoned<attempt>.part``
        (the repeat is redone under its own name). Returns where it is kept."""
        self.abort()
        kept = self.part_path.with_name(f"{self.stem}.abandoned{attempt}.part")
        with storage(kept, "abandoned m(t) file"):
            os.replace(self.part_path, kept)
        return kept


def _held(value, n: int) -> np.ndarray | float:
    """A reading held over a chunk's ``n`` samples, kept as one float (``_joined`` repeats it
    once a repeat, not once a chunk), or given per sample, as float64."""
    if isinstance(value, (float, int)):
        return float(value)
    return np.broadcast_to(np.asarray(value, np.float64), (n,)).copy()


def _joined(chunks: list[tuple[np.ndarray | float, ...]]) -> tuple[np.ndarray, ...]:
    """The chunks' columns end to end as numpy arrays, a held reading repeated over its chunk."""
    sizes = [len(cast(np.ndarray, chunk[0])) for chunk in chunks]  # (the times: always an array)
    columns = []
    for k in range(len(MT_SCHEMA)):
        parts = [chunk[k] for chunk in chunks]
        if all(isinstance(v, float) for v in parts):
            columns.append(np.repeat(np.array(parts, np.float64), sizes))
        else:
            columns.append(
                np.concatenate([np.full(n, v, np.float64) if isinstance(v, float) else v for v, n in zip(parts, sizes)])
            )
    return tuple(columns)


def set_aside(path: Path, why: str, first: int = 1) -> Path:
    """Keep a finished file under a name that says why it left its place, never deleted nor
    overwritten: ``data/p001_r01.parquet`` → ``data/p001_r01.<why>1.parquet`` (the first number
    from ``first`` that is free). Returns where it is kept."""
    path = Path(path)
    stem, suffix = path.name.split(".", 1) if "." in path.name else (path.name, "")
    for n in range(first, first + 10_000):
        kept = path.with_name(f"{stem}.{why}{n}" + (f".{suffix}" if suffix else ""))
        try:
            os.link(path, kept, follow_symlinks=False)  # fails on an existing name: nothing overwritten
        except FileExistsError:
            continue
        os.unlink(path)
        return kept
    raise StorageFault(f"cannot set {path} aside: no free name")  # pragma: no cover


def put_in_place(src: Path, final: Path) -> None:
    """Rename a finished file into its place; a finished file already there (a repeat redone
    after a resume rewound the run) is set aside first (``superseded``), never overwritten."""
    if os.path.lexists(final) and not os.path.islink(final):
        set_aside(final, "superseded")
    os.replace(src, final)


def complete_commit(data_dir: Path, stem: str, on_placed=None) -> bool:
    """Put a prepared repeat's files in place (``RepeatWriter.prepare``): its ``.parquet.tmp``
    and ``.csv.part``, each one's digest (read back from the file) told to ``on_placed``; False
    when there was nothing prepared to put in place."""
    on_placed = on_placed or _placed_nowhere
    parquet = Path(data_dir) / f"{stem}.parquet"
    tmp = parquet.with_name(parquet.name + ".tmp")
    part = parquet.with_name(f"{stem}.csv.part")
    moved = False
    for src, final in ((tmp, parquet), (part, parquet.with_suffix(".csv"))):
        if not src.exists():  # never prepared, or put in place already (a stop between the two)
            continue
        data = src.read_bytes()
        put_in_place(src, final)
        on_placed(final, hashlib.sha256(data).hexdigest(), len(data))
        moved = True
    return moved


class RunStore:
    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.data_dir = self.run_dir / DATA_DIR_NAME
        self.manifest_path = self.run_dir / MANIFEST_NAME
        self.journal_path = self.run_dir / JOURNAL_NAME
        self._journal = None
        self._journal_lock = threading.Lock()  # the watchdog's thread may record too
        self._identity: dict | None = None  #: ``file_identity``, read from the manifest once
        #: the chain's head: whole lines in the journal, the last one's link, the file's size
        self._n_lines, self._head, self._size = 0, GENESIS, 0

    # -- creation ---------------------------------------------------------------------------
    @classmethod
    def create(cls, out_dir: Path, name: str, manifest: dict) -> RunStore:
        out_dir = Path(out_dir)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"--out {out_dir}: cannot create the folder: {exc}") from None
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
        base = f"{re.sub(r'[^A-Za-z0-9_.-]+', '_', name)[:RUN_NAME_MAX_CHARS]}-{stamp}"
        for n in range(1000):
            run_dir = out_dir / (base if n == 0 else f"{base}-{n + 1}")
            try:
                run_dir.mkdir()
                break
            except FileExistsError:
                continue
            except OSError as exc:
                raise UserError(
                    f"--out {out_dir}: cannot create the run folder {run_dir.name}: {exc.strerror or exc}"
                ) from None
        else:  # pragma: no cover
            raise UserError(f"--out {out_dir}: cannot find a free run folder name")
        store = cls(run_dir)
        store.data_dir.mkdir()
        store.write_manifest({"run_id": run_dir.name, **manifest})
        return store

    @classmethod
    def open_existing(cls, run_dir: Path) -> RunStore:
        """A run folder to go on writing (``--resume``): its manifest and journal there, no
        symbolic link among its files (it would be written through), and writable."""
        store = cls(Path(run_dir))
        store.refuse_lost_journal()
        if not store.manifest_path.is_file() or not store.journal_path.is_file():
            raise UserError(f"--resume {run_dir}: not a labflux run folder (no manifest.json and journal.jsonl)")
        store.refuse_links()
        store.probe_writable()
        return store

    def refuse_lost_journal(self) -> None:
        """A ``UserError`` when the journal is missing or empty (0 bytes) beside finished data
        files (``finished_files``): that is damage, never a fresh start (the run would acquire
        again, over them, what it finished). Nothing is written."""
        if self.journal_path.is_symlink():
            return  # said by refuse_links
        try:
            size = self.journal_path.stat().st_size if self.journal_path.exists() else None
        except OSError:
            return
        if size:
            return
        found = finished_files(self.run_dir)
        if not found:
            return
        what = "missing" if size is None else "empty (0 bytes)"
        names = ", ".join(found[:3]) + (f" and {len(found) - 3} more" if len(found) > 3 else "")
        raise UserError(
            f"--resume {self.run_dir}: {JOURNAL_NAME} is {what} beside {len(found)} finished data file(s) "
            f"({names}): the run's record is lost, not a fresh start; nothing was changed (restore "
            f"{JOURNAL_NAME} from a copy, or start a new run in another folder)"
        )

    def refuse_links(self) -> None:
        """A ``UserError`` naming the first of the run folder's files that is a symbolic link
        (the folder's data are its own: a link would send a write elsewhere)."""
        names = [self.run_dir / n for n in _RUN_FILE_NAMES] + [self.data_dir]
        try:
            names += sorted(p for p in self.data_dir.iterdir()) if not self.data_dir.is_symlink() else []
        except OSError:
            pass
        for path in names:
            if path.is_symlink():
                raise UserError(
                    f"--resume {self.run_dir}: {relative_name(self.run_dir, path)} is a symbolic link "
                    f"(to {os.readlink(path)}), not the run's own file; remove it and resume again"
                )

    def probe_writable(self) -> None:
        """A ``UserError`` when the folder or its ``data/`` cannot take a new file (read-only,
        full, not ours), said before anything is driven."""
        for folder in (self.run_dir, self.data_dir):
            probe = folder / ".labflux-write-probe"
            try:
                with open_new(probe):
                    pass
            except OSError as exc:
                raise UserError(f"--resume {self.run_dir}: cannot write in {folder}: {exc.strerror or exc}") from None
            finally:
                remove_quietly(probe)

    # -- manifest ---------------------------------------------------------------------------
    def read_manifest(self) -> dict:
        """The manifest as this store wrote it (a JSON object: ``read_manifest``)."""
        return read_manifest(self.run_dir, required=(), check=False)

    def write_manifest(self, manifest: dict) -> None:
        """The manifest, with the journal's head as it is now (``chain.anchor``) under
        ``ANCHOR_KEY``: a journal later cut short is found by its readers."""
        manifest = {**manifest, ANCHOR_KEY: self.journal_head()}
        data = json.dumps(manifest, indent=2, sort_keys=True).encode()
        with storage(self.manifest_path, "manifest"):
            sha = atomic_write_bytes(self.manifest_path, data)
        self._placed(self.manifest_path, sha, len(data))

    def _placed(self, path: Path, sha256: str, size: int) -> None:
        """Journal a file's digest once it is in place (and remember it: ``remember_digest``)."""
        self.journal(Event.FILE, path=relative_name(self.run_dir, path), sha256=sha256, bytes=size)
        remember_digest(path, sha256, size)

    def commit_prepared(self, stem: str) -> bool:
        """A journaled repeat's prepared files put in place on resume (``complete_commit``),
        their digests journaled as a run's files are."""
        with storage(self.data_dir / f"{stem}.parquet", "m(t) file"):
            return complete_commit(self.data_dir, stem, self._placed)

    def update_manifest(self, **changes) -> dict:
        manifest = self.read_manifest()
        manifest.update(changes)
        self.write_manifest(manifest)
        return manifest

    # -- journal ----------------------------------------------------------------------------
    def journal(self, event: str, sync: bool = False, **fields) -> None:
        with storage(self.journal_path, "journal"), self._journal_lock:
            self._write_journal(event, sync, fields)

    def journal_head(self) -> dict:
        """The journal's head now (``chain.anchor``: its whole lines and the last one's link),
        the journal opened (a torn last line set aside) if it was not yet."""
        with storage(self.journal_path, "journal"), self._journal_lock:
            self._opened_journal()
            return anchor(self._n_lines, self._head)

    def _open_journal(self):
        return open_append(self.journal_path)

    def _opened_journal(self):
        """The journal open for appending, its chain's head known: read from the file when it
        was opened, or again when another process appended since (its size changed)."""
        journal = self._journal
        if journal is None:
            journal = self._journal = self._open_journal()
            self._read_head(journal)
        elif os.fstat(journal.fileno()).st_size != self._size:
            self._read_head(journal)
        return journal

    def _read_head(self, journal) -> None:
        raw = self.journal_path.read_bytes()
        lines, torn = split_lines(raw)
        if torn:
            self._mend_torn_line(journal, lines, torn)
            raw = self.journal_path.read_bytes()
            lines, torn = split_lines(raw)
        self._n_lines = len(lines)
        self._head = line_hash(lines[-1]) if lines else GENESIS
        self._size = len(raw)

    def _mend_torn_line(self, journal, lines: list[bytes], torn: bytes) -> None:
        """A last line without its newline (a crash while it was written): a whole record
        that links to the line before it only lacks its newline, which is added; anything else
        is cut from the journal and kept as ``journal.jsonl.torn`` (said in run.log), so the
        chain goes on from the last whole record and the resumed journal verifies intact."""
        try:
            record = json.loads(torn.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError):
            record = None
        if isinstance(record, dict) and record.get("prev") == (line_hash(lines[-1]) if lines else GENESIS):
            journal.write("\n")
            journal.flush()
            log.warning("journal: its last record lacked its newline (a crash as it was written): completed")
            return
        kept = self.journal_path.with_name(self.journal_path.name + ".torn")
        n = 1
        while os.path.lexists(kept):
            n += 1
            kept = self.journal_path.with_name(f"{self.journal_path.name}.torn{n}")
        with open_new(kept) as fh:
            fh.write(torn)
            fh.flush()
            os.fsync(fh.fileno())
        os.truncate(self.journal_path, sum(len(line) + 1 for line in lines))
        log.warning(
            "journal: its last line was torn by a crash (%d bytes, not a whole record): cut from the "
            "journal and kept as %s",
            len(torn),
            kept.name,
        )

    def _write_journal(self, event: str, sync: bool, fields: dict) -> None:
        journal = self._opened_journal()
        line = json.dumps({"event": event, "utc": utc_now(), **fields, "seq": self._n_lines, "prev": self._head})
        journal.write(line + "\n")
        journal.flush()
        self._n_lines += 1
        self._head = line_hash(line.encode())
        self._size = os.fstat(journal.fileno()).st_size
        if sync:
            os.fsync(journal.fileno())

    def events(self) -> list[dict]:
        """The journal's events; a line torn by a crash is skipped (``read_journal``)."""
        return read_journal(self.journal_path)

    def close(self) -> None:
        if self._journal is not None:
            journal, self._journal = self._journal, None
            try:
                journal.close()
            except OSError:  # its last write failed already (reported as a StorageFault)
                pass

    # -- data -------------------------------------------------------------------------------
    def file_identity(self) -> dict:
        """What each data file of the run says of where it came from, in its own metadata: the
        run id, labflux's version, commit and diff hash (``labflux.provenance.file_identity``)."""
        if self._identity is None:
            try:
                manifest = self.read_manifest()
            except UserError:  # a store written without a manifest (a bare RunStore): the folder's name only
                manifest = {}
            resumes = manifest.get("resumes") or [{}]  # a resumed run's files name the resume's code
            code = resumes[-1].get("provenance") or manifest.get("provenance")
            self._identity = file_identity(str(manifest.get("run_id") or self.run_dir.name), code)
        return self._identity

    def mt_metadata(self) -> dict:
        """What every m(t) file of the run carries beside its point's parameters: the run's
        identity, the columns' units and the m(t) schema version (``MT_SCHEMA_VERSION``)."""
        return {
            **self.file_identity(),
            "units": {c: COLUMN_UNITS[c] for c in MT_COLUMNS},
            "mt_schema": MT_SCHEMA_VERSION,
        }

    def repeat_writer(self, point: int, repeat: int, metadata: dict, flush_after_s: float = 0.0) -> RepeatWriter:
        return RepeatWriter(self.data_dir, point, repeat, metadata, on_placed=self._placed, flush_after_s=flush_after_s)

    def write_summary(self, rows: list[dict], extra_columns: tuple[str, ...] = ()) -> None:
        """The contract's columns in order, then ``extra_columns`` (the protocol's ``[metadata]``
        keys); every required column must be in each row, an optional one a row lacks is left
        empty, and other keys of the rows are not written."""
        columns = (*SUMMARY_COLUMNS, *(c for c in extra_columns if c not in SUMMARY_COLUMNS))
        table = table_from_rows(
            [{c: row[c] if c in REQUIRED_SUMMARY_COLUMNS else row.get(c) for c in columns} for row in rows], columns
        )
        # the journal's head as the summary was made, with the run's identity, in the Parquet metadata
        for path, tab, write in (
            (self.run_dir / SUMMARY_PARQUET_NAME, self._with_identity(table), pq.write_table),
            (self.run_dir / SUMMARY_CSV_NAME, table, pacsv.write_csv),
        ):
            buf = pa.BufferOutputStream()
            write(tab, buf)
            data = buf.getvalue().to_pybytes()
            with storage(path, "summary"):
                sha = atomic_write_bytes(path, data)
            self._placed(path, sha, len(data))

    def _with_identity(self, table: pa.Table) -> pa.Table:
        """The summary as summary.parquet keeps it: each field's unit, the run's identity and
        the summary schema version as key-value metadata (``labflux``, a JSON object). The CSV
        stays plain: its readers (``pandas.read_csv`` in scripts) take its first line for the header."""
        fields = [
            f.with_metadata({"unit": COLUMN_UNITS[f.name]}) if f.name in COLUMN_UNITS else f for f in table.schema
        ]
        meta = {**self.file_identity(), "summary_schema": SUMMARY_SCHEMA_VERSION, ANCHOR_KEY: self.journal_head()}
        return table.cast(pa.schema(fields)).replace_schema_metadata(
            {MT_METADATA_KEY: json.dumps(meta, sort_keys=True)}
        )
