"""Run folders for analysis: a run's manifest and summary, and several runs stacked.

The folder's format and its readers belong to ``labflux.store`` (``read_summary``, ``read_mt``,
``mt_path``); here a run is loaded whole and several runs are analysed together by stacking
their summaries with a ``run_id`` column.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from labflux import provenance
from labflux.analysis.budget import point_budget, uncertainty_spec_of_manifest
from labflux.errors import UserError
from labflux.store import MANIFEST_NAME, mt_path, read_manifest, read_summary
from labflux.store.contract import BUDGET_COLUMNS
from labflux.store.integrity import check_existing_files
from labflux.store.journal import read_journal
from labflux.store.standing import standing_of


@dataclass
class Run:
    """One run folder: its manifest and its summary table."""

    path: pathlib.Path
    manifest: dict
    summary: pd.DataFrame
    notes: list[str] = field(default_factory=list)
    #: where the code that analyses differs from the code that acquired (``provenance.differences``)
    code_differences: list[str] = field(default_factory=list)
    #: the status as the folder shows it (``labflux.store.standing``): the manifest's, or
    #: "incomplete" (files missing), "stopped" (its process gone); ``status_text`` in one line
    status: str = ""
    status_text: str = ""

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
        return mt_path(self.path, point, repeat)


def load_run(path) -> Run:
    """Read one run folder; a missing or malformed file is a UserError naming it."""
    path = pathlib.Path(path)
    if not path.is_dir():
        raise UserError(f"{path}: not a run folder (no such directory)")
    manifest_path = path / MANIFEST_NAME
    if not manifest_path.is_file():
        raise UserError(f"{path}: not a run folder (no {MANIFEST_NAME})")
    manifest = read_manifest(path)
    check_existing_files(path)  # a damaged file of the run (its checksum) is refused, named
    summary = read_summary(path)
    run = Run(path=path, manifest=manifest, summary=summary)
    standing = standing_of(path, manifest, read_journal(path))  # a broken hash chain is refused, named
    run.status, run.status_text = standing.status, standing.text()
    if standing.status == "incomplete":
        run.notes.append(f"run {run.run_id} is {standing.text()}")
    elif standing.status != "complete":
        run.notes.append(f"run {run.run_id} has status {standing.text()!r}: its summary may lack points")
    if summary.empty:
        run.notes.append(f"run {run.run_id} has no points in its summary")
    elif not set(BUDGET_COLUMNS) <= set(summary.columns):
        with_budget(run)
    run.code_differences = _code_differences(manifest)
    if run.code_differences:
        run.notes.append(
            f"run {run.run_id} was acquired by other code than analyses it: {'; '.join(run.code_differences)}"
        )
    return run


def with_budget(run: Run) -> None:
    """A summary written before the uncertainty budget: its budget worked out from the summary's
    values and the run's recorded ``[uncertainty]`` (the defaults when it recorded none), said
    in the run's notes. The run folder is not touched."""
    spec = uncertainty_spec_of_manifest(run.manifest)
    rows = [point_budget(row, spec).columns() for row in run.summary.to_dict("records")]
    budget = pd.DataFrame(rows, index=run.summary.index, columns=list(BUDGET_COLUMNS))
    run.summary = pd.concat([run.summary.drop(columns=[c for c in BUDGET_COLUMNS if c in run.summary]), budget], axis=1)
    run.notes.append(
        f"run {run.run_id}'s summary predates the uncertainty budget: worked out here from its points and "
        f"the [uncertainty] {'it recorded' if _recorded_spec(run.manifest) else 'defaults'}"
    )


def _recorded_spec(manifest: dict) -> bool:
    config = (manifest.get("rig") or {}).get("config") or {}
    return isinstance(config, dict) and isinstance(config.get("uncertainty"), dict)


def _code_differences(manifest: dict) -> list[str]:
    """Where this process's code differs from the code of the run's start and of each resume."""
    acquired = [provenance.code_of(manifest)]
    for resume in manifest.get("resumes") or []:
        if isinstance(resume, dict) and isinstance(resume.get("provenance"), dict):
            acquired.append(provenance.code_of({"provenance": resume["provenance"]}))
    found: list[str] = []
    for code in acquired:
        found += [d for d in provenance.differences(code, provenance.current_code()) if d not in found]
    return found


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
    df["setup_key"] = setup_keys(df)
    return df


def setup_keys(points: pd.DataFrame) -> list[tuple[int, int]]:
    """One key per hole-and-grains pair, robust to float noise (0.1 µm resolution)."""
    return list(
        zip(
            np.round(points["hole_diameter_m"] * 1e7).astype(int),
            np.round(points["grain_diameter_m"] * 1e7).astype(int),
        )
    )
