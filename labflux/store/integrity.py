"""The run folder's checksums: a file proves it is the one the run wrote.

When the store puts a file in place (an m(t) file renamed from its temporary name, the manifest
and the summary each time they are written) it journals its SHA-256::

    {"event": "file", "path": "data/p000_r00.parquet", "sha256": "…", "bytes": 52311, "utc": …}

The last record of a path is the file's digest. ``check_file`` compares a file with it and
raises a ``DataError`` naming a damaged one; the readers call it before they read a byte of
data, so a file with bytes overwritten is refused, never read back as numbers. A file the
journal has no record of (a run written before checksums were journaled, a file written by
hand elsewhere) is read as before; ``labflux verify`` says it could not be checked.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import time

from labflux.errors import DataError
from labflux.store.contract import DATA_DIR_NAME, JOURNAL_NAME, SUMMARY_CSV_NAME, SUMMARY_PARQUET_NAME, repeat_stem
from labflux.store.journal import read_journal
from labflux.store.records import Event, PointRedone, RepeatRecord, Rewound, read_record

#: A reader that finds a file newer than its record waits this long for the record (the store
#: journals the digest just after the rename) before it calls the file damaged [s].
RECORD_LAG_S = 0.2

_cache: dict[pathlib.Path, tuple[tuple[int, int], dict[str, dict]]] = {}


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_digest(path) -> tuple[str, int]:
    """SHA-256 and size of a file, read without following a symbolic link (``OSError`` then)."""
    digest = hashlib.sha256()
    size = 0
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    with os.fdopen(fd, "rb") as fh:
        while chunk := fh.read(1 << 20):
            digest.update(chunk)
            size += len(chunk)
    return digest.hexdigest(), size


def relative_name(run_dir, path) -> str:
    """How the journal names a file of the run folder: ``manifest.json``, ``data/p000_r00.csv``."""
    return pathlib.Path(path).relative_to(run_dir).as_posix()


def recorded_digests(events) -> dict[str, dict]:
    """Each path's last ``file`` record among journal events."""
    out: dict[str, dict] = {}
    for ev in events:
        if ev.get("event") == Event.FILE and isinstance(ev.get("path"), str) and isinstance(ev.get("sha256"), str):
            out[ev["path"]] = ev
    return out


def run_dir_of(path) -> pathlib.Path:
    """The run folder a file of it lies in (``data/`` files one level deeper)."""
    path = pathlib.Path(path)
    return path.parent.parent if path.parent.name == DATA_DIR_NAME else path.parent


def digests_of(run_dir) -> dict[str, dict]:
    """The run folder's recorded digests, read again only when its journal changed."""
    journal = pathlib.Path(run_dir) / JOURNAL_NAME
    try:
        st = journal.stat()
    except OSError:
        return {}
    key = (st.st_mtime_ns, st.st_size)
    hit = _cache.get(journal)
    if hit is not None and hit[0] == key:
        return hit[1]
    digests = recorded_digests(read_journal(journal))
    _cache[journal] = (key, digests)
    return digests


#: (path, inode, size, mtime) → digest of the files readers checked, so a live view that checks
#: a run every second reads a file again only once it changed
_seen: dict[tuple, tuple[str, int]] = {}


def _seen_key(path: pathlib.Path, st: os.stat_result) -> tuple:
    return (str(path), st.st_ino, st.st_size, st.st_mtime_ns)


def remember_digest(path, sha256: str, size: int) -> None:
    """The digest of a file this process has just put in place, computed from the bytes it
    wrote: a reader of the same process (the closing headline, a live view) trusts it while
    the file keeps its inode, size and mtime, as it trusts a digest it computed itself, and
    hashes again a file changed since."""
    path = pathlib.Path(path)
    try:
        st = os.stat(path, follow_symlinks=False)
    except OSError:
        return
    if len(_seen) > 100_000:
        _seen.clear()
    _seen[_seen_key(path, st)] = (sha256, size)


def damage(path, record: dict, cached: bool = False) -> str | None:
    """What is wrong with a file against its record, in words; None when it matches.
    ``cached``: trust a digest computed before for the same inode, size and mtime."""
    path = pathlib.Path(path)
    try:
        if path.is_symlink():
            return f"a symbolic link (to {os.readlink(path)}), not the file the run wrote"
        key = None
        if cached:
            key = _seen_key(path, path.stat())
        if key is not None and key in _seen:
            sha, size = _seen[key]
        else:
            sha, size = file_digest(path)
            if key is not None:
                if len(_seen) > 100_000:
                    _seen.clear()
                _seen[key] = (sha, size)
    except FileNotFoundError:
        return "missing"
    except OSError as exc:
        return f"unreadable ({exc.strerror or exc})"
    if sha == record["sha256"]:
        return None
    recorded = record.get("bytes")
    if isinstance(recorded, int) and recorded != size:
        return f"damaged: {size} bytes where the run wrote {recorded}"
    return "damaged: its SHA-256 is not the one the run recorded"


