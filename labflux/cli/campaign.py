"""``labflux campaign run FILE``: several protocols in order as one resumable unit
(``labflux.campaign``); ``--dry-run`` prints each run's lab time and the visits to the bench."""

from __future__ import annotations

import sys
from functools import partial

from rich.console import Console

from labflux.cli import options
from labflux.errors import UserError


def configure(p) -> None:
    sub = p.add_subparsers(dest="campaign_action", metavar="ACTION")
    run = sub.add_parser("run", help="run a campaign file's protocols in order (or resume one, or plan it)")
    run.add_argument("file", metavar="FILE", help="the campaign TOML file (its [[run]] tables name the protocols)")
    run.add_argument(
        "--out", metavar="DIR", default="campaigns", help="where campaign folders are made (default: campaigns)"
    )
    run.add_argument("--resume", metavar="CAMPAIGN_DIR", help="go on with a stopped campaign in CAMPAIGN_DIR")
    run.add_argument(
        "--dry-run", action="store_true", help="print each run's plan summary and the visits; drive nothing"
    )
    run.add_argument("--notify", metavar="CMD", help="as labflux run --notify, for each run of the campaign")
    run.add_argument(
        "--log-level", choices=["debug", "info", "warning", "error"], default="info", help="each run's run.log"
    )
    options.quiet(run)
    run.set_defaults(func=run_command)
    p.set_defaults(func=lambda args: p.print_help() or 2)


def run_command(args) -> int:
    from labflux.campaigns.runner import dry_run, run_campaign

    console = Console()
    say = partial(console.print, markup=False, highlight=False, soft_wrap=True)
    if args.dry_run:
        if args.resume:
            raise UserError("--dry-run and --resume cannot be combined")
        dry_run(args.file, say)
        return 0
    from labflux.cli.run import print_points
    from labflux.running.progress import NullProgress, RichProgress
    from labflux.running.session import execute_run  # the runs themselves: never a dry run's

    def execute(prepared, *, out, announce):
        def shown(run_dir):
            say(f"Run folder: {run_dir}")
            announce(run_dir)

        done = execute_run(
            prepared,
            out=out,
            progress=NullProgress() if args.quiet else RichProgress(),
            announce=shown,
            note_line=None if args.quiet else lambda line: print(line, file=sys.stderr, flush=True),
            log_level=args.log_level,
            notify=args.notify,
        )
        if not args.quiet:
            print_points(done.rows, console)
        return done

    result = run_campaign(args.file, out=args.out, resume=args.resume, execute=execute, say=say)
    say(f"Next: labflux analyze {' '.join(str(p) for p in result.run_dirs)}")
    return 0
