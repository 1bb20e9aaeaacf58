"""What the live view shows, built from the run folder alone (read-only, through the store's
readers): the run's state and pace, the current repeat's m(t) with its running fit and Γ on
both sensors, and Φ of every point finished so far.

Points and repeats are numbered from 0, as in the file names (``p000_r00``) and the summary.
"""

from __future__ import annotations

import datetime as _dt
import functools
import math
import os
import pathlib
import time
from dataclasses import dataclass, field

import numpy as np

from labflux.analysis.flux import SlopeFit, runner_line
from labflux.analysis.repeats import point_statistics
from labflux.errors import UserError
from labflux.protocol import labtime
from labflux.protocol.labtime import finished_step_s
from labflux.store.confirm import read_confirmation
from labflux.store.contract import (
    DATA_DIR_NAME,
    JOURNAL_NAME,
    MANIFEST_NAME,
    RUN_LOG_NAME,
    SUMMARY_CSV_NAME,
    SUMMARY_PARQUET_NAME,
    mt_path,
)
from labflux.store.integrity import check_existing_files
from labflux.store.reader import (
    read_journal,
    read_manifest,
    read_mt,
    read_mt_metadata,
    read_mt_partial,
    read_summary,
)
from labflux.store.records import (
    BEGIN_EVENTS,
    END_EVENTS,
    Event,
    OperatorStepDone,
    OperatorWaiting,
    RepeatAbandoned,
    RepeatRecord,
    RunBegun,
    SkippedRepeat,
    read_record,
    steps_done,
)
from labflux.store.run_lock import lock_held
from labflux.store.standing import standing_of


@dataclass(frozen=True)
class CurrentRepeat:
    """The repeat being acquired (``in_progress``), else the last one finished."""

    point: int
    repeat: int
    stem: str
    in_progress: bool
    vibrated: bool
    frequency_hz: float
    gamma: float  #: the set-point (0 when unvibrated)
    transient_s: float
    acquisition_s: float
    t_s: np.ndarray
    mass_kg: np.ndarray
    gamma_a: np.ndarray
    gamma_b: np.ndarray
    fit: SlopeFit | None  #: least-squares slope after the transient; None while too few samples
    fit_note: str = ""  #: why there is no fit yet


@dataclass(frozen=True)
class PointFlux:
    """Φ of one point over its finished repeats; std is the paper's error bar (NaN for one repeat)."""

    point: int
    vibrated: bool
    frequency_hz: float
    gamma: float
    vmax_m_s: float
    flux_kg_s: float
    flux_std_kg_s: float
    n_repeats: int


@dataclass(frozen=True)
class OperatorWait:
    """An operator step the run waits on a person for (journal ``operator_waiting``); ``wait``
    numbers it for its confirmation (``labflux.store.confirm``)."""

    step: int
    wait: int
    kind: str
    message: str
    since_utc: str
    confirmed: dict | None  #: who confirmed it, when the run has not gone on yet; None while nobody has


@dataclass(frozen=True)
class Flag:
    """A repeat to look at: ``why`` is ``abandoned`` (redone after a fault), ``skipped`` or
    ``outliers`` (its fit left samples out), with the journal's words in ``detail``."""

    point: int
    repeat: int
    why: str
    detail: str


