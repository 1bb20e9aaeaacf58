"""``labflux guardian`` (hidden: started by a hardware run and by ``instrument shaker set``, not
by people): the shaker's guardian process (``labflux.safety.guardian``). Its ``[generator]``
comes as the rig file's table in JSON (written by the run from its checked rig file), checked
again as in the rig file when the guardian acts."""

from __future__ import annotations

import json
import math
from pathlib import Path

from labflux.errors import UserError
from labflux.safety.guardian import STALE_S, Guardian


def configure(p) -> None:
    p.add_argument("--pid", type=int, required=True, help="the process that drives the generator")
    p.add_argument("--pulse", required=True, help="its pulse file (labflux.safety.pulse)")
    p.add_argument("--generator", required=True, help="the rig file's [generator], as JSON")
    p.add_argument("--stale-s", type=float, default=STALE_S, help="a pulse older than this is a stalled holder")
    p.add_argument("--since", type=int, help="the holder's start time (/proc ticks): a reused pid is not it")
    p.add_argument("--run-dir", help="the run's folder: run.log and the journal get what the guardian did")
    p.set_defaults(func=guardian_command)


def guardian_command(args) -> int:
    if not (math.isfinite(args.stale_s) and args.stale_s > 0):
        raise UserError(f"--stale-s must be a positive number of seconds (got {args.stale_s:g})")
    try:
        table = json.loads(args.generator)
    except ValueError as exc:
        raise UserError(f"--generator: not JSON ({exc})") from None
    if not isinstance(table, dict):
        raise UserError("--generator: not a [generator] table")

    def section():
        """The ``[generator]`` checked as in the rig file: imported and made once the guardian acts
        (its start, beside every run, stays light)."""
        from labflux.backends.hardware_config import GeneratorConfig
        from labflux.tomlfile import validate_model

        return validate_model(table, GeneratorConfig, "--generator")

    guardian = Guardian(
        section,
        args.pid,
        Path(args.pulse),
        stale_s=args.stale_s,
        since=args.since,
        run_dir=Path(args.run_dir) if args.run_dir else None,
    )
    return guardian.watch()
