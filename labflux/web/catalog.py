"""The run folders ``labflux serve`` shows, found by id under the served directories, and their
files, with nothing from a URL ever leading out of those directories.

A run id is a folder name (one path component, checked against ``RUN_ID_RE``); a run is a
folder directly under a served directory, or in the ``runs/`` of a campaign folder directly
under it, holding a ``manifest.json``. A folder (or any file in
it) that is a symlink is followed only when it stays inside: a run folder must resolve inside
its served directory, a file inside its run folder, and a symlinked file is never served.
"""

from __future__ import annotations

import os
import pathlib
import re
from dataclasses import dataclass

from labflux.campaigns.journal import JOURNAL_NAME as CAMPAIGN_JOURNAL_NAME
from labflux.campaigns.journal import RUNS_FOLDER
from labflux.errors import UserError
from labflux.store.contract import (
    DATA_DIR_NAME,
    JOURNAL_NAME,
    MANIFEST_NAME,
    SUMMARY_CSV_NAME,
    SUMMARY_PARQUET_NAME,
)
from labflux.store.run_lock import lock_held

#: What a run id may be: a folder name as ``labflux run`` makes them (``quickstart-20260101T...``).
RUN_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]{0,199}")
#: What one component of a file's path in a run may be.
FILE_PART_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._+-]{0,199}")
#: How deep a run's files are listed (``data/x.csv``, ``analysis/mt/<run>/p000.png``).
MAX_FILE_DEPTH = 4
#: At most this many files of a run are listed.
MAX_FILES = 5000


def _inside(path: pathlib.Path, root: pathlib.Path) -> bool:
    """Whether ``path`` resolves (symlinks followed) inside ``root`` (resolved)."""
    try:
        real = pathlib.Path(os.path.realpath(path))
    except (OSError, ValueError):
        return False
    return real == root or root in real.parents


@dataclass(frozen=True)
class RunRef:
    run_id: str
    path: pathlib.Path  #: the run folder as found under its served directory
    root: pathlib.Path  #: the served directory (resolved)


class Catalog:
    """The served directories (each must exist) and the runs under them."""

    def __init__(self, dirs):
        self.roots: list[pathlib.Path] = []
        for d in dirs:
            path = pathlib.Path(d)
            if not path.is_dir():
                raise UserError(f"{d}: no such folder of runs")
            self.roots.append(pathlib.Path(os.path.realpath(path)))
        if not self.roots:
            raise UserError("no folder of runs to serve")

    def runs(self) -> list[RunRef]:
        """Every run under the served directories, by id (the first directory wins a name), and
        the runs of each campaign there (``<campaign>/runs/<run>``)."""
        seen: dict[str, RunRef] = {}
        for root in self.roots:
            for parent in (root, *campaign_runs_dirs(root)):
                try:
                    entries = sorted(os.scandir(parent), key=lambda e: e.name)
                except OSError:
                    continue
                for entry in entries:
                    if entry.name in seen or not RUN_ID_RE.fullmatch(entry.name):
                        continue
                    ref = self._ref(root, entry.name, parent)
                    if ref is not None:
                        seen[entry.name] = ref
        return list(seen.values())

    def find(self, run_id: str) -> RunRef | None:
        """The run of that id, None when there is none (or the id is not one)."""
        if not isinstance(run_id, str) or not RUN_ID_RE.fullmatch(run_id):
            return None
        for root in self.roots:
            for parent in (root, *campaign_runs_dirs(root)):
                ref = self._ref(root, run_id, parent)
                if ref is not None:
                    return ref
        return None

    @staticmethod
    def _ref(root: pathlib.Path, name: str, parent: pathlib.Path | None = None) -> RunRef | None:
        path = (parent if parent is not None else root) / name
        manifest = path / MANIFEST_NAME
        if not (path.is_dir() and _inside(path, root)):
            return None
        if manifest.is_symlink() or not manifest.is_file():
            return None
        return RunRef(name, path, root)

    def strays(self) -> list[str]:
        """Folders under the served directories that hold a manifest but whose names are no run
        id (renamed by hand): listed as such, never served."""
        found: list[str] = []
        for root in self.roots:
            try:
                entries = sorted(os.scandir(root), key=lambda e: e.name)
            except OSError:
                continue
            for entry in entries:
                if RUN_ID_RE.fullmatch(entry.name):
                    continue
                path = root / entry.name
                manifest = path / MANIFEST_NAME
                if path.is_dir() and _inside(path, root) and manifest.is_file() and not manifest.is_symlink():
                    found.append(entry.name)
        return found

    def signature(self) -> tuple:
        """Changes when a run is added or removed, a manifest or journal changes (a run's
        status and progress), a run's process ends (its lock: ``labflux.store.run_lock``) or a
        file it needs goes missing (``data/``, the summary): a few ``stat`` calls a run."""
        sig: list[tuple] = []
        for ref in self.runs():
            for name in (MANIFEST_NAME, JOURNAL_NAME, DATA_DIR_NAME, SUMMARY_PARQUET_NAME, SUMMARY_CSV_NAME):
                try:
                    st = os.lstat(ref.path / name)
                    sig.append((ref.run_id, name, st.st_size, st.st_mtime_ns))
                except OSError:
                    sig.append((ref.run_id, name, None))
            sig.append((ref.run_id, "lock", lock_held(ref.path)))  # a dead run shows "stopped"
        return tuple(sig)