@dataclass(frozen=True)
class Frame:
    run_dir: pathlib.Path
    run_id: str
    protocol: str
    backend: str
    #: the manifest's status (planned, running, complete, interrupted, failed), or as the folder shows
    #: it: ``stopped`` (running, its process gone), ``incomplete`` (complete, files missing)
    status: str
    reason: str  #: why a run stopped (the manifest's ``reason``), else ""
    n_points: int
    n_repeats: int  #: repeats per point
    n_acquisitions: int
    acquisitions_done: int
    lab_done_s: float  #: estimated lab time of the steps done, plus the current repeat's acquired time
    lab_estimate_s: float  #: the plan's estimate for the whole run (manifest)
    wall_elapsed_s: float | None  #: wall time since the run (or its latest resume) started
    eta_s: float | None  #: wall time left at the pace so far (``labtime.eta``); None when unknown
    idle_s: float | None  #: wall time since the run last wrote its journal or m(t); None if unknown
    current: CurrentRepeat | None
    points: list[PointFlux] = field(default_factory=list)
    started_utc: str = ""  #: when the run was first started (the manifest), ISO 8601 UTC
    operator_wait: OperatorWait | None = None  #: the operator step waiting for a person, if any
    flagged: list[Flag] = field(default_factory=list)  #: repeats to look at (abandoned, skipped, outliers)
    #: lab time left that the backend spends on its clock (``labtime.eta``: operator steps only
    #: where a person does them); 0 once complete, None when not running
    rig_left_s: float | None = None
    progress: float = 0.0  #: 0 to 1 (``labtime.progress_fraction``): 1 once complete
    #: the status in one line as a reader says it (``labflux.store.standing``): "incomplete: 2 files
    #: missing (...)", "stopped (its process is gone; resume with: ...)"
    status_text: str = ""
    missing: list[str] = field(default_factory=list)  #: files the journal says exist that are not there
    resume_command: str | None = None  #: a stopped run's

    @property
    def running(self) -> bool:
        return self.status == "running"


def read_frame(run_dir, now: float | None = None, detail: bool = True) -> Frame:
    """The frame of a run folder as it is on disk now. A folder that is not a run is a
    ``UserError``; a half-written last journal line or m(t) row is left out.

    ``detail=False`` (a list of runs): no points, and no current repeat unless one is being
    acquired (its seconds count in the lab time done)."""
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: not a folder")
    manifest = read_manifest(run_dir)
    check_existing_files(run_dir)  # a damaged file (its journaled checksum) is refused, named
    events = read_journal(run_dir / JOURNAL_NAME)  # a broken hash chain is refused, named
    protocol = manifest.get("protocol") or {}
    acquisition_s = float(protocol.get("acquisition_s") or 0.0)
    transient_s = float(protocol.get("transient_s") or 0.0)
    now = time.time() if now is None else now
    standing = standing_of(
        run_dir, manifest, events
    )  # a dead run is "stopped", a complete one missing files "incomplete"
    recorded, status = standing.recorded, standing.status

    done = steps_done(events)
    acquired = [r for r in done if isinstance(r, RepeatRecord)]
    current = (
        _current_repeat(run_dir, acquired, transient_s, acquisition_s) if detail or recorded == "running" else None
    )
    in_progress_s = _acquired_s(current) if current is not None and current.in_progress else 0.0
    lab_done_s = sum(_step_lab_s(e, acquisition_s) for e in labtime.each_step_once(done)) + in_progress_s
    lab_estimate_s = float(manifest.get("estimated_lab_s") or 0.0)
    wall_elapsed_s, left = _pace(events, done, status, in_progress_s, manifest, acquisition_s, now)
    return Frame(
        run_dir=run_dir,
        run_id=str(manifest.get("run_id") or run_dir.name),
        protocol=str(protocol.get("name") or manifest.get("protocol_path") or "?"),
        backend=str(manifest.get("backend") or "?"),
        status=status,
        reason=standing.detail or str(manifest.get("reason") or ""),
        n_points=int(manifest.get("n_points") or 0),
        n_repeats=int(protocol.get("repeats") or 0),
        n_acquisitions=int(manifest.get("n_acquisitions") or 0),
        acquisitions_done=len({r.key for r in acquired}),
        lab_done_s=lab_done_s,
        lab_estimate_s=lab_estimate_s,
        wall_elapsed_s=wall_elapsed_s,
        eta_s=None if left is None else left.wall_left_s,
        idle_s=_idle_s(run_dir, now) if status == "running" else None,
        current=current,
        points=_points(run_dir, recorded, acquired) if detail else [],
        started_utc=str(manifest.get("started_utc") or ""),
        operator_wait=_operator_wait(run_dir, events) if status == "running" else None,
        flagged=_flags(events),
        rig_left_s=None if left is None else left.rig_left_s,
        progress=labtime.progress_fraction(lab_done_s, lab_estimate_s, status == "complete"),
        status_text=standing.text(),
        missing=list(standing.missing),
        resume_command=standing.resume_command,
    )


