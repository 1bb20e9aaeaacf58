"""What made a run's numbers: labflux's version and source, the environment, the host.

``collect()`` is the manifest's ``provenance`` block::

    {"labflux_version": "0.1.0",
     "source": {"commit": "b596a45...", "dirty": true, "diff_sha256": "9f2c...", "untracked": [...]},
     "python": {"version": "3.11.9", "implementation": "CPython", "executable": "..."},
     "dependencies": {"numpy": "2.1.3", "scipy": "1.14.1", ..., "pyvisa": null},
     "host": {"name": "...", "os": "Linux-6.8...", "machine": "x86_64", "cpu": "AMD EPYC ...", "cpus": 16}}

The source commit is recorded only when the imported ``labflux`` package really is a checkout:
the git top level of the package's own folder must track that folder as its ``labflux/``. An
installed wheel (``site-packages/labflux``) or labflux installed inside another repository (a
lab's own, with its ``.venv/``) is no checkout of labflux: ``source`` is None and no foreign
commit is recorded. A checkout with changes is ``dirty``; ``diff_sha256`` is the SHA-256 of
``git diff HEAD --binary`` followed by each untracked file under ``labflux/``, ``drivers/`` and
``protocols/`` (its path, a NUL, its bytes, a NUL, sorted by path), so two runs from the same
edits share it. Versions of the dependencies come from ``importlib.metadata`` (no module is
imported); a package that is not installed is null.

``differences(recorded, current)`` says, in words, where the code that analyses a run differs
from the code that acquired it (``labflux analyze``).
"""

from __future__ import annotations

import copy
import hashlib
import importlib.metadata
import os
import platform
import subprocess
import sys
from functools import cache
from pathlib import Path

from labflux.version import __version__

#: The distributions whose version can change a number labflux writes: the arrays, the fits,
#: the tables and files, the rig files' validation, the DEM's kernels and scenes, the drivers'
#: links, the figures.
NUMERIC_DEPENDENCIES = (
    "numpy",
    "scipy",
    "pandas",
    "pyarrow",
    "pydantic",
    "pydantic_core",
    "numba",
    "llvmlite",
    "matplotlib",
    "dask",
    "distributed",
    "pyserial",
    "pyvisa",
    "pyvisa-py",
)
#: The folders beside ``labflux/`` whose untracked files count in the diff's hash.
SOURCE_FOLDERS = ("labflux", "drivers", "protocols")
_GIT_TIMEOUT_S = 5.0


def package_dir() -> Path:
    """The folder of the imported labflux package."""
    return Path(__file__).resolve().parent


