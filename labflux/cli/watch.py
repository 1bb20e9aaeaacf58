"""``labflux watch RUN_DIR``: the live view of a run, from its folder alone."""

from __future__ import annotations

import shutil
import sys
import threading

from labflux.errors import UserError
from labflux.watch.frame import read_frame
from labflux.watch.live import live_view, no_display_reason, window_loop
from labflux.watch.render import render_text


def configure(p) -> None:
    p.description = (
        "Draw a run's current repeat (m(t) with its running fit, Γ on both sensors), Φ of every "
        "point so far against v_max, and the run's state and ETA, refreshed in place. It only reads the run "
        "folder, so it can watch a run started elsewhere (another terminal, over SSH) without disturbing it. "
        "Ctrl-C stops watching (the run goes on)."
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run folder (runs/<protocol>-<time>)")
    p.add_argument("--once", action="store_true", help="print one frame and exit (for scripts)")
    p.add_argument("--interval", type=float, default=1.0, metavar="S", help="seconds between refreshes (default 1)")
    p.add_argument("--window", action="store_true", help="also draw the view in a matplotlib window")
    p.set_defaults(func=watch_command)


#: --interval's allowed range [s].
MIN_INTERVAL_S = 0.05
MAX_INTERVAL_S = 3600.0


def watch_command(args) -> int:
    if not MIN_INTERVAL_S <= args.interval <= MAX_INTERVAL_S:
        raise UserError(f"--interval {args.interval:g}: must be between {MIN_INTERVAL_S:g} and {MAX_INTERVAL_S:g} s")
    frame = read_frame(args.run_dir)  # a folder that is not a run stops here (exit 2)
    if args.window:
        why = no_display_reason()
        if why is None:
            try:
                window_loop(args.run_dir, args.interval, once=args.once)
            except KeyboardInterrupt:
                pass
            return 0
        print(f"labflux watch --window: {why}; showing the view in the terminal instead", file=sys.stderr)
    if args.once:
        width, height = shutil.get_terminal_size((100, 32))
        print(render_text(frame, width, height - 1, color=sys.stdout.isatty()))
        return 0
    try:
        live_view(args.run_dir, threading.Event(), args.interval)
    except KeyboardInterrupt:
        pass  # Ctrl-C is how one stops watching: the terminal is restored, the run goes on
    return 0
