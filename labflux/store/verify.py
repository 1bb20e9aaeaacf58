"""``labflux verify``: does a run folder hold the files its run wrote, unchanged?

Every file the journal has a digest for (``labflux.store.integrity``) is compared with it; every
finished repeat's m(t) files must be there; each CSV must hold what its Parquet copy holds (the
m(t) files and the summary); the journal's lines must all be whole records (only its last may be
torn, by a crash while it was written). What cannot be checked is said, not counted as damage:
a file the journal has no digest for (a run written before digests were journaled). A journal
of an older schema (``labflux.store.records``) is said too, and read as such. The ``export/``
subfolder (``labflux export``'s output) is derived from the run's files and not checked: it is
named in a note.
"""

from __future__ import annotations

import json
import math
import pathlib
from dataclasses import dataclass, field

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from labflux.errors import LabfluxError, UserError
from labflux.store.chain import ANCHOR_KEY, NOT_A_RECORD, ChainCheck, check_anchor
from labflux.store.contract import (
    DATA_DIR_NAME,
    EXPORT_DIR_NAME,
    JOURNAL_NAME,
    MANIFEST_NAME,
    MT_CSV_METADATA_PREFIX,
    MT_METADATA_KEY,
    SUMMARY_CSV_NAME,
    SUMMARY_PARQUET_NAME,
)
from labflux.store.integrity import damage, finished_files, finished_repeats, recorded_digests
from labflux.store.journal import check_journal
from labflux.store.reader import read_manifest
from labflux.store.records import SCHEMA_VERSION, Event, RunBegun, read_record


