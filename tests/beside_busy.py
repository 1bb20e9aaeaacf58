"""Run pytest beside N CPU-bound processes: the suite on a busy machine, on purpose.

    python tests/beside_busy.py 4 -- tests/test_emergency_stop.py tests/test_resume_world.py -n 0
    python tests/beside_busy.py 4 --rounds 3 -- tests/test_safety.py

A tool, not a test (pytest does not collect it: its name does not start with ``test_``). It
starts the ``busy_processes`` of ``labflux bench --busy`` (a Python ``while True: pass`` each,
SIGINT at its default), runs ``python -m pytest ARGS`` beside them, kills and reaps them
however pytest ends (Ctrl-C too), and prints each round's exit status, wall time and the
machine's load average (``/proc/loadavg``) before and after. ``--rounds K`` runs pytest K times
in a row beside the same busy processes and stops at the first failing round. Its exit status is
pytest's (the last round's), so ``&&`` chains it. See docs/testing.md, "A busy machine".
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from labflux.bench.children import MAX_BUSY, busy_processes, sigint_default  # noqa: E402
from labflux.errors import UserError  # noqa: E402


def _load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" in argv:
        split = argv.index("--")
        own, pytest_args = argv[:split], argv[split + 1 :]
    else:
        own, pytest_args = argv, []
    parser = argparse.ArgumentParser(
        prog="python tests/beside_busy.py", description="Run pytest beside N CPU-bound processes."
    )
    parser.add_argument("busy", type=int, help="how many CPU-bound processes to run beside pytest (0-64)")
    parser.add_argument("--rounds", type=int, default=1, help="run pytest this many times in a row (default 1)")
    args = parser.parse_args(own)
    try:
        if not 0 <= args.busy <= MAX_BUSY:
            raise UserError(f"N must be between 0 and {MAX_BUSY} busy processes (got {args.busy})")
        if args.rounds < 1:
            raise UserError(f"--rounds must be at least 1 (got {args.rounds})")
    except UserError as exc:
        print(f"beside_busy: {exc}", file=sys.stderr)
        return 2
    if not pytest_args:
        print("beside_busy: name the pytest arguments after --, e.g. -- tests/test_safety.py -n 0", file=sys.stderr)
        return 2
    command = [sys.executable, "-m", "pytest", *pytest_args]
    rc = 0
    with busy_processes(args.busy):
        for round_no in range(1, args.rounds + 1):
            before, t0 = _load(), time.monotonic()
            print(f"beside_busy: round {round_no}/{args.rounds}, {args.busy} busy processes, load {before}: "
                  + " ".join(command[1:]), flush=True)
            rc = subprocess.call(command, cwd=ROOT, env=os.environ.copy(), preexec_fn=sigint_default)
            wall_s = time.monotonic() - t0
            print(f"beside_busy: round {round_no}: exit {rc}, {wall_s:.0f} s of wall time, "
                  f"load {before} before, {_load()} after", flush=True)
            if rc != 0:
                break
    return rc


if __name__ == "__main__":
    sys.exit(main())
