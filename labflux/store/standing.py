"""Where a run stands, as every reader says it (``open_run``, ``analyze``, ``watch``, the web):
the manifest's status, checked against the folder.

- ``incomplete``: the manifest says ``complete`` but files the journal says exist are not there
  (a finished repeat's m(t) files, ``data/``, the journal, the summary): "incomplete: N files
  missing (names)", never "complete".
- ``stopped``: the manifest says ``running`` but no live process holds the run's lock
  (``labflux.store.run_lock``: kill -9, a full disk or a read-only folder ended it before its
  manifest could say so): "stopped (its process is gone)", with the command that resumes it,
  never an ETA.

Light: no pandas, no pyarrow (the web's list asks this of every run at every change).
"""

from __future__ import annotations

import os
import pathlib
import shlex
import socket
from dataclasses import dataclass

from labflux.store.contract import DATA_DIR_NAME, JOURNAL_NAME, SUMMARY_CSV_NAME, SUMMARY_PARQUET_NAME
from labflux.store.integrity import finished_repeats, prepared_beside, recorded_digests
from labflux.store.run_lock import lock_held

#: the manifest's key for the command that resumes the run (written when it starts)
RESUME_COMMAND_KEY = "resume_command"
#: how many missing files a one-line status names (the rest are counted)
NAMED_MISSING = 3


@dataclass(frozen=True)
class Standing:
    status: str  #: what a reader shows: the manifest's status, or ``incomplete``, or ``stopped``
    recorded: str  #: the manifest's status
    missing: tuple[str, ...] = ()  #: the files the journal says exist that are not there
    resume_command: str | None = None  #: for a stopped run

    @property
    def detail(self) -> str:
        """Why the status is not the manifest's, in words ("" when it is)."""
        parts = []
        if self.status == "stopped":
            parts.append("its process is gone")
            if self.resume_command:
                parts.append(f"resume with: {self.resume_command}")
        if self.missing:
            parts.append(missing_text(self.missing))
        return "; ".join(parts)

    def text(self) -> str:
        """One line: ``incomplete: 2 files missing (data/p000_r00.csv, summary.csv)``,
        ``stopped (its process is gone; resume with: ...)``, or the status."""
        if self.status == "incomplete":
            return f"incomplete: {missing_text(self.missing)}"
        return f"{self.status} ({self.detail})" if self.detail else self.status


def missing_text(missing) -> str:
    names = ", ".join(missing[:NAMED_MISSING]) + (
        f" and {len(missing) - NAMED_MISSING} more" if len(missing) > NAMED_MISSING else ""
    )
    return f"{len(missing)} file{'s' if len(missing) != 1 else ''} missing ({names})"


def standing_of(run_dir, manifest: dict, events: list[dict]) -> Standing:
    """Where the run in ``run_dir`` stands (its manifest and journal already read: the manifest
    first, as the journal grows after it)."""
    run_dir = pathlib.Path(run_dir)
    recorded = str(manifest.get("status") or "unknown")
    missing = tuple(missing_files(run_dir, events, recorded))
    if recorded == "running" and liveness(run_dir, manifest) == "gone":
        return Standing("stopped", recorded, missing, resume_command(run_dir, manifest))
    if recorded == "complete" and missing:
        return Standing("incomplete", recorded, missing)
    return Standing(recorded, recorded, missing)


def missing_files(run_dir, events: list[dict], recorded: str = "") -> list[str]:
    """The files the journal says the run wrote (a finished repeat's m(t) files, a recorded
    file) or that a finished run has (the summary), and ``data/`` and the journal, that are
    not there; a repeat's file still beside its place (prepared, not yet renamed) is there."""
    run_dir = pathlib.Path(run_dir)
    missing: list[str] = []
    journal = run_dir / JOURNAL_NAME
    try:
        if not journal.is_file() or journal.stat().st_size == 0:
            missing.append(JOURNAL_NAME)
    except OSError:
        missing.append(JOURNAL_NAME)
    data = run_dir / DATA_DIR_NAME
    if not data.is_dir():
        missing.append(f"{DATA_DIR_NAME}/")
    wanted: dict[str, None] = {}
    for stem in finished_repeats(events):
        for suffix in (".parquet", ".csv"):
            if not prepared_beside(run_dir, stem, suffix):
                wanted[f"{DATA_DIR_NAME}/{stem}{suffix}"] = None
    digests = recorded_digests(events)
    for name in digests:
        if not name.startswith(f"{DATA_DIR_NAME}/"):  # the run's own files (a repeat's: by the step)
            wanted[name] = None
    if recorded == "complete":
        wanted.update(dict.fromkeys((SUMMARY_PARQUET_NAME, SUMMARY_CSV_NAME)))
    for name in wanted:
        path = run_dir / name
        if not path.is_file() and not path.is_symlink():  # a link is damage the checksums name
            missing.append(name)
    return missing


def liveness(run_dir, manifest: dict) -> str:
    """ "live", "gone" or "unknown": by the run lock when the folder has one, else by the
    manifest's process id on this host (a run started before the lock)."""
    held = lock_held(run_dir)
    if held is not None:
        return "live" if held else "gone"
    pid, host = manifest.get("pid"), manifest.get("host")
    if isinstance(pid, int) and not isinstance(pid, bool) and host == socket.gethostname():
        return "live" if _process_alive(pid) else "gone"
    return "unknown"


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # someone else's (EPERM): alive
        return True
    return True


def resume_command(run_dir, manifest: dict) -> str:
    """The command that resumes the run (as its start recorded it, else from its manifest)."""
    recorded = manifest.get(RESUME_COMMAND_KEY)
    if isinstance(recorded, str) and recorded:
        return recorded
    words = ["labflux", "run", str(manifest.get("protocol_path") or "PROTOCOL")]
    backend = manifest.get("backend")
    if backend and backend != "sim":
        words += ["--backend", str(backend), "--rig", "RIG"]
    return (
        " ".join(shlex.quote(w) if w not in ("PROTOCOL", "RIG") else w for w in words)
        + " --resume "
        + shlex.quote(str(run_dir))
    )
