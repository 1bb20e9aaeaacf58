"""One run from start to end, the same for ``labflux run`` and for ``labflux.run`` in Python:
a prepared run (``labflux.running.prepare``), the rig, the run folder, the run.

Whatever stops a run early, the message says how the rig was left (only what was confirmed)
and how to resume it; the exception is raised on to the caller (the CLI turns it into an exit
status, Python gets it as it is: ``KeyboardInterrupt``, ``RigFault``, ``UserError``).
"""

from __future__ import annotations

import os
import shlex
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path

from labflux.errors import LabfluxError, RigFault
from labflux.provenance import collect as collect_provenance
from labflux.running.manifest import new_manifest
from labflux.running.notify import Notifications
from labflux.running.prepare import PreparedRun, protocol_digest
from labflux.running.progress import NullProgress
from labflux.running.runlog import RunLog, log
from labflux.running.runner import Runner
from labflux.running.world_check import SetupNotConfirmed
from labflux.safety.stop_request import StopListener, StopRequested
from labflux.safety.watchdog import Watchdog, stop_stalled_run
from labflux.store import RunStore, utc_now
from labflux.store.run_lock import RunLock
from labflux.store.standing import RESUME_COMMAND_KEY


def _own_envelope(envelope, store) -> None:
    """A rig file's envelope wider than the built-in one is said at the start of every run
    (stderr and run.log) and kept in the manifest, with the envelope the run was planned in."""
    wider = envelope.wider_than_built_in()
    store.update_manifest(envelope=envelope.model_dump(), envelope_wider_than_built_in=wider)
    if wider:
        text = f"the rig file's envelope is wider than the built-in one: {', '.join(wider)}"
        log.warning(text)
        print(f"labflux: warning: {text}", file=sys.stderr)


@dataclass
class FinishedRun:
    run_dir: Path
    rows: list[dict]
    #: the quality gates' warnings (flagged repeats and points; the last line counts them)
    warnings: list[str] = field(default_factory=list)


def execute_run(
    prepared: PreparedRun,
    *,
    out: str | Path = "runs",
    progress=None,
    announce=None,
    note_line=None,
    log_level: str = "info",
    notify: str | None = None,
    say=None,
) -> FinishedRun:
    """Compute what the plan makes known ahead (the backend's ``before_run``), build the rig,
    create (or reopen) the run folder and run the plan to its end.

    ``progress``: a ``labflux.running.progress`` display (None: nothing shown). ``announce``
    is called with the run folder once it exists; ``note_line`` with lines of progress before
    the run starts. The run logs to ``run.log`` in its folder at ``log_level``; ``notify`` is a
    command told when the run ends or waits for the operator, beside the rig file's ``[notify]``
    channels (``labflux.running.notify``). On an interruption or a fault the message (how the rig
    was left, the resume command) is given to ``say`` (None: printed to stderr; ``labflux run
    --live`` first leaves its full-screen view, which would take the message away with it) and the
    exception raised on.
    """
    progress = progress or NullProgress()
    backend, plan = prepared.backend, prepared.plan
    notifier = Notifications(notify, backend.spec.notify)  # a channel apprise cannot reach: refused before anything
    backend.before_run(plan, status=note_line)
    rig = backend.build_rig(status=progress.status)
    store = _open_store(prepared, rig, out)
    try:  # held while this process runs the folder: readers tell a live run from a dead one
        lock = RunLock(store.run_dir).acquire()
    except BaseException:
        rig.close()
        raise
    if announce is not None:
        announce(store.run_dir)
    runlog = RunLog(store, rig.clock, log_level)
    try:
        if prepared.resume_dir is not None:  # once the folder is this process's, and its log open
            _record_resume(store, rig)
        _own_envelope(backend.spec.envelope, store)
    except BaseException:
        rig.close()
        runlog.close()
        store.close()
        notifier.close()
        lock.release()
        raise
    notifier.attach(store.run_dir, store.journal, rig.clock.now)
    notifier.watch_logs()
    watchdog = _watchdog(prepared, rig, store, notifier)
    guardian = _guardian(rig, store, watchdog)
    runner = Runner(plan, rig, store, progress, notify=notifier, watchdog=watchdog, guardian=guardian)
    # the emergency stop from another process (labflux stop, instrument shaker off): who runs this
    # is in the manifest, the request is answered with the state the shutdown confirmed
    stop_listener = StopListener(runner.request_stop, rig.emergency_off, run_dir=store.run_dir).start()
    output = "unknown"  # as the run leaves the generator: "off" only when its end confirmed it
    try:
        guarded = {"guardian_pid": guardian.pid} if guardian is not None and guardian.pid else {}
        store.update_manifest(
            pid=os.getpid(),
            host=socket.gethostname(),
            **{RESUME_COMMAND_KEY: _resume_command(prepared, store)},
            **guarded,
        )
        rows = runner.run(resume=prepared.resume_dir is not None)
        output = "off"
        stop_listener.close("off", "the run had completed: shaker ramped down and off")
        flagged = f"; {runner.warnings[-1]}" if runner.warnings else "; no repeat flagged"
        notifier("complete", f"{len(rows)} points in {store.run_dir}{flagged}")
    except BaseException as exc:
        output = runner.shutdown_state or "unknown"
        stop_listener.close(*_stop_answer(runner))
        _say_how_it_stopped(exc, prepared, store, runner.shutdown_summary, say or _to_stderr)
        notifier(
            "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed",
            f"{runner.shutdown_summary or exc}. Resume with: {_resume_command(prepared, store)}",
        )
        raise
    finally:
        stop_listener.close()
        if guardian is not None:  # off: it ends; else it switches the output off itself
            guardian.end(output)
        backend.record_run(rig, store)
        store.close()  # recording may have journaled a checksum
        notifier.close()  # the notices sent (or their failures in run.log) before the log closes
        runlog.close()
        lock.release()
    return FinishedRun(store.run_dir, rows, list(runner.warnings))