# -- the operator and the repeats to look at ----------------------------------------------------
def _operator_wait(run_dir: pathlib.Path, events: list[dict]) -> OperatorWait | None:
    """The last ``operator_waiting`` when nothing has happened since (confirmed, ended, resumed)."""
    for e in reversed(events):
        name = e.get("event")
        if name == Event.OPERATOR_WAITING:
            rec = read_record(e)
            if not isinstance(rec, OperatorWaiting):
                return None
            try:
                wait = int(rec.wait)
                confirmed = read_confirmation(run_dir, wait)
                step = int(rec.step)
            except (KeyError, TypeError, ValueError):
                return None
            return OperatorWait(
                step, wait, str(rec.kind or ""), str(rec.message or ""), str(e.get("utc") or ""), confirmed
            )
        if name in (Event.OPERATOR_CONFIRMED, Event.STEP_DONE, *BEGIN_EVENTS, *END_EVENTS):
            return None
    return None


def _flags(events: list[dict]) -> list[Flag]:
    flags = []
    for e in events:
        rec = read_record(e)
        if isinstance(rec, RepeatAbandoned):
            flags.append(Flag(int(rec.point), int(rec.repeat), "abandoned", str(rec.fault or "")))
        elif isinstance(rec, SkippedRepeat):
            flags.append(Flag(int(rec.point), int(rec.repeat), "skipped", str(rec.reason or "")))
        elif isinstance(rec, RepeatRecord) and e.get("event") == Event.STEP_DONE and int(rec.flux_outliers or 0) > 0:
            flags.append(
                Flag(
                    int(rec.point),
                    int(rec.repeat),
                    "outliers",
                    f"{int(rec.flux_outliers or 0)} sample(s) left out of the fit",
                )
            )
    return flags


# -- for a reader that refreshes (labflux serve) -------------------------------------------------
def read_log_tail(run_dir, max_lines: int = 40, max_bytes: int = 32_768) -> list[str]:
    """The last lines of the run's ``run.log`` (at most ``max_bytes`` read); [] without one."""

    path = pathlib.Path(run_dir) / RUN_LOG_NAME
    try:
        with open(path, "rb") as f:
            size = f.seek(0, 2)
            f.seek(max(0, size - max_bytes))
            data = f.read(max_bytes)
    except OSError:
        return []
    lines = data.decode("utf-8", errors="replace").splitlines()
    if size > max_bytes and lines:
        lines = lines[1:]  # the first one is cut
    return lines[-max_lines:]


def folder_signature(run_dir) -> tuple:
    """What changes when anything a frame shows changes: sizes and times of the manifest, the
    journal, run.log, the summary, ``data/``, the confirmations and the m(t) files being
    written, and whether a process holds the run's lock. A few
    ``stat`` calls, so it can be polled often; equal signatures mean an unchanged frame."""
    run_dir = pathlib.Path(run_dir)

    names = (MANIFEST_NAME, JOURNAL_NAME, RUN_LOG_NAME, SUMMARY_CSV_NAME, SUMMARY_PARQUET_NAME, DATA_DIR_NAME)
    sig = [_stat_key(run_dir / n) for n in names]  # data/'s time: a file in it added or removed
    sig.append(("lock", lock_held(run_dir)))  # the run's process ended: "stopped"
    try:
        with os.scandir(run_dir) as entries:
            sig += sorted((e.name, _stat_key(e)) for e in entries if e.name.startswith("operator-"))
        with os.scandir(run_dir / DATA_DIR_NAME) as entries:
            sig += sorted((e.name, _stat_key(e)) for e in entries if e.name.endswith(".part"))
    except OSError:
        pass
    return tuple(sig)


def _stat_key(path) -> tuple | None:
    try:
        st = path.stat(follow_symlinks=False) if isinstance(path, os.DirEntry) else os.lstat(path)
    except OSError:
        return None
    return (st.st_size, st.st_mtime_ns)


