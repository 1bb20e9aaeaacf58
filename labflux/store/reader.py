"""Reading the run folder's data back: the manifest, the journal, one repeat's m(t) (finished,
or still being written), and the summary checked against the contract. A missing or malformed
file is a ``UserError`` naming it.

Every reader opens files read-only and never writes, so a run can be read (watched) while
another process writes it: a journal line or an m(t) row torn by a write in flight is left out.
"""

from __future__ import annotations

import io
import json
import pathlib

import pandas as pd
import pyarrow.parquet as pq

from labflux.errors import UserError
from labflux.store.contract import (
    JOURNAL_NAME,
    MANIFEST_NAME,
    MT_CSV_METADATA_PREFIX,
    MT_METADATA_KEY,
    MT_SCHEMA,
    REQUIRED_SUMMARY_COLUMNS,
    SUMMARY_BOOL_COLUMNS,
    SUMMARY_CSV_NAME,
    SUMMARY_PARQUET_NAME,
)


def read_manifest(run_dir) -> dict:
    """The manifest of a run folder; a folder without one is not a run."""
    path = pathlib.Path(run_dir) / MANIFEST_NAME
    if not path.is_file():
        raise UserError(f"{run_dir}: not a labflux run folder (no {MANIFEST_NAME})")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict):
        raise UserError(f"{path}: unreadable manifest (not a JSON object)")
    return manifest


def read_journal(path) -> list[dict]:
    """The events of a journal (``journal.jsonl``, or the run folder holding it), in order.

    A missing journal has no events; a line that is not a JSON object (torn by a crash, or
    being written now) is skipped.
    """
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / JOURNAL_NAME
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise UserError(f"{path}: unreadable journal ({exc})") from None
    events = []
    for line in text.splitlines():
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(event, dict):
            events.append(event)
    return events


def read_mt_partial(path) -> tuple[pd.DataFrame, dict]:
    """m(t) of a repeat still being acquired (``data/pNNN_rRR.csv.part``) and its metadata.

    Only whole rows are read: a last line without its newline (being written) is left out, and
    so is a file cut before its header (no rows yet).
    """
    path = pathlib.Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise UserError(f"{path}: unreadable m(t) file ({exc})") from None
    text = raw[: raw.rfind(b"\n") + 1].decode("utf-8", errors="replace")
    meta: dict = {}
    lines = text.splitlines(keepends=True)
    if lines and lines[0].startswith(MT_CSV_METADATA_PREFIX):
        try:
            meta = json.loads(lines[0].split(":", 1)[1])
        except json.JSONDecodeError as exc:
            raise UserError(f"{path}: unreadable m(t) metadata ({exc})") from None
        lines = lines[1:]
    if not lines:
        return MT_SCHEMA.empty_table().to_pandas(), meta
    try:
        frame = pd.read_csv(io.StringIO("".join(lines)))
    except Exception as exc:  # pandas raises many kinds
        raise UserError(f"{path}: unreadable m(t) file ({exc})") from None
    return frame, meta


def read_mt_metadata(path) -> dict:
    """Only the metadata of an m(t) file (Parquet schema, or the CSV's first line)."""
    path = pathlib.Path(path)
    try:
        if path.suffix == ".parquet":
            raw = (pq.read_schema(path).metadata or {}).get(MT_METADATA_KEY.encode())
            return json.loads(raw) if raw else {}
        with path.open(encoding="utf-8") as fh:
            first = fh.readline()
        return json.loads(first.split(":", 1)[1]) if first.startswith(MT_CSV_METADATA_PREFIX) else {}
    except Exception as exc:  # pyarrow and json raise many kinds
        raise UserError(f"{path}: unreadable m(t) metadata ({exc})") from None


def read_mt(path) -> tuple[pd.DataFrame, dict]:
    """m(t) of one repeat (Parquet or CSV, by suffix) and its metadata (the ``labflux`` JSON
    object; empty when the file has none)."""
    path = pathlib.Path(path)
    meta: dict = {}
    try:
        if path.suffix == ".parquet":
            table = pq.read_table(path)
            raw = (table.schema.metadata or {}).get(MT_METADATA_KEY.encode())
            if raw:
                meta = json.loads(raw)
            return table.to_pandas(), meta
        with path.open() as fh:
            first = fh.readline()
        if first.startswith(MT_CSV_METADATA_PREFIX):
            meta = json.loads(first.split(":", 1)[1])
        return pd.read_csv(path, comment="#"), meta
    except Exception as exc:  # pyarrow, pandas and json raise many kinds
        raise UserError(f"{path}: unreadable m(t) file ({exc})") from None


def read_summary(run_dir) -> pd.DataFrame:
    """The summary of a run folder (Parquet preferred, else CSV), one row per point.

    Every column of ``REQUIRED_SUMMARY_COLUMNS`` must be there; they come back typed (bool for
    ``vibrated``, numbers for the rest, NaN where a cell is not one); other columns are carried
    along as read.
    """
    run_dir = pathlib.Path(run_dir)
    summary = _read_summary_file(run_dir)
    missing = [c for c in REQUIRED_SUMMARY_COLUMNS if c not in summary.columns]
    if missing:
        raise UserError(f"{run_dir}: summary lacks column(s) {', '.join(missing)}")
    summary = summary.copy()
    for col in REQUIRED_SUMMARY_COLUMNS:
        if col in SUMMARY_BOOL_COLUMNS:
            summary[col] = summary[col].map(_as_bool)
        else:
            summary[col] = pd.to_numeric(summary[col], errors="coerce")
    return summary


def _read_summary_file(run_dir: pathlib.Path) -> pd.DataFrame:
    parquet = run_dir / SUMMARY_PARQUET_NAME
    csv = run_dir / SUMMARY_CSV_NAME
    try:
        if parquet.is_file():
            return pd.read_parquet(parquet)
        if csv.is_file():
            return pd.read_csv(csv, comment="#")
    except Exception as exc:  # pyarrow and pandas raise many kinds
        raise UserError(f"{run_dir}: unreadable summary ({exc})") from None
    raise UserError(
        f"{run_dir}: no {SUMMARY_PARQUET_NAME} or {SUMMARY_CSV_NAME} (has the run recorded a point yet?)"
    )


def _as_bool(value) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("true", "1", "yes")
    return bool(value)
