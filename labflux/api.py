"""labflux from Python: run a protocol, open a run folder, read its data, analyse it, list runs.

    import labflux
    run = labflux.run("quickstart", out="runs", repeats=2)      # a Run
    run.summary                                                # pandas DataFrame, a row a point
    run.mt(point=1, repeat=0)                                  # that repeat's m(t)
    run.analyze()                                              # the fits, as fits.json has them
    labflux.runs("runs")                                       # every run in a folder
    labflux.verify(run.path).intact                            # its files as the run wrote them?
    labflux.stop("runs/quickstart-...").state                  # "off" only when confirmed
    labflux.shaker_off("rig.toml").state                       # the generator off: "off" or "unknown"

The CLI is a thin layer on the same functions (``labflux.running.session``, ``labflux.safety``:
``labflux stop`` and ``instrument shaker off`` are ``stop`` and ``shaker_off``): bad input raises
``labflux.UserError`` with the messages the CLI prints (a damaged run file: ``labflux.DataError``,
one kind of it); Ctrl-C (``KeyboardInterrupt``) stops a
run safely (shaker down and off, files closed) and leaves a folder ``--resume`` completes.
A run may be started from any thread; SIGTERM is only handled on the main thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from labflux.analysis.report import analyse_runs, write_analysis
from labflux.errors import DataError, UserError
from labflux.protocol.spec import load_protocol as _load
from labflux.running.prepare import prepare_run
from labflux.running.progress import NullProgress, RichProgress
from labflux.running.session import execute_run
from labflux.store import MANIFEST_NAME, SUMMARY_COLUMNS, mt_path, read_manifest, read_mt, read_summary
from labflux.store.integrity import check_existing_files
from labflux.store.journal import read_journal
from labflux.store.standing import standing_of


def load_protocol(path_or_name: str | Path, **overrides):
    """A protocol file or a shipped protocol by name, with overrides (``seed``,
    ``acquisition_s``, ``repeats``) applied; a ``ProtocolSpec``."""
    return _load(path_or_name).with_overrides(**overrides)


@dataclass(frozen=True)
class Run:
    """A run folder, read on demand (a run in progress shows what it has so far)."""

    path: Path

    @property
    def manifest(self) -> dict:
        return read_manifest(self.path)

    @property
    def status(self) -> str:
        """running, complete, interrupted or failed, as the manifest says, or as the folder shows
        it: ``incomplete`` (complete, but files its journal says exist are missing: ``missing``),
        ``stopped`` (running, but no live process holds the run: ``standing.resume_command``)."""
        return self.standing.status

    @property
    def standing(self):
        """Where the run stands (``labflux.store.standing.Standing``): its status, the files
        missing, the resume command of a stopped run; ``standing.text()`` says it in one line."""
        manifest = self.manifest  # first: the journal grows after it
        return standing_of(self.path, manifest, read_journal(self.path))

    @property
    def missing(self) -> list[str]:
        """The files the journal says the run wrote (or a complete run has) that are not there."""
        return list(self.standing.missing)

    @property
    def warnings(self) -> list[str]:
        """The quality gates' warnings of a finished run: one line a flagged repeat or point,
        the last saying how many repeats were flagged and why (empty: none flagged)."""
        return list(self.manifest.get("warnings") or [])

    @property
    def summary(self) -> pd.DataFrame:
        """The summary file's columns, one row per point (empty before the first point ends)."""
        try:
            return read_summary(self.path)
        except DataError:  # a damaged summary is never an empty one
            raise
        except UserError:
            if self.status == "complete":
                raise
            return pd.DataFrame(columns=list(SUMMARY_COLUMNS))

    @property
    def points(self) -> list[dict]:
        """Each point's row of the summary, as a dict (``point`` numbers as in the file names)."""
        return self.summary.to_dict("records")

    def mt(self, point: int, repeat: int) -> pd.DataFrame:
        """One repeat's m(t) (``t_s``, ``mass_kg``, ``stable``, Γ columns); the point's
        parameters and the repeat's fit are in ``.attrs["labflux"]``. A damaged file is a
        ``DataError`` naming it."""
        path = mt_path(self.path, point, repeat)
        if path is None:
            raise UserError(f"{self.path}: no m(t) file for point {point}, repeat {repeat}")
        df, meta = read_mt(path)
        df.attrs["labflux"] = meta
        return df

    def analyze(self, out: str | Path | None = None) -> dict:
        """The fits this run supports, as ``fits.json`` has them (refusals under ``refused``).
        With ``out``: ``labflux analyze``'s files (fits, points, figures, report) there too."""
        if out is not None:
            return write_analysis([self.path], Path(out)).analysis.fits_json()
        _, analysis = analyse_runs([self.path])
        return analysis.fits_json()


def open_run(path: str | Path) -> Run:
    """A run folder; ``UserError`` when it is not one, ``DataError`` naming each of its files
    that is not as its run wrote it (its journaled checksum), or a journal whose hash chain is
    broken. Its ``status`` says "incomplete" or "stopped" where the folder shows it."""
    path = Path(path)
    read_manifest(path)
    check_existing_files(path)
    read_journal(path)  # the chain (check_existing_files reads no journal without a manifest's digest)
    return Run(path)


def verify(path: str | Path):
    """Check a run folder's files (``labflux verify``): a ``Verification`` whose ``intact`` is
    True when every file matches its checksum, else ``problems`` lists (file, what is wrong)."""
    from labflux.store.verify import verify_run  # pyarrow: only when a run is verified

    return verify_run(path)