# -- the current repeat -------------------------------------------------------------------------
def _current_repeat(
    run_dir: pathlib.Path, acquired: list[RepeatRecord], transient_s: float, acquisition_s: float
) -> CurrentRepeat | None:
    found = _latest_repeat_data(run_dir, acquired)
    if found is None:
        return None
    data, meta, stem, in_progress = found
    t = data["t_s"].to_numpy(np.float64)
    m = data["mass_kg"].to_numpy(np.float64)
    transient_s = float(meta.get("transient_s", transient_s))
    fit, note = None, ""
    try:
        fit = runner_line(t, m, transient_s, meta)
    except UserError:
        note = f"fit after {transient_s:g} s: too few samples yet"
    vibrated = bool(meta.get("vibrated", False))
    return CurrentRepeat(
        point=int(meta.get("point", _stem_number(stem, "p"))),
        repeat=int(meta.get("repeat", _stem_number(stem, "r"))),
        stem=stem,
        in_progress=in_progress,
        vibrated=vibrated,
        frequency_hz=float(meta.get("frequency_hz", 0.0)),
        gamma=float(meta.get("gamma", 0.0)),
        transient_s=transient_s,
        acquisition_s=float(meta.get("acquisition_s", acquisition_s)),
        t_s=t,
        mass_kg=m,
        gamma_a=data["gamma_a"].to_numpy(np.float64),
        gamma_b=data["gamma_b"].to_numpy(np.float64),
        fit=fit,
        fit_note=note,
    )


def _latest_repeat_data(run_dir: pathlib.Path, acquired: list[RepeatRecord]):
    """(m(t), metadata, stem, in progress) of the newest ``.csv.part``, else of the last
    finished repeat; None before the first repeat."""
    parts = sorted((run_dir / DATA_DIR_NAME).glob("p*_r*.csv.part"), key=_mtime)
    if parts:
        stem = parts[-1].name.removesuffix(".csv.part")
        try:
            data, meta = read_mt_partial(parts[-1])
            return data, meta, stem, True
        except UserError:
            if parts[-1].exists():
                raise
            # renamed into place since it was listed (after the journal was read, which may not
            # have its record yet): the repeat it became, finished
            finished = run_dir / DATA_DIR_NAME / f"{stem}.csv"
            if finished.is_file():
                data, meta = read_mt(finished)
                return data, meta, stem, False
    if not acquired:
        return None
    path = mt_path(run_dir, acquired[-1].point, acquired[-1].repeat)
    if path is None:
        return None
    data, meta = read_mt(path)
    return data, meta, path.stem, False


def _stem_number(stem: str, prefix: str) -> int:
    """The point (``p``) or repeat (``r``) number of a file stem ``pNNN_rRR``."""
    for part in stem.split("_"):
        if part.startswith(prefix) and part[1:].isdigit():
            return int(part[1:])
    return -1


def _acquired_s(current: CurrentRepeat) -> float:
    return float(current.t_s[-1]) if current.t_s.size else 0.0