def _git(cwd: Path, *args: str) -> bytes | None:
    """``git args`` in ``cwd``: its standard output, or None when git is missing or refuses."""
    try:
        out = subprocess.run(
            ["git", *args], cwd=cwd, capture_output=True, timeout=_GIT_TIMEOUT_S, env={**os.environ, "LC_ALL": "C"}
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def source_state(package: Path | None = None) -> dict | None:
    """The commit, dirty flag and diff hash of labflux's own checkout; None when the package
    ``package`` (default: the imported one) is not the ``labflux/`` folder a git tree tracks."""
    package = (package or package_dir()).resolve()
    top = _git(package, "rev-parse", "--show-toplevel")
    if not top:
        return None
    toplevel = Path(top.decode().strip()).resolve()
    if toplevel / "labflux" != package:
        return None  # labflux installed inside someone else's repository (a lab's .venv)
    tracked = _git(toplevel, "ls-files", "--", "labflux/__init__.py")
    if not tracked or not tracked.strip():
        return None  # a folder named labflux that this repository does not track
    head = _git(toplevel, "rev-parse", "HEAD")
    if not head:
        return None
    diff = _git(toplevel, "diff", "HEAD", "--binary")
    others = _git(toplevel, "ls-files", "-z", "--others", "--exclude-standard", "--", *SOURCE_FOLDERS)
    if diff is None or others is None:
        return {"commit": head.decode().strip(), "dirty": None, "diff_sha256": None, "untracked": []}
    untracked = sorted(p for p in others.decode().split("\0") if p)
    digest = hashlib.sha256(diff)
    for name in untracked:
        digest.update(name.encode() + b"\0")
        try:
            digest.update((toplevel / name).read_bytes())
        except OSError:
            pass
        digest.update(b"\0")
    dirty = bool(diff) or bool(untracked)
    return {
        "commit": head.decode().strip(),
        "dirty": dirty,
        "diff_sha256": digest.hexdigest() if dirty else None,
        "untracked": untracked,
    }


def dependency_versions(names=NUMERIC_DEPENDENCIES) -> dict[str, str | None]:
    """Each distribution's installed version (None: not installed), without importing it."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.startswith(("model name", "Model", "Hardware")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@cache
def host() -> dict:
    """The host's name, OS, machine and CPU model (``/proc/cpuinfo`` on Linux)."""
    return {
        "name": platform.node(),
        "os": platform.platform(),
        "machine": platform.machine(),
        "cpu": _cpu_model(),
        "cpus": os.cpu_count(),
    }


def collect() -> dict:
    """The manifest's ``provenance`` block (the module's docstring says what is in it), a fresh
    copy each call of what this process worked out once (``_collected``)."""
    return copy.deepcopy(_collected())


@cache
def _collected() -> dict:
    """``collect``'s block, worked out once a process: the code a process runs is what it
    imported, so a run's manifest, a resume's and the closing headline's ``current_code`` ask
    git and the installed versions once (five git processes and 14 metadata reads a time)."""
    return {
        "labflux_version": __version__,
        "source": source_state(),
        "python": {
            "version": platform.python_version(),
            "implementation": platform.python_implementation(),
            "executable": sys.executable,
        },
        "dependencies": dependency_versions(),
        "host": host(),
    }


def file_identity(run_id: str, provenance: dict | None) -> dict:
    """What every data file of a run carries in its own metadata: the run id, labflux's version,
    its commit and the diff's hash (null when clean or not a checkout)."""
    provenance = provenance or {}
    source = provenance.get("source") or {}
    return {
        "run_id": run_id,
        "labflux_version": provenance.get("labflux_version"),
        "labflux_commit": source.get("commit"),
        "labflux_diff_sha256": source.get("diff_sha256"),
    }


def code_of(manifest: dict) -> dict:
    """The code a run was acquired with, as its manifest says (older manifests: their
    ``labflux_version`` and ``commit`` only, the dirty state unknown)."""
    provenance = manifest.get("provenance")
    if isinstance(provenance, dict):
        source = provenance.get("source") or {}
        return {
            "labflux_version": provenance.get("labflux_version"),
            "commit": source.get("commit"),
            "dirty": source.get("dirty"),
            "diff_sha256": source.get("diff_sha256"),
        }
    return {"labflux_version": manifest.get("labflux_version"), "commit": manifest.get("commit"), "dirty": None}


@cache
def current_code() -> dict:
    """``code_of`` this process's own labflux (worked out once a process, with ``collect``)."""
    return code_of({"provenance": _collected()})


def differences(recorded: dict, current: dict) -> list[str]:
    """Where the ``current`` code (``code_of({"provenance": collect()})``) differs from the
    ``recorded`` one (``code_of(manifest)``), in words; empty when they are the same."""
    out = []
    if recorded.get("labflux_version") != current.get("labflux_version"):
        out.append(f"labflux {recorded.get('labflux_version')} acquired, {current.get('labflux_version')} analyses")
    if recorded.get("commit") != current.get("commit"):
        out.append(f"commit {_short(recorded.get('commit'))} acquired, {_short(current.get('commit'))} analyses")
    elif recorded.get("dirty") is None and "diff_sha256" not in recorded:
        if current.get("dirty"):
            out.append("the acquiring tree's changes were not recorded; this tree has uncommitted changes")
    elif recorded.get("diff_sha256") != current.get("diff_sha256"):
        out.append(
            f"uncommitted changes {_diff(recorded)} acquired, {_diff(current)} analyse (same commit, other edits)"
        )
    return out


def _short(commit) -> str:
    return str(commit)[:12] if commit else "none (not a checkout)"


def _diff(code: dict) -> str:
    return f"diff {code['diff_sha256'][:12]}" if code.get("diff_sha256") else "none"