def stop(run_dir: str | Path, *, wait_s: float = 5.0):
    """Stop a run by its folder, as ``labflux stop RUN_DIR`` does: its process (the manifest names
    it) is asked to stop (shaker ramped down and off, files closed); it is given ``wait_s`` to
    answer. A hardware run that does not answer, or whose process is gone, gets the off over its
    generator's port. A ``RunStopReport``: ``state`` "off" only as the run (or its record, or the
    generator) confirmed, else "unknown"; ``lines`` say what was done, for a person. Never
    refused; a folder that is not a run: ``UserError``."""
    # the hardware rig's config and the drivers (0.4 s): only for a stop, not for labflux.run
    from labflux.backends.hardware_config import GeneratorConfig
    from labflux.safety.stop_run import stop_run

    return stop_run(run_dir, answer_s=_wait_s(wait_s), generator_model=GeneratorConfig, reason="labflux.stop")


def shaker_off(rig: str | Path, *, wait_s: float = 5.0):
    """Switch the shaker's generator off, as ``labflux instrument --rig RIG shaker off`` does:
    ``rig`` is a hardware rig file, whose ``[generator]`` names the port. A labflux process that
    holds the port (a run, ``shaker set``) is asked to stop and given ``wait_s`` to answer; one
    that does not has the off sent past it. An ``OffReport``: ``state`` "off" only when the
    generator answered that its output is off (``OUTP?`` 0), else "unknown" (switch the
    amplifier off by hand); ``lines`` say what was done. Never refused; a rig file that cannot
    be read, or whose ``[generator]`` is missing or wrong: ``UserError``."""
    # as in stop: the hardware rig's config and the drivers only for an emergency off
    from labflux.backends.hardware_config import load_generator_config
    from labflux.safety.emergency import generator_off

    answer_s = _wait_s(wait_s)
    return generator_off(load_generator_config(rig), answer_s=answer_s, reason="labflux.shaker_off")


def _wait_s(wait_s) -> float:
    """How long an emergency stop waits for the holder's answer: in (0, 600] s."""
    try:
        value = float(wait_s)
    except (TypeError, ValueError):
        raise UserError(f"wait_s must be a number of seconds in (0, 600] (got {wait_s!r})") from None
    if not (math.isfinite(value) and 0 < value <= 600):
        raise UserError(f"wait_s must be in (0, 600] s (got {value:g})")
    return value


@dataclass(frozen=True)
class CampaignRun:
    """A campaign folder: its runs, in the campaign's order, and its status."""

    path: Path
    runs: list[Run]
    status: str


def campaign(
    file: str | Path, *, out: str | Path = "campaigns", resume: str | Path | None = None, progress: bool = True
):
    """Run a campaign file's protocols in order, as ``labflux campaign run FILE`` does (``resume``:
    a stopped campaign's folder, to go on with); a ``CampaignRun``. Raises as ``run`` does, after
    the campaign's journal says where it stopped."""
    from labflux.campaigns.runner import run_campaign  # a campaign's machinery only for a campaign

    def execute(prepared, *, out, announce):
        return execute_run(
            prepared, out=out, announce=announce, progress=RichProgress() if progress else NullProgress()
        )

    result = run_campaign(file, out=out, resume=resume, execute=execute)
    return CampaignRun(result.path, [Run(p) for p in result.run_dirs], result.status)


def run(
    protocol,
    *,
    backend: str = "sim",
    rig: str | Path | None = None,
    out: str | Path = "runs",
    seed: int | None = None,
    progress: bool = True,
    speed: float | None = None,
    note: str | None = None,
    resume: str | Path | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    cluster: str | Path | None = None,
    cache: str | Path | None = None,
    **overrides,
) -> Run:
    """Run a protocol (a path, a shipped name or a ``ProtocolSpec``) to its end; the ``Run``.

    ``overrides``: ``acquisition_s``, ``repeats``. With the DEM flux model, ``workers``,
    ``scheduler`` or ``cluster`` compute the run's scenes first on Dask, ``cache`` keeps them.
    Raises ``UserError`` (bad input), ``RigFault`` (an instrument stopped the run) or
    ``KeyboardInterrupt``, with the rig left safe.
    """
    scenes = None
    if workers is not None or scheduler is not None or cluster is not None:
        scenes = {"workers": workers, "scheduler": scheduler, "cluster_file": cluster}
    prepared = prepare_run(
        protocol,
        backend=backend,
        rig=rig,
        speed=speed,
        resume=resume,
        overrides={"seed": seed, **overrides},
        note=note,
        scenes=scenes,
        dem_cache=cache,
    )
    done = execute_run(prepared, out=out, progress=RichProgress() if progress else NullProgress())
    return Run(done.run_dir)


def runs(directory: str | Path = "runs") -> pd.DataFrame:
    """One row a run folder under ``directory``: id, protocol, status (as ``Run.status``, or
    "damaged" for a journal whose chain is broken), backend, points, started, finished, path
    (oldest first)."""
    rows = []
    for manifest_path in sorted(Path(directory).glob(f"*/{MANIFEST_NAME}")):
        try:
            m = read_manifest(manifest_path.parent)
        except UserError:
            continue  # not readable as a run (damaged, not a manifest): not listed
        try:  # as the folder shows it: "stopped" (its process gone), "incomplete" (files missing)
            status = standing_of(manifest_path.parent, m, read_journal(manifest_path.parent)).status
        except UserError:
            status = "damaged"  # a broken journal: labflux verify names it
        rows.append(
            {
                "id": manifest_path.parent.name,
                "protocol": (m.get("protocol") or {}).get("name"),
                "status": status,
                "backend": m.get("backend"),
                "points": m.get("n_points"),
                "started": m.get("started_utc"),
                "finished": m.get("finished_utc"),
                "path": str(manifest_path.parent),
            }
        )
    columns = ["id", "protocol", "status", "backend", "points", "started", "finished", "path"]
    return pd.DataFrame(rows, columns=columns).sort_values("started", kind="stable").reset_index(drop=True)