def _stop_answer(runner: Runner) -> tuple[str, str]:
    """The final answer to a stop request once the run stopped early: "off" with how, or
    "unknown" saying the shutdown could not confirm it. Not in the words of the run's own
    terminal ("UNKNOWN: switch the amplifier off by hand"): the asker goes on to ask the
    generator itself, and its answer is the final word it prints."""
    if runner.shutdown_state == "off":
        return "off", f"run stopped: {runner.shutdown_summary}"
    why = f" ({runner.shutdown_error})" if runner.shutdown_error else ""
    if runner.shutdown_state is None:
        return "unknown", "run stopped before its shutdown could switch the output off"
    return "unknown", f"run stopped, files closed; its shutdown could not confirm the output off{why}"


def _open_store(prepared: PreparedRun, rig, out: str | Path) -> RunStore:
    """The run folder: reopened to resume, or created with the run's manifest."""
    if prepared.resume_dir is not None:
        return RunStore.open_existing(prepared.resume_dir)
    manifest = new_manifest(
        prepared.plan,
        prepared.protocol_source,
        protocol_digest(prepared.protocol),
        rig,
        prepared.backend.flux_model_name,
    )
    try:
        return RunStore.create(Path(out), prepared.protocol.name, manifest)
    except BaseException:
        rig.close()
        raise


def _record_resume(store: RunStore, rig) -> None:
    """A resume's own code and calibrations, beside the first attempt's (``provenance`` and
    ``calibrations`` stay as the run started): appended to ``resumes``; the files the resume
    writes name its code (``RunStore.file_identity``)."""
    manifest = store.read_manifest()
    calibrations = rig.calibrations or {"certificates": [], "checks": []}
    entry = {"utc": utc_now(), "provenance": collect_provenance(), "calibrations": calibrations}
    store.update_manifest(resumes=[*(manifest.get("resumes") or []), entry])


def _watchdog(prepared: PreparedRun, rig, store: RunStore, notifier) -> Watchdog | None:
    """The rig's watchdog (None: a rig without one), its deadline longer than the longest
    legitimate silence, the settle."""
    if rig.watchdog_s is None:
        return None
    deadline = max(rig.watchdog_s, 1.5 * prepared.protocol.settle.timeout_s)
    return Watchdog(
        deadline, lambda phase, stalled_s: stop_stalled_run(rig, store.run_dir, phase, stalled_s, notify=notifier)
    )


#: the guardian's pulse is stale this long after the watchdog's deadline at the least (wall s)
GUARDIAN_AFTER_WATCHDOG_S = 30.0


def _guardian(rig, store: RunStore, watchdog: Watchdog | None):
    """The shaker's guardian of a rig that has one (hardware), started with the run: a process
    of its own that switches the output off if this one dies with it on. Its heartbeat is stale
    after the rig file's ``guardian_stale_s``, and never before the watchdog acted."""
    if rig.start_guardian is None:
        return None
    at_least_s = watchdog.deadline_s + GUARDIAN_AFTER_WATCHDOG_S if watchdog is not None else 0.0
    return rig.start_guardian(store.run_dir, at_least_s)


def _to_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _say_how_it_stopped(exc: BaseException, prepared: PreparedRun, store: RunStore, summary: str, say) -> None:
    """How the rig was left (only what was confirmed) and how to resume, to ``say`` and in run.log."""
    if isinstance(exc, KeyboardInterrupt):
        how = "stopped on request" if isinstance(exc, StopRequested) else "interrupted"
        message = f"Run {how}: {summary}. Resume with:\n  {_resume_command(prepared, store)}"
        log.warning(message.replace("\n  ", " "))
        say(message)
        return
    log.error("Run stopped by %s: %s: %s", type(exc).__name__, exc, summary)
    if isinstance(exc, RigFault) and summary:  # a fault (an instrument, storage, a gate): resumable
        say(f"Run stopped: {summary} ({store.run_dir}). Resume with:\n  {_resume_command(prepared, store)}")
    elif isinstance(exc, LabfluxError) and summary and not isinstance(exc, SetupNotConfirmed):
        say(f"Run stopped: {summary} ({store.run_dir}).")


def _resume_command(prepared: PreparedRun, store) -> str:
    """The command that resumes the run, quoted for a shell (a folder with a space is one word)."""
    words = [prepared.protocol_source, *prepared.backend.command_options(), "--resume", str(store.run_dir)]
    return " ".join(["labflux run", *(shlex.quote(str(w)) for w in words)])