def check_file(path, run_dir=None) -> None:
    """Raise a ``DataError`` naming ``path`` when it does not match its journaled digest.

    A file the journal has no record of passes (see the module's doc); a mismatch is looked at
    once more after ``RECORD_LAG_S``, as a run being written journals a digest just after the
    rename a reader may have seen."""
    path = pathlib.Path(path)
    run_dir = pathlib.Path(run_dir) if run_dir is not None else run_dir_of(path)
    try:
        name = relative_name(run_dir, path)
    except ValueError:
        return
    for attempt in range(2):
        record = digests_of(run_dir).get(name)
        if record is None:
            return
        why = damage(path, record, cached=attempt == 0)
        if why is None or why == "missing":  # a reader that needs a missing file says so itself
            return
        if attempt == 0:
            time.sleep(RECORD_LAG_S)
    raise DataError(f"{path}: {why}; refused (labflux verify {run_dir} lists every damaged file)")


def check_existing_files(run_dir) -> None:
    """``check_file`` on every recorded file of a run folder that exists; one ``DataError``
    naming each damaged one."""
    run_dir = pathlib.Path(run_dir)
    damaged: list[str] = []
    for attempt in range(2):
        damaged = []
        for name, record in sorted(digests_of(run_dir).items()):
            why = damage(run_dir / name, record, cached=attempt == 0)
            if why is not None and why != "missing":
                damaged.append(f"{name} ({why})")
        if not damaged:
            return
        if attempt == 0:
            time.sleep(RECORD_LAG_S)
    raise DataError(
        f"{run_dir}: {len(damaged)} damaged file(s): {'; '.join(damaged[:5])}"
        f"{'; ...' if len(damaged) > 5 else ''}; refused (labflux verify {run_dir} lists them)"
    )


def finished_repeats(events) -> dict[str, int]:
    """File stem → step of each repeat the journal says is finished, after any ``rewound``
    record (a resume that redoes the steps from a damaged repeat on) and counting a point redone
    whole (``point_redone``: its earlier repeats set aside until each ``repeat_redone``)."""
    done: dict[str, int] = {}
    for ev in events:
        rec = read_record(ev)  # a line damaged so that it is no record is none of these
        if isinstance(rec, RepeatRecord) and isinstance(rec.file, str) and rec.file and isinstance(rec.step, int):
            done[rec.file] = rec.step
        elif isinstance(rec, Rewound) and isinstance(rec.step, int):
            done = {f: s for f, s in done.items() if s < rec.step}
        elif isinstance(rec, PointRedone) and isinstance(rec.point, int) and isinstance(rec.repeats, list):
            for r in rec.repeats:
                if isinstance(r, int):
                    done.pop(repeat_stem(rec.point, r), None)
    return done


def finished_files(run_dir) -> list[str]:
    """The run folder's finished data files (``data/*.parquet|csv``, the summary), as the
    journal names them: what a missing or emptied journal would lose."""
    run_dir = pathlib.Path(run_dir)
    found = [n for n in (SUMMARY_PARQUET_NAME, SUMMARY_CSV_NAME) if (run_dir / n).is_file()]
    try:
        found += sorted(
            f"{DATA_DIR_NAME}/{p.name}"
            for p in (run_dir / DATA_DIR_NAME).iterdir()
            if p.suffix in (".parquet", ".csv") and p.is_file()
        )
    except OSError:
        pass
    return found


def damaged_repeats(run_dir, events) -> list[tuple[int, str, str]]:
    """(step, file name, what is wrong) of each finished repeat whose m(t) file is damaged or
    missing (its Parquet or its CSV), in step order; a file without a record is judged only by
    being there."""
    run_dir = pathlib.Path(run_dir)
    digests = recorded_digests(events)
    out = []
    for stem, step in sorted(finished_repeats(events).items(), key=lambda item: item[1]):
        for suffix in (".parquet", ".csv"):
            name = f"{DATA_DIR_NAME}/{stem}{suffix}"
            if prepared_beside(run_dir, stem, suffix):
                continue  # journaled, its file still beside its place: a resume puts it there first
            record = digests.get(name)
            if record is not None:
                why = damage(run_dir / name, record)
            else:
                why = None if (run_dir / name).is_file() and not (run_dir / name).is_symlink() else "missing"
            if why is not None:
                out.append((step, name, why))
                break
    return out


def prepared_beside(run_dir: pathlib.Path, stem: str, suffix: str) -> bool:
    """A finished repeat's file written beside its place and not yet renamed (a stop between
    its journal line and the rename: ``RepeatWriter.prepare``), its place still empty."""
    data = run_dir / DATA_DIR_NAME
    beside = data / (f"{stem}.parquet.tmp" if suffix == ".parquet" else f"{stem}.csv.part")
    return not (data / f"{stem}{suffix}").exists() and beside.is_file() and not beside.is_symlink()
