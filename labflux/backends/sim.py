"""The simulated rig as a backend: a sim rig file (or the defaults) → a Rig on a virtual clock.

The planner follows the inventory with the continuum law. A DEM-backed run knows from the plan
every steady state it will ask the DEM for; with an executor (``--workers``, ``--scheduler``,
``--cluster``) it computes all of them at once before the virtual run, which then reads them
from the result cache (a state the plan did not foresee is computed when asked, here). It
shows the scene being computed under the progress bar and records the scenes it used.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from pathlib import Path

from labflux.errors import RigFault, UserError
from labflux.flux_model import ContinuumFluxModel, FluxModel
from labflux.hal import Rig
from labflux.sim.dem.parameters import DemParameters
from labflux.sim.rig import build_sim_rig, load_sim_config
from labflux.sim.world import SimWorld, flow_state


class SimBackend:
    name = "sim"

    def __init__(
        self, rig_path: Path | None = None, speed: float | None = None, scenes=None, dem_cache: Path | None = None
    ):
        if speed is not None and not (math.isfinite(speed) and speed > 0):
            raise UserError(f"--speed must be a positive number (got {speed:g})")
        self.rig_path = rig_path
        self.speed = speed
        self.config = load_sim_config(rig_path)
        if (scenes is not None or dem_cache is not None) and self.config.flux_model != "dem":
            raise UserError(
                "--workers, --scheduler, --cluster and --cache apply to the DEM flux model "
                '(flux_model = "dem" in the --rig file)'
            )
        if dem_cache is not None:
            dem = (self.config.dem or DemParameters()).model_copy(update={"cache_dir": str(dem_cache)})
            self.config = self.config.model_copy(update={"dem": dem})
        if scenes is not None:
            from labflux.sim.dem.executor import load_options  # a DEM rig only (its scenes: 0.05 s of pydantic models)

            scenes = load_options(scenes.get("workers"), scenes.get("scheduler"), scenes.get("cluster_file"))
        self.scenes = scenes  #: the DEM scene executor (``labflux.sim.dem.executor.ExecutorOptions``)
        self.spec = self.config
        self.flux_model_name = self.config.flux_model
        self._model: FluxModel | None = None

    def planning_flux_model(self) -> FluxModel:
        # The planner asks for every repeat's depth: the continuum law is cheap, and the DEM's
        # flux agrees with it to a few per cent (docs/dem.md), enough for an inventory.
        return ContinuumFluxModel(self.config.continuum)

    def _dem_sweep(self, plan):
        """Every DEM scene the plan's points will ask for, at every depth band of the vessel."""
        from labflux.sim.dem.executor import Sweep  # a DEM rig only
        from labflux.sim.dem.model import DemFluxModel  # a DEM rig only
        from labflux.sim.dem.state_scene import scene_for_state  # a DEM rig only

        params = DemFluxModel.parameters_of(self.config)
        vessel = self.config.vessel
        bands = range(max(10, int(round(vessel.min_layers, -1)) - 10), int(round(vessel.max_layers, -1)) + 1, 10)
        scenes = []
        for p in plan.points:
            s = p.setup
            if not DemFluxModel.can_flow(s.hole_diameter_m, s.grain_diameter_m):
                continue
            for layers in bands:
                state = flow_state(
                    s.hole_diameter_m, s.grain_diameter_m, s.bulk_density_kg_m3, p.frequency_hz, p.gamma, float(layers)
                )
                scene = scene_for_state(state, params)
                scenes.append((scene, scene.name))
        return Sweep.of(scenes)

    def describe_plan(self, plan) -> list[str]:
        if self.config.flux_model != "dem":
            return []
        from labflux.sim.dem.executor import ExecutorOptions, estimated_core_s, format_wall_s  # a DEM rig only
        from labflux.sim.dem.model import DemFluxModel  # a DEM rig only

        sweep = self._dem_sweep(plan)
        cache = DemFluxModel.cache_of(self.config)
        missing = sweep.missing(cache)
        core_s = sum(estimated_core_s(sweep.scenes[h][0]) for h in missing)
        options = self.scenes or ExecutorOptions(workers=1)
        cores = options.cores
        on = (
            f", about {format_wall_s(core_s / min(cores, max(len(missing), 1)))} of wall time on {options.describe()}"
            if cores
            else f" on {options.describe()}"
        )
        return [
            f"DEM: {len(sweep.scenes)} scene(s), {len(sweep.scenes) - len(missing)} already in {cache}; "
            f"computing the other {len(missing)} costs at most {core_s / 3600:.2g} core-hours{on}"
        ]

    def before_run(self, plan, status: Callable[[str], None] | None = None) -> None:
        """With an executor: compute every DEM scene the plan will ask for, all at once."""
        if self.config.flux_model != "dem" or self.scenes is None:
            return
        from labflux.sim.dem.executor import run_sweep  # a DEM rig only
        from labflux.sim.dem.model import DemFluxModel  # a DEM rig only

        outcomes = run_sweep(self._dem_sweep(plan), self.scenes, DemFluxModel.cache_of(self.config), on_status=status)
        failed = [o for o in outcomes if o.error]
        if failed:
            raise RigFault(
                f"{len(failed)} DEM scene(s) failed, nothing was run: "
                + "; ".join(f"{o.label}: {o.error}" for o in failed)
            )

    def build_rig(self, status: Callable[[str], None] | None = None) -> Rig:
        rig = build_sim_rig(self.config, speed=self.speed)
        assert isinstance(rig.state, SimWorld)
        self._model = rig.state.flux_model
        if self.config.flux_model == "dem" and status is not None:
            from labflux.sim.dem.model import DemFluxModel  # imported already: the rig's model is one

            assert isinstance(self._model, DemFluxModel)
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
