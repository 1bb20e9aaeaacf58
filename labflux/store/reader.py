"""Reading the run folder's data back: the manifest, the journal (``labflux.store.journal``), one
repeat's m(t) (finished, or still being written), and the summary checked against the contract. A missing or malformed
file is a ``UserError`` naming it; a file that does not match the digest the run journaled for
it, or holds values no balance can give, is a ``DataError`` (``labflux.store.integrity``).

Every reader opens files read-only and never writes, so a run can be read (watched) while
another process writes it: a journal line or an m(t) row torn by a write in flight is left out.
"""

from __future__ import annotations

import io
import json
import pathlib
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

from labflux.errors import DataError, UserError
from labflux.store import contract
from labflux.store.contract import (
    MANIFEST_NAME,
    MT_CSV_METADATA_PREFIX,
    MT_METADATA_KEY,
    REQUIRED_SUMMARY_COLUMNS,
    SUMMARY_BOOL_COLUMNS,
    SUMMARY_CSV_NAME,
    SUMMARY_PARQUET_NAME,
)
from labflux.store.integrity import check_file
from labflux.store.journal import read_journal  # noqa: F401 - with the other readers: labflux.store.writer reads it here

#: An m(t) value beyond these is no reading of the rig's balance or accelerometers: the file is
#: damaged (bytes overwritten read back as 1e307), not data. Mass [kg], Γ, time [s].
MT_VALUE_LIMITS = {"mass_kg": 1e3, "gamma_a": 1e3, "gamma_b": 1e3, "t_s": 1e8, "gamma_t_s": 1e8}


def read_manifest(run_dir, required: tuple[str, ...] = ("protocol",), check: bool = True) -> dict:
    """The manifest of a run folder; a folder without one is not a run. It must be a JSON
    object in UTF-8 with the ``required`` keys (a run's manifest has its ``protocol``) and, with
    ``check``, match its journaled checksum (the run's own writer, which knows what it wrote,
    reads without)."""
    path = pathlib.Path(run_dir) / MANIFEST_NAME
    if not path.is_file():
        raise UserError(f"{run_dir}: not a labflux run folder (no {MANIFEST_NAME})")
    if check:
        check_file(path, run_dir)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: unreadable manifest (not UTF-8 text: byte {exc.start})") from None
    except (OSError, ValueError, RecursionError) as exc:
        raise DataError(f"{path}: unreadable manifest ({_one_line(exc)})") from None
    if not isinstance(manifest, dict):
        raise DataError(f"{path}: unreadable manifest (not a JSON object)")
    for key in required:
        if key not in manifest:
            raise DataError(f"{path}: not a labflux manifest (no {key!r} key)")
    return manifest


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."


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
    import pandas as pd  # heavy (a run reads manifests here, never m(t)); after the read: a rename may come between

    text = raw[: raw.rfind(b"\n") + 1].decode("utf-8", errors="replace")
    meta: dict = {}
    lines = text.splitlines(keepends=True)
    if lines and lines[0].startswith(MT_CSV_METADATA_PREFIX):
        try:
            meta = json.loads(lines[0].split(":", 1)[1])
        except (ValueError, RecursionError) as exc:
            raise DataError(f"{path}: unreadable m(t) metadata ({_one_line(exc)})") from None
        lines = lines[1:]
    if not isinstance(meta, dict):
        raise DataError(f"{path}: unreadable m(t) metadata (not a JSON object)")
    if not lines:
        return contract.MT_SCHEMA.empty_table().to_pandas(), meta  # the schema at use: it loads pyarrow
    try:
        frame = pd.read_csv(io.StringIO("".join(lines)))
    except Exception as exc:  # pandas raises many kinds
        raise DataError(f"{path}: unreadable m(t) file ({_one_line(exc)})") from None
    missing = [c for c in ("t_s", "mass_kg") if c not in frame.columns]
    if missing:
        raise DataError(f"{path}: damaged m(t) file: no {' or '.join(missing)} column in its header")
    return _checked_mt(frame, path), meta


def read_mt_metadata(path) -> dict:
    """Only the metadata of an m(t) file (Parquet schema, or the CSV's first line)."""
    import pyarrow.parquet as pq  # heavy: not for a dry run, which reads no data file

    path = pathlib.Path(path)
    try:
        check_file(path)
        if path.suffix == ".parquet":
            raw = (pq.read_schema(path).metadata or {}).get(MT_METADATA_KEY.encode())
            meta = json.loads(raw) if raw else {}
        else:
            with path.open(encoding="utf-8") as fh:
                first = fh.readline()
            meta = json.loads(first.split(":", 1)[1]) if first.startswith(MT_CSV_METADATA_PREFIX) else {}
        if not isinstance(meta, dict):
            raise DataError(f"{path}: unreadable m(t) metadata (not a JSON object)")
        return meta
    except DataError:
        raise
    except Exception as exc:  # pyarrow and json raise many kinds (a RecursionError too)
        raise UserError(f"{path}: unreadable m(t) metadata ({_one_line(exc)})") from None


