"""Reading the run folder's data back: one repeat's m(t), and the summary checked against
the contract. A missing or malformed file is a ``UserError`` naming it."""

from __future__ import annotations

import json
import pathlib

import pandas as pd
import pyarrow.parquet as pq

from labflux.errors import UserError
from labflux.store.contract import (
    MT_CSV_METADATA_PREFIX,
    MT_METADATA_KEY,
    REQUIRED_SUMMARY_COLUMNS,
    SUMMARY_BOOL_COLUMNS,
    SUMMARY_CSV_NAME,
    SUMMARY_PARQUET_NAME,
)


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
