"""``labflux bench guardian``: kill -9 of a hardware run over the emulated instruments while it
drives the shaker, and the wall seconds until its guardian (``labflux.safety.guardian``) has the
emulated generator's output off, confirmed (the guardian's ``guardian_acted`` journal record says
``OUTP?`` answered 0). Each try is one run (``labflux run quickstart --backend hardware``, a
child process, as a user starts it) over a fresh ``EmulatedRig``; printed per try, then the
median, against the issue's 10 s.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from labflux.bench.children import sigint_default
from labflux.errors import UserError
from labflux.safety.guardian import holder_alive
from labflux.safety.stop_request import ask_to_stop
from labflux.sim.emulated_rig import EmulatedRig
from labflux.store.contract import JOURNAL_NAME
from labflux.store.journal import read_journal
from labflux.store.records import Event

#: the issue's bound on kill -9 → output confirmed off (wall s)
BOUND_S = 10.0
#: the hang guard of one try (wall s): the run must drive the shaker, the guardian act, within it
TRY_LIMIT_S = 120.0


def guardian_bench(args) -> int:
    if not 1 <= args.runs <= 50:
        raise UserError(f"--runs must be between 1 and 50 (got {args.runs})")
    if not (math.isfinite(args.time_scale) and 1 <= args.time_scale <= 100):
        raise UserError(f"--time-scale must be in [1, 100] (got {args.time_scale:g})")
    print(f"kill -9 of a hardware run over the emulators (time × {args.time_scale:g}) → output confirmed off")
    print(f"{'try':>4s} {'kill → off (wall s)':>20s} {'kill → confirmed (wall s)':>26s} {'guardian tries':>15s}")
    to_off, to_confirmed = [], []
    for n in range(1, args.runs + 1):
        off_s, confirmed_s, tries = _try(args.time_scale, seed=n)
        to_off.append(off_s)
        to_confirmed.append(confirmed_s)
        print(f"{n:>4d} {off_s:>20.2f} {confirmed_s:>26.2f} {tries:>15d}", flush=True)
    median = statistics.median(to_confirmed)
    verdict = "within" if median <= BOUND_S else "OVER"
    print(
        f"median of {args.runs}: {statistics.median(to_off):.2f} s to the output off, {median:.2f} s to its "
        f"confirmation in the journal ({verdict} the {BOUND_S:g} s bound)"
    )
    return 0 if median <= BOUND_S else 1


def _try(time_scale: float, seed: int) -> tuple[float, float, int]:
    """One run killed while driven: (kill → the emulated generator's output off, kill → the
    guardian's record of it confirmed, the guardian's tries), wall seconds."""
    tmp = Path(tempfile.mkdtemp(prefix="labflux-bench-guardian-"))
    env = {**os.environ, "LABFLUX_LOCK_DIR": str(tmp / "locks"), "COLUMNS": "200"}
    os.environ["LABFLUX_LOCK_DIR"] = env["LABFLUX_LOCK_DIR"]  # the emulators' side reads it too
    emu = EmulatedRig(time_scale=time_scale, seed=seed)
    off_at: list[float] = []
    coupling = emu.generator.on_change
    assert coupling is not None  # the emulated rig couples its generator to the world

    def on_change(state):
        coupling(state)
        if not state.output and not off_at:
            off_at.append(time.monotonic())

    proc = None
    try:
        rig = emu.write_rig(tmp / "rig.toml")
        out = tmp / "runs"
        argv = [sys.executable, "-m", "labflux.cli", "run", "quickstart", "--backend", "hardware", "--rig", str(rig)]
        argv += ["--acquisition-s", "30", "--repeats", "2", "--out", str(out), "--quiet"]
        proc = subprocess.Popen(
            argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default
        )
        deadline = time.monotonic() + TRY_LIMIT_S
        run_dir = _until(deadline, lambda: _driven(proc, out, emu), "the run to drive the shaker")
        emu.generator.on_change = on_change
        killed = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        record = _until(deadline, lambda: _guardian_record(run_dir), "the guardian's record")
        confirmed = time.monotonic()
        if record.get("shaker_state") != "off" or not off_at or emu.generator.state.output:
            raise UserError(f"try {seed}: the guardian did not confirm the output off: {record}")
        return off_at[0] - killed, confirmed - killed, int(record.get("tries") or 0)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        _stop_the_runs_guardian(tmp)  # a try that failed may leave it trying a generator about to go
        emu.close()
        shutil.rmtree(tmp, ignore_errors=True)


def _stop_the_runs_guardian(tmp: Path) -> None:
    """The killed run's guardian, if it still runs (a try that failed), asked to stop as a person
    would (``labflux stop``'s way: a stop request to its process)."""
    for manifest_path in (tmp / "runs").glob("*/manifest.json"):
        try:
            pid = json.loads(manifest_path.read_text()).get("guardian_pid")
        except (OSError, ValueError):
            continue
        if isinstance(pid, int) and holder_alive(pid, None):
            ask_to_stop(pid, "bench guardian: the try ended", answer_s=5.0, finish_s=5.0)


def _until(deadline: float, get, what: str):
    while time.monotonic() < deadline:
        value = get()
        if value:
            return value
        time.sleep(0.01)
    raise UserError(f"bench guardian: no {what} within {TRY_LIMIT_S:g} s")


def _driven(proc, out: Path, emu) -> Path | None:
    if proc.poll() is not None:
        raise UserError(f"bench guardian: the run ended before it drove the shaker: {proc.stderr.read()[-400:]}")
    for run_dir in out.glob("quickstart-*") if out.exists() else []:
        try:
            manifest = json.loads((run_dir / "manifest.json").read_text())
        except (OSError, ValueError):
            continue
        if manifest.get("guardian_pid") and manifest.get("status") == "running" and emu.generator.state.output:
            return run_dir
    return None


def _guardian_record(run_dir: Path) -> dict | None:
    try:
        events = read_journal(run_dir / JOURNAL_NAME)
    except (OSError, ValueError):
        return None
    return next((ev for ev in reversed(events) if ev.get("event") == Event.GUARDIAN_ACTED), None)
