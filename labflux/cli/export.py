"""``labflux export RUN_DIR --to nexus|ro-crate [--out PATH] [--force]``: a run in formats other
tools read (``labflux.export``)."""

from __future__ import annotations

import time

from labflux.export import EXPORT_DIR_NAME, FORMATS, export_run


def configure(p) -> None:
    p.description = (
        "Write a run folder as a NeXus/HDF5 file (an NXdata per repeat with units on every dataset, the points with "
        "their uncertainty budgets) or as an RO-Crate describing the run as a Process Run (its files, the protocol, "
        f"the journal, the operator's actions, the instruments, the software). Default output: the run's "
        f"{EXPORT_DIR_NAME}/ folder, which labflux verify does not count as the run's files. Needs the extra: "
        "pip install 'labflux[export]'."
    )
    p.add_argument("run", metavar="RUN_DIR", help="a run folder")
    p.add_argument("--to", required=True, choices=list(FORMATS), help="nexus (one .nxs file) or ro-crate (a folder)")
    p.add_argument(
        "--out",
        metavar="PATH",
        help=f"the file (nexus) or folder (ro-crate) to write (default: RUN_DIR/{EXPORT_DIR_NAME}/<run-id>.nxs or .crate)",
    )
    p.add_argument("--force", action="store_true", help="replace an export already at PATH")
    p.set_defaults(func=_main)


def _main(args) -> int:
    start = time.perf_counter()
    target = export_run(args.run, args.to, args.out, force=args.force)
    size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file()) if target.is_dir() else target.stat().st_size
    print(f"wrote {target} ({size / 1e6:.3g} MB, {time.perf_counter() - start:.2g} s)")
    return 0