@dataclass
class Verification:
    """What ``verify_run`` found in one run folder."""

    run_dir: pathlib.Path
    problems: list[tuple[str, str]] = field(default_factory=list)  #: (file, what is wrong)
    notes: list[str] = field(default_factory=list)  #: what could not be checked, and why
    n_checked: int = 0  #: files compared with their digest
    chained: int = 0  #: journal lines whose links were all checked (0: not chained, or broken)
    chain: ChainCheck | None = field(default=None, repr=False)

    @property
    def intact(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        """What ``labflux verify`` prints for the folder."""
        if self.intact:
            head = (
                f"{self.run_dir}: intact ({self.n_checked} file(s) match their checksums)"
                if self.n_checked
                else f"{self.run_dir}: no damage found, but not proven intact (no checksum to check against)"
            )
            return [head, *(f"  note: {n}" for n in self.notes)]
        return [
            f"{self.run_dir}: {len(self.problems)} problem(s)",
            *(f"  {name}: {what}" for name, what in self.problems),
            *(f"  note: {n}" for n in self.notes),
        ]


def verify_run(run_dir) -> Verification:
    """Check one run folder; a path that is no run folder at all is a ``UserError``."""
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: not a folder")
    if not (run_dir / MANIFEST_NAME).exists() and not (run_dir / JOURNAL_NAME).exists():
        raise UserError(f"{run_dir}: not a labflux run folder (no {MANIFEST_NAME}, no {JOURNAL_NAME})")
    report = Verification(run_dir)
    events = _journal_events(run_dir, report)
    digests = recorded_digests(events)
    expected = dict.fromkeys(digests)  # path → None, in order
    expected.setdefault(MANIFEST_NAME)
    for stem in finished_repeats(events):
        for suffix in (".parquet", ".csv"):
            expected.setdefault(f"{DATA_DIR_NAME}/{stem}{suffix}")
    unrecorded = []
    intact: set[str] = set()
    for name in expected:
        path = run_dir / name
        record = digests.get(name)
        if record is not None:
            why = damage(path, record)
            report.n_checked += why != "missing"
        elif not path.is_file():
            why = "missing" if not path.is_symlink() else "a symbolic link, not the file the run wrote"
        else:
            why = None
            unrecorded.append(name)
        if why is None:
            intact.add(name)
        else:
            report.problems.append((name, why))
    if unrecorded and digests:  # a run without any is said once (``_journal_events``)
        some = ", ".join(unrecorded[:3]) + (f" and {len(unrecorded) - 3} more" if len(unrecorded) > 3 else "")
        report.notes.append(
            f"no checksum recorded for {some} (written before labflux journaled checksums, "
            f"or by hand): not proven intact"
        )
    if MANIFEST_NAME in intact:
        _check_manifest(run_dir, report)
    _check_summary_anchor(run_dir, report)
    for name in expected:
        if name.endswith(".parquet") and name in intact and name[: -len(".parquet")] + ".csv" in intact:
            csv_name = name[: -len(".parquet")] + ".csv"
            why = _same_content(run_dir / name, run_dir / csv_name, mt=name.startswith(f"{DATA_DIR_NAME}/"))
            if why:
                report.problems.append((csv_name, f"differs from {pathlib.PurePath(name).name}: {why}"))
    summaries = [n for n in (SUMMARY_PARQUET_NAME, SUMMARY_CSV_NAME) if (run_dir / n).is_file()]
    if len(summaries) == 2 and SUMMARY_PARQUET_NAME not in expected:  # an unrecorded pair still agrees or not
        why = _same_content(run_dir / SUMMARY_PARQUET_NAME, run_dir / SUMMARY_CSV_NAME, mt=False)
        if why:
            report.problems.append((SUMMARY_CSV_NAME, f"differs from {SUMMARY_PARQUET_NAME}: {why}"))
    if (run_dir / EXPORT_DIR_NAME).is_dir():
        report.notes.append(
            f"{EXPORT_DIR_NAME}/ holds what labflux export made of the run's files: derived, re-made at will, not checked"
        )
    return report


def verify_runs(run_dirs) -> list[Verification]:
    return [verify_run(d) for d in run_dirs]


def _journal_events(run_dir: pathlib.Path, report: Verification) -> list[dict]:
    path = run_dir / JOURNAL_NAME
    if path.is_symlink() or not path.is_file():
        why = "a symbolic link" if path.is_symlink() else "a folder, not a file" if path.is_dir() else "missing"
        report.problems.append((JOURNAL_NAME, why + _beside_finished(run_dir) if why == "missing" else why))
        return []
    try:
        raw = path.read_bytes()
    except OSError as exc:
        report.problems.append((JOURNAL_NAME, f"unreadable ({exc.strerror or exc})"))
        return []
    if not raw:
        beside = _beside_finished(run_dir)
        if beside:
            report.problems.append((JOURNAL_NAME, "empty (0 bytes)" + beside))
    chain = check_journal(path, raw)
    if chain.torn:
        report.notes.append(f"{JOURNAL_NAME}: its last line is torn (a crash while it was written)")
    old = chain.unreadable
    if old:
        report.problems.append(
            (
                JOURNAL_NAME,
                f"line(s) {', '.join(map(str, old[:5]))}{' ...' if len(old) > 5 else ''} are not JSON records (damaged)",
            )
        )
    for problem in chain.problems:
        if not problem.endswith(NOT_A_RECORD):  # listed together above
            report.problems.append((JOURNAL_NAME, f"broken hash chain: {problem}"))
    report.chain = chain
    events = chain.records
    if events and not any(e.get("event") == Event.FILE for e in events):
        report.notes.append("the journal records no checksums (a run written before labflux journaled them)")
    schema = _schema_note(events)
    if schema:
        report.notes.append(f"{JOURNAL_NAME}: {schema}")
    note = chain.note()
    if note:
        report.notes.append(f"{JOURNAL_NAME}: {note}")
    elif chain.n_lines and not chain.problems:
        report.chained = chain.n_lines
    return events


def _beside_finished(run_dir: pathlib.Path) -> str:
    """ ", beside N finished data file(s): damage, not a fresh start" ("" when there are none)."""
    found = finished_files(run_dir)
    if not found:
        return ""
    return f", beside {len(found)} finished data file(s): the run's record is lost (damage, not a fresh start)"


def _check_summary_anchor(run_dir: pathlib.Path, report: Verification) -> None:
    """The journal must hold the head the summary recorded when it was written."""
    chain = report.chain
    if chain is None or not (run_dir / SUMMARY_PARQUET_NAME).is_file():
        return
    try:
        raw = (pq.read_schema(run_dir / SUMMARY_PARQUET_NAME).metadata or {}).get(MT_METADATA_KEY.encode())
        recorded = json.loads(raw).get(ANCHOR_KEY) if raw else None
    except Exception:  # noqa: BLE001 - a damaged summary is found by its checksum
        return
    why = check_anchor(chain, recorded, SUMMARY_PARQUET_NAME)
    if why:
        report.problems.append((JOURNAL_NAME, f"broken hash chain: {why}"))


def _schema_note(events: list[dict]) -> str | None:
    """What ``verify`` says of a journal not all of this code's schema: each attempt's version
    (its ``started`` or ``resumed`` record's) where it changes, e.g. "schema 1 (...), read as
    such; schema 2 from its resume at step 4"; None when every attempt wrote ``SCHEMA_VERSION``."""
    begun = [rec for ev in events if isinstance(rec := read_record(ev), RunBegun)]
    if all(rec.schema == SCHEMA_VERSION for rec in begun):
        return None
    parts: list[str] = []
    for k, rec in enumerate(begun):
        if k and rec.schema == begun[k - 1].schema:
            continue
        text = f"schema {rec.schema}"
        if rec.schema == 1:
            text += " (written before labflux declared its journal's schema), read as such"
        elif rec.schema < SCHEMA_VERSION:
            text += f" (older than this labflux's {SCHEMA_VERSION}), read as such"
        elif rec.schema > SCHEMA_VERSION:
            text += f" (newer than this labflux's {SCHEMA_VERSION}: fields it does not know are not checked)"
        if k:
            text += f" from its {'resume' if rec.resumed else 'start'} at step {rec.first_step}"
        parts.append(text)
    return "; ".join(parts)


def _check_manifest(run_dir: pathlib.Path, report: Verification) -> None:
    try:
        read_manifest(run_dir, check=False)  # its digest was compared already
    except LabfluxError as exc:
        report.problems.append((MANIFEST_NAME, str(exc).split(": ", 1)[-1]))


def _same_content(parquet: pathlib.Path, csv: pathlib.Path, mt: bool) -> str | None:
    """What differs between a Parquet file and its CSV copy, in words; None when they agree."""
    try:
        table = pq.read_table(parquet)
        with open(csv, "rb") as fh:
            first = fh.readline()
        csv_meta = None
        skip = 0
        if mt and first.startswith(MT_CSV_METADATA_PREFIX.encode()):
            csv_meta = json.loads(first.decode("utf-8").split(":", 1)[1])
            skip = 1
        types = {f.name: f.type for f in table.schema if not pa.types.is_null(f.type)}
        other = pacsv.read_csv(
            csv,
            read_options=pacsv.ReadOptions(skip_rows=skip),
            convert_options=pacsv.ConvertOptions(column_types=types, strings_can_be_null=True),
        )
    except Exception as exc:  # noqa: BLE001 - pyarrow and json raise many kinds
        return f"cannot be compared ({' '.join(str(exc).split())[:200]})"
    if other.column_names != table.column_names:
        return f"columns {other.column_names} where the Parquet file has {table.column_names}"
    if other.num_rows != table.num_rows:
        return f"{other.num_rows} rows where the Parquet file has {table.num_rows}"
    for name in table.column_names:
        a, b = table.column(name).to_pylist(), other.column(name).to_pylist()
        for row, (x, y) in enumerate(zip(a, b)):
            if not _same_cell(x, y):
                return f"{name} at row {row}: {y!r} where the Parquet file has {x!r}"
    if csv_meta is not None:
        raw = (table.schema.metadata or {}).get(MT_METADATA_KEY.encode())
        meta = json.loads(raw) if raw else {}
        changed = [k for k, v in csv_meta.items() if meta.get(k) != v]
        if changed:
            return f"metadata {', '.join(changed[:5])} differ"
    return None


def _same_cell(x, y) -> bool:
    if isinstance(x, float) and isinstance(y, float):
        return x == y or (math.isnan(x) and math.isnan(y))
    if x is None or y is None:
        return (x is None or x == "" or (isinstance(x, float) and math.isnan(x))) and (
            y is None or y == "" or (isinstance(y, float) and math.isnan(y))
        )
    return x == y
