"""One run from start to end, the same for ``labflux run`` and for ``labflux.run`` in Python:
a prepared run (``labflux.running.prepare``), the rig, the run folder, the run.

Whatever stops a run early, the message says how the rig was left (only what was confirmed)
and how to resume it; the exception is raised on to the caller (the CLI turns it into an exit
status, Python gets it as it is: ``KeyboardInterrupt``, ``RigFault``, ``UserError``).
"""

from __future__ import annotations

import os
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path

from labflux.errors import LabfluxError, RigFault
from labflux.running.manifest import new_manifest
from labflux.running.prepare import PreparedRun, protocol_digest
from labflux.running.progress import NullProgress
from labflux.running.runlog import Notifier, RunLog, log
from labflux.running.runner import Runner
from labflux.running.world_check import SetupNotConfirmed
from labflux.safety.stop_request import StopListener, StopRequested
from labflux.safety.watchdog import Watchdog, stop_stalled_run
from labflux.store import RunStore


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
) -> FinishedRun:
    """Compute what the plan makes known ahead (the backend's ``before_run``), build the rig,
    create (or reopen) the run folder and run the plan to its end.

    ``progress``: a ``labflux.running.progress`` display (None: nothing shown). ``announce``
    is called with the run folder once it exists; ``note_line`` with lines of progress before
    the run starts. The run logs to ``run.log`` in its folder at ``log_level``; ``notify`` is a
    command told when the run ends or waits for the operator (``runlog.Notifier``). On an
    interruption or a fault the message is printed to stderr and the exception raised on.
    """
    progress = progress or NullProgress()
    backend, plan = prepared.backend, prepared.plan
    backend.before_run(plan, status=note_line)
    rig = backend.build_rig(status=progress.status)
    store = _open_store(prepared, rig, out)
    if announce is not None:
        announce(store.run_dir)
    runlog = RunLog(store, rig.clock, log_level)
    try:
        _own_envelope(backend.spec.envelope, store)
    except BaseException:
        rig.close()
        runlog.close()
        store.close()
        raise
    notifier = Notifier(notify)
    notifier.run_dir = store.run_dir
    watchdog = _watchdog(prepared, rig, store, notifier)
    guardian = _guardian(rig, store, watchdog)
    runner = Runner(plan, rig, store, progress, notify=notifier, watchdog=watchdog, guardian=guardian)
    # the emergency stop from another process (labflux stop, instrument shaker off): who runs this
    # is in the manifest, the request is answered with the state the shutdown confirmed
    stop_listener = StopListener(runner.request_stop, rig.emergency_off, run_dir=store.run_dir).start()
    output = "unknown"  # as the run leaves the generator: "off" only when its end confirmed it
    try:
        guarded = {"guardian_pid": guardian.pid} if guardian is not None and guardian.pid else {}
        store.update_manifest(pid=os.getpid(), host=socket.gethostname(), **guarded)
        rows = runner.run(resume=prepared.resume_dir is not None)
        output = "off"
        stop_listener.close("off", "the run had completed: shaker ramped down and off")
        notifier("complete")
    except BaseException as exc:
        output = runner.shutdown_state or "unknown"
        stop_listener.close(output, f"run stopped: {runner.shutdown_summary}")
        _say_how_it_stopped(exc, prepared, store, runner.shutdown_summary)
        notifier("interrupted" if isinstance(exc, KeyboardInterrupt) else "failed")
        raise
    finally:
        stop_listener.close()
        if guardian is not None:  # off: it ends; else it switches the output off itself
            guardian.end(output)
        backend.record_run(rig, store)
        store.close()  # recording may have journaled a checksum
        runlog.close()
    return FinishedRun(store.run_dir, rows, list(runner.warnings))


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


def _say_how_it_stopped(exc: BaseException, prepared: PreparedRun, store: RunStore, summary: str) -> None:
    """How the rig was left (only what was confirmed) and how to resume, on stderr and in run.log."""
    if isinstance(exc, KeyboardInterrupt):
        how = "stopped on request" if isinstance(exc, StopRequested) else "interrupted"
        message = f"Run {how}: {summary}. Resume with:\n  {_resume_command(prepared, store)}"
        log.warning(message.replace("\n  ", " "))
        print(message, file=sys.stderr)
        return
    log.error("Run stopped by %s: %s: %s", type(exc).__name__, exc, summary)
    if isinstance(exc, RigFault) and summary:  # a fault (an instrument, storage, a gate): resumable
        print(
            f"Run stopped: {summary} ({store.run_dir}). Resume with:\n  {_resume_command(prepared, store)}",
            file=sys.stderr,
        )
    elif isinstance(exc, LabfluxError) and summary and not isinstance(exc, SetupNotConfirmed):
        print(f"Run stopped: {summary} ({store.run_dir}).", file=sys.stderr)


def _resume_command(prepared: PreparedRun, store) -> str:
    return " ".join(
        ["labflux run", prepared.protocol_source, *prepared.backend.command_options(), "--resume", str(store.run_dir)]
    )
