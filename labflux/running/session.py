"""One run from start to end, the same for ``labflux run`` and for ``labflux.run`` in Python:
a protocol and its overrides, a backend, the plan, the rig, the run folder, the run.

Whatever stops a run early, the message says how the rig was left (only what was confirmed)
and how to resume it; the exception is raised on to the caller (the CLI turns it into an exit
status, Python gets it as it is: ``KeyboardInterrupt``, ``RigFault``, ``UserError``).
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path

from labflux.backends import open_backend
from labflux.errors import LabfluxError, RigFault, UserError
from labflux.protocol.plan import make_plan
from labflux.protocol.spec import ProtocolSpec, load_protocol
from labflux.running.progress import NullProgress
from labflux.running.runlog import Notifier, RunLog, log
from labflux.running.stop import StopListener, StopRequested
from labflux.running.watchdog import Watchdog, stop_stalled_run
from labflux.running.world_check import SetupNotConfirmed


def protocol_digest(protocol) -> str:
    """What makes two protocols the same run: everything but an empty ``[metadata]`` (runs
    started before the table existed resume as they were)."""
    data = protocol.model_dump(mode="json")
    if not data.get("metadata"):
        data.pop("metadata", None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


@dataclass
class PreparedRun:
    """A protocol checked against a backend's rig and planned; nothing opened yet."""

    protocol: object  #: ``ProtocolSpec`` with the overrides applied
    protocol_source: str  #: the path or name it was given as (for the manifest and messages)
    backend: object  #: ``labflux.backends.Backend``
    plan: object  #: ``labflux.protocol.plan.Plan``
    resume_dir: Path | None = None


def _with_metadata(protocol, note: str | None):
    if not note:
        return protocol
    return protocol.model_copy(update={"metadata": {**protocol.metadata, "note": note}})


def prepare_run(protocol, *, protocol_source: str | None = None, backend: str = "sim", rig=None,
                speed: float | None = None, resume=None, overrides: dict | None = None,
                option_names: dict[str, str] | None = None, note: str | None = None, scenes=None,
                dem_cache=None) -> PreparedRun:
    """Load (a path or a shipped name) or take (a ``ProtocolSpec``) the protocol, apply the
    overrides (None keeps the file's), open the backend's rig file and plan the run.

    With ``resume`` (a run folder), the protocol must be the one that run started with, and the
    overrides default to the ones it used. ``scenes`` and ``dem_cache``: where a DEM-backed
    run's scenes are computed and kept. Raises ``UserError`` on any bad input.
    """
    overrides = dict(overrides or {})
    if isinstance(protocol, ProtocolSpec):
        base, source = protocol, protocol_source or protocol.name
    else:
        base, source = load_protocol(protocol), protocol_source or str(protocol)
    resume_dir = None
    if resume is not None:
        resume_dir = Path(resume)
        from labflux.store import RunStore  # the store (pyarrow, pandas): not for planning or a dry run

        store = RunStore.open_existing(resume_dir)
        manifest = _resumable_manifest(store)
        if manifest.get("status") == "complete":
            raise UserError(f"--resume {resume}: this run is already complete")
        if manifest.get("backend") != backend:
            raise UserError(f"--resume {resume}: the run used the {manifest.get('backend')} backend, not {backend}")
        _refuse_damaged_on_hardware(store, backend)
        saved = manifest["protocol"]
        overrides = {k: saved[k] if overrides.get(k) is None else overrides[k] for k in base.overridable}
        note = None  # the note is the started run's, in its protocol's metadata
        base = base.model_copy(update={"metadata": saved.get("metadata") or {}})
    spec = _with_metadata(base.with_overrides(option_names, **overrides), note)
    if resume_dir is not None and protocol_digest(spec) != manifest.get("protocol_sha256"):
        raise UserError(f"--resume {resume}: {source} (with these options) is not the protocol this run started with")
    chosen = open_backend(backend, rig_path=rig, speed=speed, scenes=scenes, dem_cache=dem_cache)
    plan = make_plan(spec, chosen.spec, chosen.planning_flux_model())
    if plan.adaptive and resume_dir is None and overrides.get("repeats") is not None:
        name = (option_names or {}).get("repeats", "repeats")
        raise UserError(f"{name}: {source} has an adaptive sweep, which chooses its own repeats "
                        f"(a new point gets the sweep's min_repeats)")
    return PreparedRun(spec, source, chosen, plan, resume_dir)


def _resumable_manifest(store) -> dict:
    """The manifest of a run folder to resume, checked: a JSON object with its protocol, as its
    checksum says."""
    from labflux.store.reader import read_manifest

    manifest = read_manifest(store.run_dir)
    if not isinstance(manifest["protocol"], dict):
        raise UserError(f"{store.manifest_path}: not a labflux manifest (its 'protocol' is not a table)")
    return manifest


