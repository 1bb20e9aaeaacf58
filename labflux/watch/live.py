"""Refreshing the view: in place in the terminal (rich Live), in a background thread beside a
run (``labflux run --live``), or in a matplotlib window. Every refresh re-reads the folder."""

from __future__ import annotations

import os
import sys
import threading

from rich.console import Console
from rich.live import Live
from rich.text import Text

from labflux.errors import UserError
from labflux.watch.frame import read_frame
from labflux.watch.render import draw_figure, render_text

#: matplotlib backends that draw no window.
NON_INTERACTIVE_BACKENDS = ("agg", "pdf", "pgf", "ps", "svg", "cairo", "template")


def frame_text(run_dir, width: int, height: int, color: bool) -> str:
    """One frame as text; a folder that cannot be read right now is said in one line."""
    try:
        return render_text(read_frame(run_dir), width, height, color)
    except UserError as exc:
        return f"labflux watch: {exc}"


def live_view(run_dir, stop_event: threading.Event, interval_s: float = 1.0, console=None, screen: bool = True) -> None:
    """Redraw the frame of ``run_dir`` in place every ``interval_s`` until ``stop_event`` is set
    (or Ctrl-C, in the main thread). The terminal is restored on the way out."""
    console = console or Console()
    with Live(console=console, screen=screen, auto_refresh=False, transient=not screen) as live:
        while True:
            width, height = console.size
            text = frame_text(run_dir, width, height - 1, color=console.is_terminal)
            live.update(Text.from_ansi(text, no_wrap=True, overflow="crop"), refresh=True)
            if stop_event.wait(interval_s):
                return


class LiveView:
    """``live_view`` in a daemon thread beside a run in the same terminal; ``stop()`` ends it.

    It only reads the run folder, and an error in the view ends the view, never the run.
    """

    def __init__(self, run_dir, interval_s: float = 1.0, console=None):
        self.run_dir = run_dir
        self.interval_s = interval_s
        self.console = console
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="labflux-live-view", daemon=True)

    def _main(self) -> None:
        try:
            live_view(self.run_dir, self._stop, self.interval_s, console=self.console)
        except Exception as exc:  # the view must never stop the run
            self.error = exc

    def start(self) -> LiveView:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        if self.error is not None:
            print(f"labflux: the live view stopped: {type(self.error).__name__}: {self.error}", file=sys.stderr)


def start_live_view(run_dir, interval_s: float = 1.0) -> LiveView:
    """What ``labflux run --live`` calls once its run folder exists; call ``stop()`` after."""
    return LiveView(run_dir, interval_s).start()


def no_display_reason() -> str | None:
    """Why no matplotlib window can open here, in words; None when one can."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display here (DISPLAY and WAYLAND_DISPLAY are not set)"
    import matplotlib  # heavy: only for a window, never for the terminal's view

    backend = matplotlib.get_backend().lower()
    if backend in NON_INTERACTIVE_BACKENDS:
        return f"matplotlib's {backend} backend draws no window"
    return None


def window_loop(run_dir, interval_s: float, once: bool = False) -> None:
    """The frame in a matplotlib window, redrawn every ``interval_s`` until it is closed
    (``once``: drawn once, shown until closed)."""
    import matplotlib.pyplot as plt  # heavy: only for a window, never for the terminal's view

    fig = plt.figure("labflux watch", figsize=(11, 7))
    draw_figure(read_frame(run_dir), fig)
    if once:
        plt.show()
        return
    while plt.fignum_exists(fig.number):
        plt.pause(interval_s)
        if plt.fignum_exists(fig.number):
            draw_figure(read_frame(run_dir), fig)
