"""The run's pulse: its heartbeat as a file another process reads (the shaker's guardian,
``labflux.safety.guardian``).

The run (or ``instrument shaker set``) writes ``guardian/<pid>.<token>.pulse.json`` in the port locks'
folder (the token: one a pulse, so two runs one after the other in a process have two) (``LABFLUX_LOCK_DIR``, as ``drivers/locks.py``) at its beats, at most every
``PULSE_EVERY_S`` wall seconds, and whole (written aside, then renamed)::

    {"pid": 1234, "beat_s": 1767000000.5, "phase": "streaming point 0 repeat 1",
     "paused": false, "ended": false, "output": null}

``beat_s`` is the wall clock (``time.time``) of the last beat: both processes are on one host.
``paused``: a wait with no deadline (a person at the rig), never stale. ``ended``: the holder
let go of the generator; ``output`` is then the state it confirmed ("off" only when the
generator answered so, else "unknown").
"""

from __future__ import annotations

import json
import os
import time
import uuid
from pathlib import Path

#: the least wall time between two writes of the pulse (a beat comes every chunk of readings)
PULSE_EVERY_S = 0.5
PULSE_SUFFIX = ".pulse.json"


def guardian_dir() -> Path:
    """Where pulses and the guardians' own logs are: ``guardian/`` in the port locks' folder."""
    base = os.environ.get("LABFLUX_LOCK_DIR") or f"/tmp/labflux-locks-{os.getuid()}"
    return Path(base) / "guardian"


def pulse_path(pid: int) -> Path:
    """A new pulse's file for process ``pid``."""
    return guardian_dir() / f"{pid}.{uuid.uuid4().hex[:8]}{PULSE_SUFFIX}"


def guardian_log_path(pulse: Path) -> Path:
    """The log of the guardian that reads ``pulse`` (kept once it acted, removed when it had
    nothing to do): beside it, ``<pid>.<token>.guardian.log``."""
    pulse = Path(pulse)
    stem = pulse.name[: -len(PULSE_SUFFIX)] if pulse.name.endswith(PULSE_SUFFIX) else pulse.name
    return pulse.with_name(f"{stem}.guardian.log")


class Pulse:
    """The holder's side: ``beat(phase)``, ``pause(phase)``, ``end(output)``."""

    def __init__(self, path: Path | None = None, every_s: float = PULSE_EVERY_S, clock=time.time):
        self.pid = os.getpid()
        self.path = Path(path) if path is not None else pulse_path(self.pid)
        self.every_s = float(every_s)
        self.clock = clock
        self._written_s = -float("inf")
        self._paused = False
        self.ended = False
        self._write("starting", force=True)

    def beat(self, phase: str) -> None:
        if self.ended:
            return
        forced = self._paused  # the end of a pause is said at once
        self._paused = False
        self._write(phase, force=forced)

    def pause(self, phase: str) -> None:
        if self.ended:
            return
        self._paused = True
        self._write(phase, force=True)

    def end(self, output: str, phase: str = "ended") -> None:
        """The holder let go of the generator with its output ``output`` ("off": confirmed)."""
        self.ended = True
        self._write(phase, force=True, output=output if output in ("off", "unknown") else "unknown")

    def _write(self, phase: str, force: bool = False, output: str | None = None) -> None:
        now = self.clock()
        if not force and now - self._written_s < self.every_s:
            return
        self._written_s = now
        data = {
            "pid": self.pid,
            "beat_s": now,
            "phase": phase,
            "paused": self._paused,
            "ended": self.ended,
            "output": output,
        }
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_name(f".{self.path.name}.tmp")
            tmp.write_text(json.dumps(data), encoding="utf-8")
            os.replace(tmp, self.path)
        except OSError:  # a full /tmp must not stop the run: the guardian then sees the pulse stale
            pass


def read_pulse(path: Path) -> dict | None:
    """The pulse as last written (None: none, or not readable)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None