def campaign_runs_dirs(root: pathlib.Path) -> list[pathlib.Path]:
    """The ``runs/`` folder of each campaign directly under ``root`` (a folder with a
    ``campaign.jsonl``), inside ``root``, no symlink on the way."""
    try:
        entries = sorted(os.scandir(root), key=lambda e: e.name)
    except OSError:
        return []
    found = []
    for e in entries:
        if not RUN_ID_RE.fullmatch(e.name) or not e.is_dir(follow_symlinks=False):
            continue
        runs = root / e.name / RUNS_FOLDER
        journal = root / e.name / CAMPAIGN_JOURNAL_NAME
        if journal.is_file() and not journal.is_symlink() and runs.is_dir() and not runs.is_symlink():
            found.append(runs)
    return found


def run_files(ref: RunRef) -> list[str]:
    """The run's regular files (no symlink, no folder that is one), as paths relative to the run
    folder with ``/``, sorted; the confirmations and partial files included."""
    found: list[str] = []
    base = pathlib.Path(os.path.realpath(ref.path))

    def walk(folder: pathlib.Path, parts: tuple[str, ...]) -> None:
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError:
            return
        for e in entries:
            if len(found) >= MAX_FILES or not FILE_PART_RE.fullmatch(e.name) or e.is_symlink():
                continue
            if e.is_file(follow_symlinks=False):
                if _one_name(e):
                    found.append("/".join((*parts, e.name)))
            elif e.is_dir(follow_symlinks=False) and len(parts) + 1 < MAX_FILE_DEPTH:
                walk(folder / e.name, (*parts, e.name))

    walk(base, ())
    return found


def run_file(ref: RunRef, rel: str) -> pathlib.Path | None:
    """The file at ``rel`` (``data/p000_r00.csv``) in the run, None unless it is a regular file
    inside the run folder reached without a symlink (checked on every component)."""
    if not isinstance(rel, str) or not rel or len(rel) > 1000:
        return None
    parts = rel.split("/")
    if len(parts) > MAX_FILE_DEPTH or not all(FILE_PART_RE.fullmatch(p) for p in parts):
        return None
    base = pathlib.Path(os.path.realpath(ref.path))
    if not _inside(base, ref.root):
        return None
    path = base
    for part in parts:
        path = path / part
        if path.is_symlink():
            return None
    if not path.is_file() or not _inside(path, base):
        return None
    try:
        if os.lstat(path).st_nlink != 1:  # a hard link: maybe to a file outside
            return None
    except OSError:
        return None
    return path


def _one_name(entry: os.DirEntry) -> bool:
    """Whether the file has this one name (no hard link elsewhere)."""
    try:
        return entry.stat(follow_symlinks=False).st_nlink == 1
    except OSError:
        return False
