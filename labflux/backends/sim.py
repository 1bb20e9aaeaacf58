"""The simulated rig as a backend: a sim rig file (or the defaults) → a Rig on a virtual clock.

The flux model behind the simulated world (continuum or DEM) is also the planner's, so the
inventory follows what the simulated balance will see. A DEM-backed run shows the scene being
computed under the progress bar and records the scenes it used in its folder.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Callable

from labflux.errors import UserError
from labflux.flux_model import ContinuumFluxModel, FluxModel
from labflux.hal import Rig


class SimBackend:
    name = "sim"

    def __init__(self, rig_path: Path | None = None, speed: float | None = None):
        from labflux.sim.rig import load_sim_config

        if speed is not None and not (math.isfinite(speed) and speed > 0):
            raise UserError(f"--speed must be a positive number (got {speed:g})")
        self.rig_path = rig_path
        self.speed = speed
        self.config = load_sim_config(rig_path)
        self.spec = self.config
        self.flux_model_name = self.config.flux_model
        self._model = None

    def planning_flux_model(self) -> FluxModel:
        # The planner asks for every repeat's depth: the continuum law is cheap, and the DEM's
        # flux agrees with it to a few per cent (docs/dem.md), enough for an inventory.
        return ContinuumFluxModel(self.config.continuum)

    def build_rig(self, status: Callable[[str], None] | None = None) -> Rig:
        from labflux.sim.rig import build_sim_rig

        rig = build_sim_rig(self.config, speed=self.speed)
        self._model = rig.state.flux_model
        if self.config.flux_model == "dem" and status is not None:
            self._model.on_progress = status  # minutes of wall time per new scene
        return rig

    def record_run(self, rig: Rig, store) -> None:
        if self.config.flux_model == "dem" and self._model is not None:
            record_dem_scenes(store, self._model)

    def command_options(self) -> list[str]:
        return ["--rig", str(self.rig_path)] if self.rig_path else []


def record_dem_scenes(store, model) -> None:
    """The DEM scenes a run used, listed in its manifest (``dem_scenes``) and their results
    copied into its folder, merged over resumes; a failure warns and never hides how the run
    itself ended."""
    try:
        used = model.record_in(store.run_dir)
        if not used:
            return
        before = store.read_manifest().get("dem_scenes", [])
        merged = {d["scene_hash"]: d for d in before + used}
        store.update_manifest(dem_scenes=sorted(merged.values(), key=lambda d: d["scene"]))
    except (OSError, UserError) as exc:
        print(f"warning: could not record the DEM scenes in {store.run_dir}: {exc}", file=sys.stderr)
