"""The processes a bench starts beside itself (not a bench): CPU-bound ones for ``--busy N``,
and the rule every child follows, SIGINT at its default.

A bench started under ``&``, nohup or some CI runners inherits SIGINT ignored, and its children
inherit that from it: a Ctrl-C (or a test's SIGINT) would then leave them running. Each child
is started with SIGINT back at its default, so it stops with its terminal's foreground group,
and the bench kills and reaps what it started on any way out (``busy_processes``).
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
from collections.abc import Iterator

from labflux.errors import UserError

#: the most ``--busy`` processes a bench starts
MAX_BUSY = 64


def sigint_default() -> None:
    """``preexec_fn`` of every child a bench starts: SIGINT at its default, whatever the bench
    inherited."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def check_busy(n: int) -> None:
    """``--busy N`` as a user error unless 0 <= N <= ``MAX_BUSY``."""
    if not 0 <= n <= MAX_BUSY:
        raise UserError(f"--busy must be between 0 and {MAX_BUSY} processes (got {n})")


@contextlib.contextmanager
def busy_processes(n: int) -> Iterator[list[subprocess.Popen]]:
    """``n`` CPU-bound processes (a Python loop each) for the ``with`` block, killed and reaped
    when it ends, by an error or Ctrl-C too."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(n):
            # quiet: a Ctrl-C at the terminal reaches them too, and each would print its traceback
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", "while True: pass"],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    preexec_fn=sigint_default,
                )
            )
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()
