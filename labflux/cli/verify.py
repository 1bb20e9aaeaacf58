"""``labflux verify RUN_DIR...``: each run folder's files against the checksums its run
journaled (``labflux.store.verify``)."""

from __future__ import annotations

from labflux.store.verify import verify_run


def configure(p) -> None:
    p.description = (
        "Check every file of each run folder against the SHA-256 its run journaled, that every finished "
        "repeat's files are there, and that each CSV holds what its Parquet copy holds. Exit 0: intact; 1: each "
        "damaged or missing file named, with what is wrong."
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folder(s)")
    p.set_defaults(func=verify_command)


def verify_command(args) -> int:
    reports = [verify_run(d) for d in args.run_dirs]
    for report in reports:
        print("\n".join(report.lines()))
    return 0 if all(r.intact for r in reports) else 1
