"""``labflux stop RUN_DIR``: the emergency stop of a run by its folder (``labflux.safety.stop_run``,
as ``labflux.stop`` from Python): the run's process is asked to stop (shaker ramped down and off,
files closed) and its recorded state is said; a hardware run that does not answer gets the off
over its generator's port (``instrument shaker off``'s path). Never refused: exit 0 when the
output is confirmed off, 3 when it is not (said so), 2 for a folder that is not a run."""

from __future__ import annotations

import math
import sys

from labflux.backends.hardware_config import GeneratorConfig
from labflux.cli import options
from labflux.errors import UserError
from labflux.safety.stop_run import stop_run


def configure(p) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="the folder of the run to stop")
    options.stop_wait(p)
    p.set_defaults(func=stop_command)


def stop_command(args) -> int:
    if not (math.isfinite(args.wait_s) and 0 < args.wait_s <= 600):
        raise UserError(f"--wait-s must be in (0, 600] s (got {args.wait_s:g})")
    report = stop_run(args.run_dir, answer_s=args.wait_s, generator_model=GeneratorConfig)
    for line in report.lines[:-1]:
        print(line, flush=True)
    print(report.lines[-1], file=sys.stdout if report.state == "off" else sys.stderr, flush=True)
    return report.exit_status
