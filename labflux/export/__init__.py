"""``labflux export``: a run folder in formats other tools read, written beside its own files.

- ``nexus``: one NeXus/HDF5 file (``labflux.export.nexus``, h5py): an NXentry with an NXdata per
  repeat (m(t), units on every dataset, the repeat's fit as attributes) and the points with
  their uncertainty budgets;
- ``ro-crate``: an RO-Crate folder (``labflux.export.ro_crate``, the ``rocrate`` library) that
  describes the run as a Process Run: the run's files, the protocol as its plan, the journal as
  what happened, the operator's steps and confirmations as actions, the instruments (with their
  certificates where the run recorded them), the software with its versions.

Both read the run folder through ``labflux.store`` and never write into its own files: by
default they go to the run's ``export/`` subfolder (``EXPORT_DIR_NAME``), which ``labflux
verify`` knows is derived (it checks the run's files, not the exports). h5py and rocrate are the
optional extra ``export`` (``pip install 'labflux[export]'``); without them the command says so
in one line.
"""

from __future__ import annotations

import importlib
import os
import pathlib
import shutil

from labflux.errors import UserError
from labflux.store.contract import EXPORT_DIR_NAME

#: ``--to`` → (module, its writer, the library it needs, the file or folder's suffix)
FORMATS: dict[str, tuple[str, str, str, str]] = {
    "nexus": ("labflux.export.nexus", "write_nexus", "h5py", ".nxs"),
    "ro-crate": ("labflux.export.ro_crate", "write_ro_crate", "rocrate", ".crate"),
}


def require(library: str) -> None:
    """Import ``library`` or raise the one-line hint to install the extra."""
    try:
        importlib.import_module(library)
    except ImportError:
        raise UserError(
            f"labflux export needs {library}, which is not installed: pip install 'labflux[export]'"
        ) from None


def default_target(run_dir: pathlib.Path, run_id: str, to: str) -> pathlib.Path:
    """``<run>/export/<run-id>.nxs`` or ``<run>/export/<run-id>.crate``."""
    return pathlib.Path(run_dir) / EXPORT_DIR_NAME / f"{run_id}{FORMATS[to][3]}"


def export_run(run_dir, to: str, out=None, force: bool = False) -> pathlib.Path:
    """Write the export ``to`` ("nexus" or "ro-crate") of the run folder ``run_dir`` to ``out``
    (a file or folder; default ``default_target``); returns where it is. An export already
    there is refused unless ``force`` (then replaced whole, never half)."""
    from labflux.analysis.runs import load_run  # pandas and the budget: only when exporting

    if to not in FORMATS:
        raise UserError(f"--to {to!r}: one of {', '.join(FORMATS)}")
    module, writer, library, _ = FORMATS[to]
    require(library)
    run = load_run(run_dir)  # refuses a folder that is not a run, or one whose files are damaged
    target = pathlib.Path(out) if out is not None else default_target(run.path, run.run_id, to)
    if target.exists() and not force:
        raise UserError(f"{target}: an export is already there (--force replaces it, or give --out)")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{target.parent}: cannot create the output folder ({exc.strerror})") from None
    part = target.with_name(f".{target.name}.part")  # written whole here, then put in place
    _remove(part)
    try:
        getattr(importlib.import_module(module), writer)(run, part)
        if target.exists():
            _remove(target)
        os.replace(part, target)
    except OSError as exc:
        _remove(part)
        raise UserError(f"{target}: cannot write the export ({exc.strerror or exc})") from None
    except BaseException:
        _remove(part)
        raise
    return target


def _remove(path: pathlib.Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