def _mtime(path: pathlib.Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:  # removed (renamed into place) since it was listed
        return -math.inf


def _idle_s(run_dir: pathlib.Path, now: float) -> float | None:
    # a finished m(t) file was last written before its repeat's journal line: the journal and
    # the files still being written (``.part``) are enough, and a ten-hour run has 600 others
    paths = [run_dir / JOURNAL_NAME, *(run_dir / DATA_DIR_NAME).glob("p*_r*.part")]
    latest = max((_mtime(p) for p in paths), default=-math.inf)
    return max(0.0, now - latest) if math.isfinite(latest) else None


# -- the points so far --------------------------------------------------------------------------
def _points(run_dir: pathlib.Path, status: str, acquired: list[RepeatRecord]) -> list[PointFlux]:
    """From the summary once the run has ended (it is rewritten then), else from the journal's
    finished repeats and each point's parameters in its first m(t) file's metadata."""
    if status != "running" and any((run_dir / n).is_file() for n in (SUMMARY_PARQUET_NAME, SUMMARY_CSV_NAME)):
        summary = read_summary(run_dir)
        summary = summary[summary["n_repeats"] > 0]
        return [
            PointFlux(
                int(r.point),
                bool(r.vibrated),
                float(r.frequency_hz),
                float(r.gamma),
                float(r.vmax_m_s),
                float(r.flux_kg_s),
                float(r.flux_std_kg_s),
                int(r.n_repeats),
            )
            for r in summary.itertuples()
        ]
    by_point: dict[int, dict[int, RepeatRecord]] = {}
    for r in acquired:
        by_point.setdefault(int(r.point), {})[int(r.repeat)] = r  # a resume redoes a repeat
    points = []
    for index in sorted(by_point):
        records = list(by_point[index].values())
        path = mt_path(run_dir, index, records[0].repeat)
        meta = _finished_metadata(path) if path is not None else {}
        stats = point_statistics([r.flux_kg_s for r in records])
        points.append(
            PointFlux(
                index,
                bool(meta.get("vibrated", False)),
                float(meta.get("frequency_hz", math.nan)),
                float(meta.get("gamma", math.nan)),
                float(meta.get("vmax_m_s", math.nan)),
                stats.flux_kg_s,
                stats.flux_std_kg_s,
                stats.n_repeats,
            )
        )
    return points


def _finished_metadata(path: pathlib.Path) -> dict:
    """A finished m(t) file's metadata, read once while the file stays the same (a reader that
    refreshes, ``labflux serve``, reads every point's again at each new line otherwise)."""
    try:
        st = path.stat()
    except OSError:
        return read_mt_metadata(path)  # says what is wrong
    return _metadata_cached(str(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=4096)
def _metadata_cached(path: str, size: int, mtime_ns: int) -> dict:
    return read_mt_metadata(pathlib.Path(path))


# -- lab time and pace --------------------------------------------------------------------------
def _step_lab_s(record: RepeatRecord | SkippedRepeat | OperatorStepDone, acquisition_s: float) -> float:
    """Lab time of one finished step (``labflux.protocol.labtime``: settling as measured)."""
    return finished_step_s(record, acquisition_s)


def _pace(events, done, status, in_progress_s, manifest, acquisition_s, now):
    """Wall time since the latest start (or resume), and what is left (``labtime.eta``, the
    progress bar's): the rig time the backend will still spend, and the wall time that takes
    at the pace since that start. None for what is left of a run not running (0 once complete)."""
    starts = [k for k, e in enumerate(events) if e.get("event") in BEGIN_EVENTS]
    begun = read_record(events[starts[-1]]) if starts else None
    if not isinstance(begun, RunBegun):
        return None, None
    t0 = _utc_seconds(events[starts[-1]].get("utc"))  # the store's time of the record
    if t0 is None:
        return None, None
    ended = [e for e in events[starts[-1] :] if e.get("event") in END_EVENTS]
    t1 = _utc_seconds(ended[-1].get("utc")) if ended else None
    wall_s = max(0.0, (t1 if t1 is not None else now) - t0)
    if status == "complete":
        return wall_s, labtime.Eta(0.0, 0.0)
    if status != "running":
        return wall_s, None
    # a run from before the manifest said so counted its operator steps as rig time
    spends = bool(manifest.get("operator_spends_rig_time", True))
    settle = ((manifest.get("protocol") or {}).get("settle")) or {}
    hold_s = float(settle.get("hold_s") or 0.0)
    tally = labtime.Done.of_records(done, acquisition_s, hold_s)
    since = labtime.Done.of_records([r for r in done if int(r.step) >= begun.first_step], acquisition_s, hold_s)
    return wall_s, labtime.eta(
        estimated_s=float(manifest.get("estimated_lab_s") or 0.0),
        estimated_operator_s=float(manifest.get("estimated_operator_s") or 0.0),
        done=tally,
        in_progress_s=in_progress_s,
        operator_spends_rig_time=spends,
        spent_rig_s=labtime.rig_spent_s(since.lab_s + in_progress_s, since.operator_s, spends),
        wall_s=wall_s,
    )


def _utc_seconds(text) -> float | None:
    try:
        return _dt.datetime.fromisoformat(str(text)).timestamp()
    except ValueError:
        return None
