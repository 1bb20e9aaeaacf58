"""The shaker's guardian: a small process, started with every hardware run and with ``labflux
instrument shaker set``, outside the process that drives the generator (a session and process
group of its own: a kill -9 of the run, or a Ctrl-C or a closed terminal, does not reach it).

It reads the holder's pulse (``labflux.safety.pulse``) every ``POLL_S``. When the holder lets go
with its output confirmed off, the guardian ends by itself. When instead

- the holder's process is gone (killed, crashed) without having said so,
- its pulse is older than ``stale_s`` wall seconds (the rig file's ``guardian_stale_s``, longer
  than the in-process watchdog's deadline, which acts first) and it is not waiting for a person,
- or it ended with the output not confirmed off (a ``generator-drop`` that outlasted the
  reconnect window: the generator may come back with its output on),

it ramps the output down and switches it off over its own connection (the emergency off of
``labflux instrument shaker off``: ``labflux.safety.emergency.generator_off``), and tries again
every ``RETRY_S`` until the generator answers ``OUTP?`` 0, or a person stops it (``labflux stop
RUN_DIR``, ``labflux instrument shaker off``: a stop request to its process id, as for a run).
A port another labflux process holds is left to that process (it is in charge now), except
the stalled holder's own, where the off goes past its lock.

What it did goes to run.log and to the journal (a ``guardian_acted`` record, ``GuardianActed``), and
always to its own log, ``guardian/<holder pid>.<token>.guardian.log`` beside its pulse. It never says
"off" unless the generator answered so.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from labflux.errors import UserError
from labflux.safety.pulse import Pulse, guardian_dir, guardian_log_path, read_pulse
from labflux.safety.stop_request import StopListener, ask_to_stop, process_alive
from labflux.store.contract import RUN_LOG_NAME
from labflux.store.records import GuardianActed

#: how often the guardian reads the pulse and looks for the holder (wall seconds)
POLL_S = 0.1
#: the wait between two emergency offs that were not confirmed (wall seconds)
RETRY_S = 1.0
#: the default of the rig file's ``guardian_stale_s``: a pulse older than this is a stalled holder
STALE_S = 180.0
#: how long the holder waits for its guardian to go once it said its output is off
FINISH_WAIT_S = 3.0


@dataclass
class GuardianHandle:
    """The holder's side of a guardian: its pulse (beat it) and its process."""

    pulse: Pulse
    process: subprocess.Popen | None

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None

    def beat(self, phase: str) -> None:
        self.pulse.beat(phase)

    def pause(self, phase: str) -> None:
        self.pulse.pause(phase)

    def end(self, output: str) -> None:
        """The holder let go of the generator, its output ``output`` ("off": confirmed). With
        "off" the guardian ends by itself (waited for a moment, so no zombie is left)."""
        self.pulse.end(output)
        if self.process is not None and output == "off":
            try:
                self.process.wait(timeout=FINISH_WAIT_S)
            except subprocess.TimeoutExpired:
                pass


#: the guardians this process started (``stop_guardians``)
_STARTED: list[GuardianHandle] = []


def stop_guardians(reason: str, wait_s: float = 5.0) -> None:
    """End the guardians this process started: each still running is given ``wait_s`` to finish
    by itself (it may be confirming an output off), then asked to stop as a person would, and
    killed if it does not. For a harness that runs labflux in its own process over emulators it
    then closes (a bench, a test): a guardian would otherwise go on trying a generator that is
    gone for good. A lab never calls it."""
    while _STARTED:
        process = _STARTED.pop().process
        if process is None or process.poll() is not None:
            continue
        try:
            process.wait(timeout=wait_s)
            continue
        except subprocess.TimeoutExpired:
            pass
        ask_to_stop(process.pid, reason, answer_s=wait_s, finish_s=wait_s)
        try:
            process.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def start_guardian(generator: dict, run_dir: Path | None = None, stale_s: float = STALE_S) -> GuardianHandle:
    """Start the guardian of this process's generator (``generator``: the rig file's
    ``[generator]`` as JSON) in a session of its own. A guardian that cannot be started is said
    on stderr and the handle has no process: the run goes on (the watchdog and ``labflux stop``
    remain)."""
    pulse = Pulse()
    folder = guardian_dir()
    argv = [
        sys.executable,
        "-m",
        "labflux.cli",
        "guardian",
        "--pid",
        str(pulse.pid),
        "--pulse",
        str(pulse.path),
        "--stale-s",
        repr(float(stale_s)),
        "--generator",
        json.dumps(generator),
    ]
    since = process_start_ticks(pulse.pid)
    if since is not None:
        argv += ["--since", str(since)]
    if run_dir is not None:
        argv += ["--run-dir", str(Path(run_dir).resolve())]
    here = str(Path(__file__).resolve().parents[2])  # the labflux this process runs, for the child too
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)}
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with open(guardian_log_path(pulse.path), "a", encoding="utf-8") as out:
            process = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own session and group: a kill or Ctrl-C of ours is not its
                close_fds=True,  # the port locks' descriptors stay ours: the kernel frees them when we go
                env=env,
            )
    except OSError as exc:
        print(f"labflux: warning: the shaker's guardian could not be started ({exc})", file=sys.stderr)
        return GuardianHandle(pulse, None)
    handle = GuardianHandle(pulse, process)
    _STARTED.append(handle)
    return handle


