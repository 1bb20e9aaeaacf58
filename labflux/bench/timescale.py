"""``labflux bench timescale``: the largest ``labflux emulate --time-scale`` this machine keeps.

At × X an emulator thread held up h wall seconds answers h·X seconds late on the rig's clock;
the emulators say on their console and in ``CLOCK?`` when a hold-up passes their tolerance
(``drivers.emulators.rigclock``). For each scale this bench does what a user does: it starts
``labflux emulate --time-scale X`` in a process of its own, builds the hardware rig from the rig
file it writes (``build_hardware_rig``: the drivers and the served rig clock), streams the
balance for ``--seconds`` of wall time, and polls ``CLOCK?`` on the rig clock's link. A scale
holds when every ``CLOCK?`` after the first ``SETTLE_S`` says ``HOLDING``. The balance lines
received are counted against those the rig time since the stream's start should carry (a scale
can hold on the clock's tolerance and still lose lines, or the other way round: both are printed).
``--busy N`` runs N CPU-bound processes beside the whole bench, as a shared machine does.

Every child (the emulators, the busy processes) runs with SIGINT at its default and is stopped
and reaped on any way out, Ctrl-C included.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from labflux.backends.hardware import build_hardware_rig
from labflux.bench.children import busy_processes, check_busy, sigint_default
from labflux.errors import LinkLost, RigFault, UserError

#: wall seconds after the stream starts before ``CLOCK?`` must say HOLDING (the client's own
#: start: opening and identifying the instruments)
SETTLE_S = 2.0
#: how often the bench asks ``CLOCK?`` (wall seconds; the emulators' window is 5 s, so no
#: hold-up is missed)
POLL_S = 0.25
#: wall seconds ``labflux emulate`` has to start serving
START_TIMEOUT_S = 60.0
#: the emulators count a hold-up from a tenth of their 0.5 rig s tolerance
#: (``drivers/emulators/rigclock.py``, which a bench does not import): none counted is less
COUNTED_FROM_RIG_S = 0.05
#: lines the count may come short with nothing lost (the driver's dating: ``_stream``)
SLACK_LINES = 3
#: the largest scale ``labflux emulate`` takes
MAX_SCALE = 1000.0


@dataclass
class ScaleResult:
    scale: float
    polls: int = 0  #: CLOCK? answers after SETTLE_S
    behind: int = 0  #: of them BEHIND
    poll_errors: int = 0  #: CLOCK? unanswered or garbled after SETTLE_S
    worst_late_rig_s: float = 0.0  #: the longest hold-up those answers named
    lines: int = 0  #: balance lines received
    expected: int = 0  #: lines the rig time from the first stream's start should carry
    breaks: list[str] = field(default_factory=list)  #: streams that failed (a hole, silence)
    warnings: int = 0  #: "WARNING: cannot keep time" lines on the emulators' console

    @property
    def holds(self) -> bool:
        return self.polls > 0 and self.behind == 0 and self.poll_errors == 0

    @property
    def worst_late_ms(self) -> float:
        return self.worst_late_rig_s / self.scale * 1e3


def parse_scales(text: str) -> list[float]:
    try:
        scales = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise UserError(f"--scales must be comma-separated numbers (got {text!r})") from None
    bad = [s for s in scales if not (math.isfinite(s) and 0 < s <= MAX_SCALE)]
    if not scales or bad:
        raise UserError(f"--scales: each time scale must be in (0, {MAX_SCALE:g}] (got {text!r})")
    return scales


def timescale_bench(args) -> int:
    scales = parse_scales(args.scales)
    if not (math.isfinite(args.seconds) and SETTLE_S + 1.0 <= args.seconds <= 600.0):
        raise UserError(f"--seconds must be in [{SETTLE_S + 1:g}, 600] (got {args.seconds:g})")
    check_busy(args.busy)
    load0 = os.getloadavg()
    print(
        f"labflux emulate at time × {', '.join(f'{s:g}' for s in scales)}, {args.seconds:g} s of wall time each, "
        f"a client streaming the balance; {args.busy} CPU-bound process(es) beside it; {os.cpu_count()} cores; "
        f"load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} at start",
        flush=True,
    )
    print(
        f"{'scale':>7} {'holds':>5} {'longest hold-up':>22} {'balance lines':>17} {'breaks':>6} {'warned':>6}",
        flush=True,
    )
    results = []
    with busy_processes(args.busy), tempfile.TemporaryDirectory(prefix="labflux-timescale-") as d:
        if args.busy:
            time.sleep(1.0)  # the busy processes running first
        for scale in scales:
            r = one_scale(scale, args.seconds, Path(d))
            results.append(r)
            print(_row(r), flush=True)
            if r.breaks:
                more = f" (and {len(r.breaks) - 1} more)" if len(r.breaks) > 1 else ""
                print(
                    f"        the stream broke {len(r.breaks)} time(s), restarted each time; the first: {r.breaks[0]}{more}"
                )
    load1 = os.getloadavg()
    held = [r.scale for r in results if r.holds]
    print(f"load average {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} at end")
    print(
        f"largest time scale that held: {'× ' + format(max(held), 'g') if held else 'none'}"
        + (
            ""
            if not held or all(r.holds for r in results if r.scale <= max(held))
            else " (a smaller one did not: the load changed during the bench)"
        )
    )
    lossy = [r for r in results if r.holds and (r.expected - r.lines > SLACK_LINES or r.breaks)]
    for r in lossy:
        print(
            f"note: × {r.scale:g} held on CLOCK? and the stream still lost "
            f"{r.expected - r.lines} of {r.expected} lines" + (f", {len(r.breaks)} break(s)" if r.breaks else "")
        )
    return 0


def _row(r: ScaleResult) -> str:
    if r.worst_late_rig_s > 0:
        late = f"{r.worst_late_rig_s:.2f} rig s {r.worst_late_ms:4.0f} ms"
    else:
        late = f"< {COUNTED_FROM_RIG_S:.2f} rig s"
    return (
        f"{'× ' + format(r.scale, 'g'):>7} {'yes' if r.holds else 'no':>5} {late:>22} "
        f"{f'{r.lines} / {r.expected}':>17} {len(r.breaks):>6} {r.warnings:>6}"
    )


def one_scale(scale: float, seconds: float, folder: Path) -> ScaleResult:
    """``labflux emulate --time-scale scale`` in its own process, the balance streamed through the
    hardware drivers and ``CLOCK?`` polled for ``seconds`` of wall time."""
    result = ScaleResult(scale)
    rig_file = folder / f"rig_x{scale:g}.toml"
    proc = subprocess.Popen(
        [sys.executable, "-m", "labflux.cli", "emulate", "--rig-out", str(rig_file), "--time-scale", f"{scale:g}"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=sigint_default,
    )
    console = _Console(proc)
    try:
        if not console.serving.wait(START_TIMEOUT_S):
            tail = " | ".join(console.lines[-5:]) or "nothing"
            raise UserError(
                f"labflux emulate --time-scale {scale:g} did not start serving in "
                f"{START_TIMEOUT_S:g} s (it said: {tail})"
            )
        rig = build_hardware_rig(rig_file)
        try:
            poller = _ClockPoller(rig.clock.transport, result)  # type: ignore[attr-defined]  # a ServedClock's link
            try:
                _stream(rig, seconds, scale, result)
            finally:
                poller.close()
        finally:
            rig.close()
        result.warnings = console.warnings
    finally:
        _stop(proc)
        console.join()
    return result


def _stream(rig, seconds: float, scale: float, result: ScaleResult) -> None:
    """The balance streamed until ``seconds`` of wall time have passed, a broken stream started
    again; the lines received counted against those the rig time from the first stream's start
    to the last line should carry at the balance's rate, so that the lines a break cost (its hole,
    the restart) count as missing.

    The end is the driver's date (``drivers.cadence``: each line its slot on the balance's
    line grid) of the last line but one, plus the last: the last line has
    no later arrival to date it and carries its own reader's delay (at × 50, 5-11 ms of wall
    time were 2-6 line periods on a busy machine), which would count lines as lost that were
    not. With no break the count may still be a line or two off either way (the rig clock is
    read just before the stream starts; the grid's place moves with the least delay seen)."""
    balance = rig.balance
    t_end = time.monotonic() + seconds
    t0_rig_s = rig.clock.now()
    tail: list[float] = []  # the dates of the last two lines
    while (left_s := t_end - time.monotonic()) > 0.2:
        try:
            for block in balance.stream(left_s * scale, chunk_s=1.0):
                tail = (tail + list(block.t_s[-2:]))[-2:]
                result.lines += len(block)
        except LinkLost as exc:
            result.breaks.append(str(exc))
    if len(tail) == 2:
        # the first line goes at the stream's start (t0), the last but one n − 2 periods later
        result.expected = int(round((tail[0] - t0_rig_s) * balance.rate_hz)) + 2
    else:
        result.expected = result.lines


class _ClockPoller:
    """``CLOCK?`` every ``POLL_S`` on the rig clock's link (the hardware rig's own: the port is
    one process's, and its lock keeps one question outstanding beside the clock's resyncs); the
    answers after ``SETTLE_S`` go into the result."""

    def __init__(self, link, result: ScaleResult):
        self.result = result
        self.link = link
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="timescale-clock-poll", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        r = self.result
        while not self._stop.wait(POLL_S):
            counts = time.monotonic() - self.t0 >= SETTLE_S
            try:
                _, _, state, late = self.link.query("CLOCK?").split()
                late_rig_s = float(late)
            except (RigFault, ValueError):
                r.poll_errors += counts
                continue
            if counts:
                r.polls += 1
                r.behind += state != "HOLDING"
                r.worst_late_rig_s = max(r.worst_late_rig_s, late_rig_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


class _Console:
    """The emulators' console, read line by line by a thread: when they serve, and how often they
    warned that they cannot keep their time scale."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self.warnings = 0
        self.serving = threading.Event()
        self._thread = threading.Thread(target=self._read, args=(proc.stdout,), name="timescale-console", daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            line = line.rstrip("\n")
            self.lines.append(line)
            if line.startswith("Serving until Ctrl-C"):
                self.serving.set()
            elif line.startswith("WARNING: cannot keep time"):
                self.warnings += 1

    def join(self) -> None:
        self._thread.join(timeout=5.0)


def _stop(proc: subprocess.Popen) -> None:
    """The emulators stopped as Ctrl-C stops them (SIGINT), killed if they do not stop."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)  # labflux emulate closes its instruments and exits
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
