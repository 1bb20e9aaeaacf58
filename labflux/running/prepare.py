"""A run prepared: a protocol and its overrides checked against a backend's rig and planned,
nothing opened yet (``labflux run --dry-run`` stops here; ``session.execute_run`` runs it).
Planning loads none of the run's machinery: the store is imported only to resume."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from labflux.backends import Backend, open_backend
from labflux.errors import UserError
from labflux.protocol.plan import Plan, make_plan
from labflux.protocol.spec import ProtocolSpec, load_protocol
from labflux.rigspec import VisitsSpec
from labflux.store.integrity import damaged_repeats
from labflux.store.reader import read_manifest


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

    protocol: ProtocolSpec  #: with the overrides applied
    protocol_source: str  #: the path or name it was given as (for the manifest and messages)
    backend: Backend
    plan: Plan
    resume_dir: Path | None = None


def _with_metadata(protocol, note: str | None):
    if not note:
        return protocol
    return protocol.model_copy(update={"metadata": {**protocol.metadata, "note": note}})


def prepare_run(
    protocol,
    *,
    protocol_source: str | None = None,
    backend: str = "sim",
    rig=None,
    speed: float | None = None,
    resume=None,
    overrides: dict | None = None,
    option_names: dict[str, str] | None = None,
    note: str | None = None,
    scenes=None,
    dem_cache=None,
    visits=None,
) -> PreparedRun:
    """Load (a path or a shipped name) or take (a ``ProtocolSpec``) the protocol, apply the
    overrides (None keeps the file's), open the backend's rig file and plan the run.

    With ``resume`` (a run folder), the protocol must be the one that run started with, and the
    overrides default to the ones it used. ``scenes`` and ``dem_cache``: where a DEM-backed
    run's scenes are computed and kept. ``visits`` (a ``VisitsSpec``, a campaign's) replaces
    the rig file's ``[visits]``; a resumed run plans with the visits it started with (its
    manifest's; none recorded: the defaults, as it was planned). Raises ``UserError`` on any
    bad input.
    """
    overrides = dict(overrides or {})
    if isinstance(protocol, ProtocolSpec):
        base, source = protocol, protocol_source or protocol.name
    else:
        base, source = load_protocol(protocol), protocol_source or str(protocol)
    resume_dir = None
    if resume is not None:
        resume_dir = Path(resume)
        from labflux.store import RunStore  # the store (pyarrow, pandas) only to resume: not for planning or a dry run

        store = RunStore.open_existing(resume_dir)
        manifest = _resumable_manifest(store)
        if manifest.get("backend") != backend:
            raise UserError(f"--resume {resume}: the run used the {manifest.get('backend')} backend, not {backend}")
        _refuse_damaged_on_hardware(store, backend, manifest.get("status") == "complete")
        if manifest.get("status") == "complete" and not damaged_repeats(store.run_dir, store.events()):
            raise UserError(f"--resume {resume}: this run is already complete")
        saved = manifest["protocol"]
        overrides = {k: saved[k] if overrides.get(k) is None else overrides[k] for k in base.overridable}
        note = None  # the note is the started run's, in its protocol's metadata
        base = base.model_copy(update={"metadata": saved.get("metadata") or {}})
        try:
            visits = VisitsSpec.model_validate(manifest.get("visits") or {})
        except ValueError:  # pydantic's ValidationError is one
            raise UserError(f"{store.manifest_path}: its 'visits' is not a [visits] table labflux wrote") from None
    spec = _with_metadata(base.with_overrides(option_names, **overrides), note)
    if resume_dir is not None and protocol_digest(spec) != manifest.get("protocol_sha256"):
        raise UserError(f"--resume {resume}: {source} (with these options) is not the protocol this run started with")
    chosen = open_backend(backend, rig_path=rig, speed=speed, scenes=scenes, dem_cache=dem_cache)
    rig_spec = chosen.spec if visits is None else chosen.spec.model_copy(update={"visits": visits})
    plan = make_plan(spec, rig_spec, chosen.planning_flux_model())
    if plan.adaptive and resume_dir is None and overrides.get("repeats") is not None:
        name = (option_names or {}).get("repeats", "repeats")
        raise UserError(
            f"{name}: {source} has an adaptive sweep, which chooses its own repeats "
            f"(a new point gets the sweep's min_repeats)"
        )
    return PreparedRun(spec, source, chosen, plan, resume_dir)


def _resumable_manifest(store) -> dict:
    """The manifest of a run folder to resume, checked: a JSON object with its protocol, as its
    checksum says."""

    manifest = read_manifest(store.run_dir)
    if not isinstance(manifest["protocol"], dict):
        raise UserError(f"{store.manifest_path}: not a labflux manifest (its 'protocol' is not a table)")
    return manifest


def _refuse_damaged_on_hardware(store, backend: str, complete: bool = False) -> None:
    """On hardware no finished repeat may be damaged: the simulated rig redoes one and the steps
    after it (``Runner``), a complete run's too; a bench would have to be set up again as it
    was, by hand, first."""
    damaged = damaged_repeats(store.run_dir, store.events()) if backend != "sim" else []
    if damaged:
        step, name, why = damaged[0]
        which = f"this run is complete but its repeat {_repeat_of(name)} ({name}) is {why}" if complete else None
        raise UserError(
            f"--resume {store.run_dir}: {which or f'{name} is {why}'}; on hardware a damaged repeat is not redone "
            f"by itself (labflux verify {store.run_dir} lists the damage)"
        )


def _repeat_of(name: str) -> str:
    """``data/p001_r02.parquet`` → "point 1, repeat 2"."""
    stem = Path(name).name.split(".")[0]
    try:
        point, repeat = (int(part[1:]) for part in stem.split("_"))
    except ValueError:
        return stem
    return f"point {point}, repeat {repeat}"
