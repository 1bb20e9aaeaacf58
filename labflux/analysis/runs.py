"""Reading run folders (the data contract of ``labflux.store``) for analysis.

A run folder holds ``manifest.json``, ``summary.parquet``/``summary.csv`` (one row per point)
and ``data/p{point:03d}_r{repeat:02d}.parquet``/``.csv`` (m(t) of one repeat). Several runs
are analysed together by stacking their summaries with a ``run_id`` column.
"""

from __future__ import annotations

import json
import pathlib
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from labflux.errors import UserError

#: Summary columns the analysis relies on (the rest are carried along).
REQUIRED_COLUMNS = (
    "point",
    "setup",
    "hole_diameter_m",
    "grain_diameter_m",
    "bulk_density_kg_m3",
    "vibrated",
    "frequency_hz",
    "gamma",
    "amplitude_m",
    "vmax_m_s",
    "flux_kg_s",
    "flux_std_kg_s",
    "n_repeats",
)


@dataclass
class Run:
    """One run folder: its manifest and its summary table."""

    path: pathlib.Path
    manifest: dict
    summary: pd.DataFrame
    notes: list[str] = field(default_factory=list)

    @property
    def run_id(self) -> str:
        return str(self.manifest.get("run_id") or self.path.name)

    @property
    def protocol(self) -> dict:
        return self.manifest.get("protocol") or {}

    @property
    def protocol_name(self) -> str:
        return str(self.protocol.get("name") or pathlib.Path(str(self.manifest.get("protocol_path", "?"))).stem)

    @property
    def transient_s(self) -> float:
        return float(self.protocol.get("transient_s") or 0.0)

    def mt_path(self, point: int, repeat: int) -> pathlib.Path | None:
        """The m(t) file of one repeat (Parquet preferred), or None when neither exists."""
        stem = self.path / "data" / f"p{int(point):03d}_r{int(repeat):02d}"
        for suffix in (".parquet", ".csv"):
            p = stem.with_suffix(suffix)
            if p.is_file():
                return p
        return None


def load_run(path) -> Run:
    """Read one run folder; a missing or malformed file is a UserError naming it."""
    path = pathlib.Path(path)
    if not path.is_dir():
        raise UserError(f"{path}: not a run folder (no such directory)")
    manifest_path = path / "manifest.json"
    if not manifest_path.is_file():
        raise UserError(f"{path}: not a run folder (no manifest.json)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{manifest_path}: unreadable manifest ({exc})") from None
    if not isinstance(manifest, dict):
        raise UserError(f"{manifest_path}: manifest is not a JSON object")
    summary = _read_summary(path)
    missing = [c for c in REQUIRED_COLUMNS if c not in summary.columns]
    if missing:
        raise UserError(f"{path}: summary lacks column(s) {', '.join(missing)}")
    summary = summary.copy()
    summary["vibrated"] = summary["vibrated"].map(_as_bool)
    for col in REQUIRED_COLUMNS:
        if col not in ("vibrated",):
            summary[col] = pd.to_numeric(summary[col], errors="coerce")
    run = Run(path=path, manifest=manifest, summary=summary)
    status = manifest.get("status")
    if status != "complete":
        run.notes.append(f"run {run.run_id} has status {status!r}: its summary may lack points")
    if summary.empty:
        run.notes.append(f"run {run.run_id} has no points in its summary")
    return run


def _read_summary(path: pathlib.Path) -> pd.DataFrame:
    parquet = path / "summary.parquet"
    csv = path / "summary.csv"
    try:
        if parquet.is_file():
            return pd.read_parquet(parquet)
        if csv.is_file():
            return pd.read_csv(csv, comment="#")
    except Exception as exc:  # pyarrow and pandas raise many kinds
        raise UserError(f"{path}: unreadable summary ({exc})") from None
    raise UserError(f"{path}: no summary.parquet or summary.csv (has the run recorded a point yet?)")


def _as_bool(value) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("true", "1", "yes")
    return bool(value)


def load_runs(paths) -> list[Run]:
    paths = list(paths)
    if not paths:
        raise UserError("no run folder given")
    runs = [load_run(p) for p in paths]
    ids = [r.run_id for r in runs]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise UserError(f"run folder(s) given twice: {', '.join(dupes)}")
    return runs


def combined_points(runs: list[Run]) -> pd.DataFrame:
    """All points of all runs, one row each, with ``run_id`` and ``run_index`` columns."""
    frames = []
    for i, run in enumerate(runs):
        df = run.summary.copy()
        df.insert(0, "run_id", run.run_id)
        df.insert(1, "run_index", i)
        frames.append(df)
    df = pd.concat(frames, ignore_index=True)
    # One key per hole-and-grains pair, robust to float noise (0.1 µm resolution).
    df["setup_key"] = list(zip(np.round(df["hole_diameter_m"] * 1e7).astype(int), np.round(df["grain_diameter_m"] * 1e7).astype(int)))
    return df


def read_mt(path: pathlib.Path) -> tuple[pd.DataFrame, dict]:
    """m(t) of one repeat and its metadata (the ``labflux`` JSON object)."""
    path = pathlib.Path(path)
    meta: dict = {}
    try:
        if path.suffix == ".parquet":
            import pyarrow.parquet as pq

            table = pq.read_table(path)
            raw = (table.schema.metadata or {}).get(b"labflux")
            if raw:
                meta = json.loads(raw)
            return table.to_pandas(), meta
        with path.open() as fh:
            first = fh.readline()
        if first.startswith("# labflux:"):
            meta = json.loads(first.split(":", 1)[1])
        return pd.read_csv(path, comment="#"), meta
    except Exception as exc:
        raise UserError(f"{path}: unreadable m(t) file ({exc})") from None
