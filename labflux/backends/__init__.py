"""Backends: everything that differs between the simulated rig and the lab's instruments.

A backend loads its rig file (or its defaults), says what the planner needs of it (the rig's
spec and the flux model for the inventory and the lab-time estimate), builds the ``Rig`` of
``labflux.hal`` roles, and records what a run used beyond the protocol (the DEM's scenes).
The planner, the runner and the CLI know the roles and this interface only; the backends are
found by name here, so nothing above imports a particular one::

    backend = open_backend("sim", rig_path=None, speed=None)
    plan = make_plan(protocol, backend.spec, backend.planning_flux_model())
    rig = backend.build_rig(status=progress.status)
    ...
    backend.record_run(rig, store)
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from labflux.errors import UserError
from labflux.flux_model import FluxModel
from labflux.hal import Rig
from labflux.rigspec import RigSpec
from labflux.shipped import resolve_rig
from labflux.tomlfile import read_toml

#: Backend name → "module:class". A new backend is one module and one line here.
BACKENDS = {
    "sim": "labflux.backends.sim:SimBackend",
    "hardware": "labflux.backends.hardware:HardwareBackend",
}


class RunRecord(Protocol):
    """What a backend may write to a run folder after a run (``labflux.store.RunStore``)."""

    run_dir: Path

    def read_manifest(self) -> dict: ...

    def update_manifest(self, **changes) -> dict: ...


class Backend(Protocol):
    name: str
    #: the rig's spec (envelope, vessel, balance): what the planner checks a protocol against
    spec: RigSpec
    #: the name of the flux model behind the data ("continuum", "dem"; "hardware": the grains)
    flux_model_name: str

    def planning_flux_model(self) -> FluxModel:
        """The model the planner follows the inventory with and estimates lab time from."""

    def describe_plan(self, plan) -> list[str]:
        """Lines the dry run prints after the plan: what this backend will compute or ask for
        beyond the lab time (the DEM's scenes and their cost)."""

    def before_run(self, plan, status: Callable[[str], None] | None = None) -> None:
        """Work the plan makes known before the run starts (the DEM's scenes, on an executor)."""

    def build_rig(self, status: Callable[[str], None] | None = None) -> Rig:
        """Open (or simulate) the instruments. ``status`` takes one line of text about work the
        progress bar does not measure (a DEM scene computing); an empty line clears it."""

    def record_run(self, rig: Rig, store: RunRecord) -> None:
        """After a run, however it ended: record what the backend used in the run folder."""

    def command_options(self) -> list[str]:
        """The ``labflux run`` options that select this backend and its rig file (for the
        resume command printed after an interruption)."""


def open_backend(
    name: str,
    rig_path: str | Path | None = None,
    speed: float | None = None,
    scenes=None,
    dem_cache: str | Path | None = None,
) -> Backend:
    """The named backend with its rig file loaded and checked (no port is opened).

    ``scenes``: where the DEM's scenes run (``{"workers": N}``, ``{"scheduler": ADDR}`` or
    ``{"cluster_file": PATH}``);
    ``dem_cache``: the folder of DEM results. Raises ``UserError`` for an unknown backend, a bad
    rig file or an option the backend does not take.
    """
    if name not in BACKENDS:
        raise UserError(f"no backend {name!r} (there are: {', '.join(BACKENDS)})")
    if rig_path is not None:
        _refuse_other_backends_rig(name, Path(rig_path))
    module, cls = BACKENDS[name].split(":")
    resolved = resolve_rig(rig_path) if rig_path else None
    if resolved is not None:
        _refuse_other_backends_rig(name, resolved)
    options: dict[str, object] = {"rig_path": resolved, "speed": speed}
    if scenes is not None or dem_cache is not None:
        options |= {"scenes": scenes, "dem_cache": Path(dem_cache) if dem_cache else None}
    return getattr(importlib.import_module(module), cls)(**options)  # by name: only the backend asked for loads


#: Sections only one backend's rig file has: a file with them given to the other backend is
#: named as what it is in one line, not as a list of unknown keys.
_TELL_TALE_SECTIONS = {
    "hardware": ("generator", "digitizer", "sensors", "operator", "clock"),
    "sim": ("sim_balance", "sim_shaker", "continuum", "dem", "flux_model"),
}


def _refuse_other_backends_rig(name: str, path: Path) -> None:
    if not path.is_file():
        return  # the backend's own loader says so
    data = read_toml(path, "rig file")
    for other, sections in _TELL_TALE_SECTIONS.items():
        found = [s for s in sections if s in data]
        if other != name and found and not any(s in data for s in _TELL_TALE_SECTIONS[name]):
            hint = f"--backend {other} --rig {path}"
            raise UserError(
                f"{path}: this is a {other} rig file (it has {', '.join(f'[{s}]' for s in found)}), "
                f"not a {name} one: run with {hint}"
            )