def read_mt(path) -> tuple[pd.DataFrame, dict]:
    """m(t) of one repeat (Parquet or CSV, by suffix) and its metadata (the ``labflux`` JSON
    object; empty when the file has none)."""
    import pandas as pd  # heavy: as in read_mt_partial
    import pyarrow.parquet as pq  # heavy: not for a dry run, which reads no data file

    path = pathlib.Path(path)
    meta: dict = {}
    check_file(path)
    try:
        if path.suffix == ".parquet":
            table = pq.read_table(path)
            raw = (table.schema.metadata or {}).get(MT_METADATA_KEY.encode())
            if raw:
                meta = json.loads(raw)
            frame = table.to_pandas()
        else:
            with path.open(encoding="utf-8") as fh:
                first = fh.readline()
            if first.startswith(MT_CSV_METADATA_PREFIX):
                meta = json.loads(first.split(":", 1)[1])
            frame = pd.read_csv(path, comment="#")
    except Exception as exc:  # pyarrow, pandas and json raise many kinds
        raise UserError(f"{path}: unreadable m(t) file ({_one_line(exc)})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{path}: unreadable m(t) metadata (not a JSON object)")
    return _checked_mt(frame, path), meta


def _checked_mt(frame: pd.DataFrame, path: pathlib.Path) -> pd.DataFrame:
    """The m(t) columns there are, as numbers a rig can give (``MT_VALUE_LIMITS``), times in
    order; else a ``DataError`` naming the file and the first bad column."""
    import pandas as pd  # heavy: as in read_mt_partial

    for col, limit in MT_VALUE_LIMITS.items():
        if col not in frame.columns:
            continue
        values = pd.to_numeric(frame[col], errors="coerce")
        text_cells = values.isna() & frame[col].notna()
        if text_cells.any():
            raise DataError(
                f"{path}: damaged m(t) file: {col} has a cell that is not a number "
                f"(row {int(np.argmax(text_cells.to_numpy()))})"
            )
        v = values.to_numpy(dtype=float)
        bad = np.isinf(v) | (np.abs(np.nan_to_num(v)) > limit)
        if col in ("t_s", "mass_kg"):
            bad |= np.isnan(v)
        if bad.any():
            row = int(np.argmax(bad))
            raise DataError(
                f"{path}: damaged m(t) file: {col} = {v[row]:.6g} at row {row}, beyond any "
                f"reading of the rig (|{col}| ≤ {limit:g})"
            )
        if col == "t_s" and len(v) > 1 and (np.diff(v) < 0).any():
            row = int(np.argmax(np.diff(v) < 0)) + 1
            raise DataError(f"{path}: damaged m(t) file: t_s goes back in time at row {row}")
    return frame


def read_summary(run_dir) -> pd.DataFrame:
    """The summary of a run folder (Parquet preferred, else CSV), one row per point.

    Every column of ``REQUIRED_SUMMARY_COLUMNS`` must be there; they come back typed (bool for
    ``vibrated``, numbers for the rest, NaN where a cell is not one); other columns are carried
    along as read.
    """
    import pandas as pd  # heavy: as in read_mt_partial

    run_dir = pathlib.Path(run_dir)
    if (run_dir / SUMMARY_PARQUET_NAME).is_file():
        check_file(run_dir / SUMMARY_PARQUET_NAME, run_dir)
    elif (run_dir / SUMMARY_CSV_NAME).is_file():
        check_file(run_dir / SUMMARY_CSV_NAME, run_dir)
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
    import pandas as pd  # heavy: as in read_mt_partial

    parquet = run_dir / SUMMARY_PARQUET_NAME
    csv = run_dir / SUMMARY_CSV_NAME
    try:
        if parquet.is_file():
            return pd.read_parquet(parquet)
        if csv.is_file():
            return pd.read_csv(csv, comment="#")
    except Exception as exc:  # pyarrow and pandas raise many kinds
        raise UserError(f"{run_dir}: unreadable summary ({exc})") from None
    raise UserError(f"{run_dir}: no {SUMMARY_PARQUET_NAME} or {SUMMARY_CSV_NAME} (has the run recorded a point yet?)")


def _as_bool(value) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("true", "1", "yes")
    return bool(value)
