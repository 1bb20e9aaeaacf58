"""Options that several commands share, spelled and explained once (``labflux.cli``)."""

from __future__ import annotations

import argparse

RIG_HELP = "rig file: ports, line settings and drivers of the instruments (hardware), or simulated rig parameters (sim)"


def rig(p, *, after: bool = False, help: str = RIG_HELP, names: tuple[str, ...] = ("--rig",)) -> None:
    """``--rig RIG.toml``. ``after``: a leaf parser that also accepts it after the instrument
    (``labflux instrument probe --rig rig.toml``) without undoing one given before it."""
    p.add_argument(
        *names, dest="rig", metavar="RIG.toml", help=help, **({"default": argparse.SUPPRESS} if after else {})
    )


def scene_executor(p, *, what: str) -> None:
    """Where DEM scenes are computed: ``--workers``, ``--scheduler``, ``--cluster``, ``--cache``."""
    p.add_argument("--workers", type=int, metavar="N", help=f"compute {what} on N local worker processes (Dask)")
    p.add_argument(
        "--scheduler", metavar="ADDR", help=f"compute {what} on an existing Dask scheduler (tcp://HOST:8786)"
    )
    p.add_argument(
        "--cluster",
        metavar="FILE",
        help=f"compute {what} on a SLURM/PBS cluster started from a dask-jobqueue spec file",
    )
    p.add_argument(
        "--cache",
        metavar="DIR",
        help="scene results folder, shared by a cluster's nodes (default: ~/.cache/labflux/dem/results)",
    )


def quiet(p) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress display")


def json_output(p, what: str = "the result as one JSON object") -> None:
    p.add_argument("--json", action="store_true", help=f"print {what}")


def stop_wait(p) -> None:
    """``--wait-s``: how long an emergency off waits for the process holding the rig to answer."""
    p.add_argument(
        "--wait-s",
        type=float,
        default=5.0,
        metavar="S",
        help="wait this long for the labflux process holding the generator to answer the stop "
        "request before sending the off past it (default 5 s)",
    )