def process_start_ticks(pid: int) -> int | None:
    """The process's start time in clock ticks since boot (``/proc/PID/stat``; None: not known
    here): a process id used again by another process has another."""
    stat = _proc_stat(pid)
    return int(stat[19]) if stat is not None and len(stat) > 19 else None


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/PID/stat`` after the command's name (state first)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[-1].split()


def holder_alive(pid: int, since: int | None) -> bool:
    """The holder still runs: its process id alive, not a zombie, and started when it was."""
    if not process_alive(pid):
        return False
    stat = _proc_stat(pid)
    if stat is None:  # no /proc (not Linux): os.kill's word; with /proc: gone meanwhile
        return not Path("/proc/self/stat").exists()
    if stat[0] in ("Z", "X"):  # a zombie: killed, not yet reaped by its parent
        return False
    return since is None or process_start_ticks(pid) == since


class Guardian:
    """The watching loop (``watch() -> exit status``): 0 when the holder let go with the output
    off or the guardian confirmed it off, 3 when a person stopped it first or another process
    took the port (the state unknown)."""

    def __init__(
        self,
        section,
        pid: int,
        pulse_path: Path,
        stale_s: float = STALE_S,
        since: int | None = None,
        run_dir: Path | None = None,
        poll_s: float = POLL_S,
        retry_s: float = RETRY_S,
        off=None,
    ):
        #: the rig file's ``[generator]``, or a callable that makes it (the drivers and the rig file's
        #: model are imported only when the guardian acts: a guardian that watches costs little)
        self.section, self.pid, self.pulse_path = section, pid, Path(pulse_path)
        self.stale_s, self.since = float(stale_s), since
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.poll_s, self.retry_s = float(poll_s), float(retry_s)
        self._off = off
        self.stalled = False  #: the holder's pulse went stale while it was alive
        self.confirmed_off = False  #: the generator answered ``OUTP?`` 0 to the guardian
        self.rounds = 0  #: the pulse's reads so far
        self._stop = threading.Event()
        self.listener = StopListener(lambda request: self._stop.set(), None, run_dir=run_dir, poll_s=0.05)

    # -- watching -----------------------------------------------------------------------------
    def watch(self) -> int:
        self.listener.start()
        self.say(f"watching process {self.pid} (its pulse {self.pulse_path}; stale after {self.stale_s:g} s)")
        try:
            cause = self._wait_for_trouble()
            if cause is None:
                if self._stop.is_set():
                    return self._stopped_by_a_person(None)
                self._remove(self.pulse_path, guardian_log_path(self.pulse_path))  # nothing happened: nothing kept
                return 0
            return self._switch_off(cause)
        finally:
            self._remove(self.pulse_path)  # the holder is gone or let go: its pulse says nothing more
            # a stop asked meanwhile (labflux stop, shaker off) gets the guardian's own last word
            if self.confirmed_off:
                self.listener.close("off", f"the guardian of process {self.pid} switched the output off (confirmed)")
            else:
                self.listener.close(
                    "unknown", f"the guardian of process {self.pid} stopped; it had not switched the output off"
                )

    @staticmethod
    def _remove(*paths: Path) -> None:
        for path in paths:
            try:
                path.unlink()
            except OSError:
                pass

    def _wait_for_trouble(self) -> str | None:
        """None once the holder let go with the output off (or a person stopped the guardian),
        else why the guardian must act."""
        last_beat_s = time.time()
        while not self._stop.wait(self.poll_s):
            self.rounds += 1
            pulse = read_pulse(self.pulse_path) or {}
            if pulse.get("ended"):
                return self._after_the_end(pulse)
            if not holder_alive(self.pid, self.since):
                pulse = read_pulse(self.pulse_path) or {}  # it may have said its end just before it went
                if pulse.get("ended"):
                    return self._after_the_end(pulse)
                return f"the process {self.pid} that drove the generator is gone without having switched it off"
            beat_s = pulse.get("beat_s")
            if isinstance(beat_s, (int, float)):
                last_beat_s = beat_s
            if not pulse.get("paused"):  # a pulse gone or unreadable counts from the last beat seen
                silent_s = time.time() - last_beat_s
                if silent_s > self.stale_s:
                    self.stalled = True
                    return (
                        f"process {self.pid} has not beaten for {silent_s:.0f} s (more than "
                        f"{self.stale_s:g} s; last at {pulse.get('phase')!r})"
                    )
        return None

    def _after_the_end(self, pulse: dict) -> str | None:
        if pulse.get("output") == "off":
            self.say(f"process {self.pid} let go of the generator with its output confirmed off: nothing to do")
            return None
        return f"process {self.pid} let go of the generator with its output {pulse.get('output') or 'unknown'}"

    # -- acting -------------------------------------------------------------------------------
    def _switch_off(self, cause: str) -> int:
        self.say(f"{cause}: switching the output off over the guardian's own connection", run_log=True)
        if self._off is None:
            from labflux.safety.emergency import generator_off  # the drivers: only once it acts

            self._off = generator_off
        if callable(self.section):
            try:
                self.section = self.section()
            except UserError as exc:  # written by the run from its checked rig file: not expected
                detail = (
                    f"its [generator] is not one ({exc}): the output state is UNKNOWN; switch the amplifier off by hand"
                )
                self.say(detail, run_log=True)
                self._journal(cause, "unknown", 0, detail)
                return 2
        tries = 0
        while True:
            if self._stop.is_set():
                return self._stopped_by_a_person(cause, tries)
            report = self._off(self.section, reason=f"labflux guardian (process {os.getpid()})", leave_holder=True)
            tries += 1
            if report.held_by is not None:
                if report.held_by == self.pid and holder_alive(self.pid, self.since):
                    if self.stalled:  # the holder hangs with the port: the off goes past its lock
                        report = self._off(self.section, reason="labflux guardian", ask_holder=False)
                    # else it is letting go of the port (closing its links): tried again below
                else:
                    detail = f"{report.lines[-1]}: it is in charge of the generator now; the guardian leaves it"
                    self.say(detail, run_log=True)
                    self._journal(cause, "unknown", tries, detail)
                    return 3
            if report.state == "off":
                detail = report.lines[-1]
                self.say(
                    f"output off, confirmed by the generator (OUTP? 0) after {tries} tries: {detail}", run_log=True
                )
                self._journal(cause, "off", tries, detail)
                self.confirmed_off = True
                return 0
            if tries == 1 or tries % 30 == 0:
                self.say(
                    f"try {tries}: the output is not confirmed off ({'; '.join(report.lines) or 'no answer'}); "
                    f"trying again every {self.retry_s:g} s until the generator answers or a person stops the guardian",
                    run_log=True,
                )
            self._stop.wait(self.retry_s)

    def _stopped_by_a_person(self, cause: str | None, tries: int = 0) -> int:
        request = self.listener.request or {}
        who = f"stopped by process {request.get('from_pid')} ({request.get('reason') or 'a stop request'})"
        if cause is not None:
            detail = f"{who} before the generator confirmed its output off: the output state is UNKNOWN"
            self.say(detail, run_log=True)
            self._journal(cause, "unknown", tries, detail)
        else:
            self.say(who)
        return 3

    # -- telling ------------------------------------------------------------------------------
    def say(self, message: str, run_log: bool = False) -> None:
        """A line in the guardian's own log, and in run.log when ``run_log``."""
        utc = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")
        print(f"{utc}  guardian of process {self.pid}: {message}", flush=True)
        if run_log and self.run_dir is not None:
            level = "WARNING" if "confirmed by the generator" in message else "ERROR"
            try:  # run.log's own format (``running.runlog``); the guardian has no rig clock
                with open(self.run_dir / RUN_LOG_NAME, "a", encoding="utf-8") as f:
                    f.write(f"{utc}  rig {float('nan'):10.2f} s  {level:<7} labflux.guardian: {message}\n")
            except OSError as exc:
                print(f"{utc}  could not write {self.run_dir / RUN_LOG_NAME}: {exc}", flush=True)

    def _journal(self, cause: str, state: str, tries: int, detail: str) -> None:
        """The guardian's record in the run's journal (through the store's writer), unless the
        journal's last line was torn by the kill: a record after it would hide the tear from the
        resume that sets it aside, so the record is then in run.log only."""
        if self.run_dir is None:
            return
        from labflux.store import RunStore

        store = RunStore(self.run_dir)
        try:
            if _torn(store.journal_path):
                self.say(
                    "the journal's last line is torn (the run was killed as it wrote): the guardian's record "
                    "is in run.log only, so that a resume finds the torn line last",
                    run_log=True,
                )
                return
            record = GuardianActed(cause, state, tries, detail, os.getpid())
            store.journal(record.EVENT, sync=True, **record.fields())
        except Exception as exc:  # noqa: BLE001 - said in its log and in run.log; the output state was said
            self.say(f"could not write the journal ({exc})", run_log=True)
        finally:
            store.close()


def _torn(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() == 0:
                return False
            f.seek(-1, os.SEEK_END)
            return f.read(1) != b"\n"
    except OSError:
        return False