def _refuse_damaged_on_hardware(store, backend: str) -> None:
    """On hardware no finished repeat may be damaged: the simulated rig redoes one and the steps
    after it (``Runner``); a bench would have to be set up again as it was, by hand, first."""
    from labflux.store.integrity import damaged_repeats

    damaged = damaged_repeats(store.run_dir, store.events()) if backend != "sim" else []
    if damaged:
        step, name, why = damaged[0]
        raise UserError(f"--resume {store.run_dir}: {name} is {why}; on hardware a damaged repeat is not redone "
                        f"by itself (labflux verify {store.run_dir} lists the damage)")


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


def execute_run(prepared: PreparedRun, *, out: str | Path = "runs", progress=None, announce=None,
                note_line=None, log_level: str = "info", notify: str | None = None) -> FinishedRun:
    """Compute what the plan makes known ahead (the backend's ``before_run``), build the rig,
    create (or reopen) the run folder and run the plan to its end.

    ``progress``: a ``labflux.running.progress`` display (None: nothing shown). ``announce``
    is called with the run folder once it exists; ``note_line`` with lines of progress before
    the run starts. The run logs to ``run.log`` in its folder at ``log_level``; ``notify`` is a
    command told when the run ends or waits for the operator (``runlog.Notifier``). On an
    interruption or a fault the message is printed to stderr and the exception raised on.
    """
    # the run path and its store (pyarrow, pandas) load when a run executes, not for a dry run
    from labflux.running.manifest import new_manifest
    from labflux.running.runner import Runner
    from labflux.store import RunStore

    progress = progress or NullProgress()
    backend, plan = prepared.backend, prepared.plan
    backend.before_run(plan, status=note_line)
    rig = backend.build_rig(status=progress.status)
    if prepared.resume_dir is not None:
        store = RunStore.open_existing(prepared.resume_dir)
    else:
        manifest = new_manifest(plan, prepared.protocol_source, protocol_digest(prepared.protocol), rig,
                                backend.flux_model_name)
        try:
            store = RunStore.create(Path(out), prepared.protocol.name, manifest)
        except BaseException:
            rig.close()
            raise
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
    watchdog = None
    if rig.watchdog_s is not None:  # longer than the longest legitimate silence, the settle
        deadline = max(rig.watchdog_s, 1.5 * prepared.protocol.settle.timeout_s)
        watchdog = Watchdog(deadline, lambda phase, stalled_s: stop_stalled_run(
            rig, store.run_dir, phase, stalled_s, notify=notifier))
    runner = Runner(plan, rig, store, progress, notify=notifier, watchdog=watchdog)
    # the emergency stop from another process (labflux stop, instrument shaker off): who runs this
    # is in the manifest, the request is answered with the state the shutdown confirmed
    stop_listener = StopListener(runner.request_stop, rig.emergency_off, run_dir=store.run_dir).start()
    try:
        store.update_manifest(pid=os.getpid(), host=socket.gethostname())
        rows = runner.run(resume=prepared.resume_dir is not None)
        stop_listener.close("off", "the run had completed: shaker ramped down and off")
        notifier("complete")
    except KeyboardInterrupt as exc:
        stop_listener.close(runner.shutdown_state or "unknown", f"run stopped: {runner.shutdown_summary}")
        resume = _resume_command(prepared, store)
        how = "stopped on request" if isinstance(exc, StopRequested) else "interrupted"
        message = f"Run {how}: {runner.shutdown_summary}. Resume with:\n  {resume}"
        log.warning(message.replace("\n  ", " "))
        print(message, file=sys.stderr)
        notifier("interrupted")
        raise
    except BaseException as exc:
        stop_listener.close(runner.shutdown_state or "unknown", f"run stopped: {runner.shutdown_summary}")
        log.error("Run stopped by %s: %s: %s", type(exc).__name__, exc, runner.shutdown_summary)
        if isinstance(exc, RigFault) and runner.shutdown_summary:  # a fault (an instrument, storage, a gate): resumable
            print(f"Run stopped: {runner.shutdown_summary} ({store.run_dir}). Resume with:\n  "
                  f"{_resume_command(prepared, store)}", file=sys.stderr)
        elif isinstance(exc, LabfluxError) and runner.shutdown_summary and not isinstance(exc, SetupNotConfirmed):
            print(f"Run stopped: {runner.shutdown_summary} ({store.run_dir}).", file=sys.stderr)
        notifier("failed")
        raise
    finally:
        stop_listener.close()
        backend.record_run(rig, store)
        store.close()  # recording may have journaled a checksum
        runlog.close()
    return FinishedRun(store.run_dir, rows, list(runner.warnings))


def _resume_command(prepared: PreparedRun, store) -> str:
    return " ".join(["labflux run", prepared.protocol_source, *prepared.backend.command_options(),
                     "--resume", str(store.run_dir)])
