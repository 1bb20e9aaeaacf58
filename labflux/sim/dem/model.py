"""The ``dem`` flux model of the simulated rig: a DEM scene per FlowState, cached by hash.

Each state becomes a scene (``state_scene.scene_for_state``); its result is stored under the
scene's hash in ``cache.results_dir()`` so a campaign never computes a point twice. The
parameters are ``parameters.DemParameters`` (the ``[dem]`` section of a sim rig file).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from labflux import physics
from labflux.flux_model import FlowState
from labflux.sim.dem.cache import load_cached_result, result_dict, results_dir, store_result
from labflux.sim.dem.parameters import DemParameters
from labflux.sim.dem.progress import SceneProgressLine
from labflux.sim.dem.state_scene import scene_for_state


class DemFluxModel:
    """FluxModel backed by the DEM (``flux_model = "dem"`` in the sim rig config)."""

    name = "dem"
    steady_state_only = True  # one scene per set-point and depth band, not one per loop step

    @classmethod
    def from_rig_config(cls, config) -> DemFluxModel:
        """From the sim rig config's optional ``dem`` section (``DemParameters``, or its dict)."""
        return cls(cls.parameters_of(config))

    @staticmethod
    def parameters_of(config) -> DemParameters:
        sec = getattr(config, "dem", None)
        return DemParameters() if sec is None else DemParameters.model_validate(sec)

    @classmethod
    def cache_of(cls, config) -> Path:
        """The folder of scene results a model of this config reads and writes."""
        params = cls.parameters_of(config)
        return Path(params.cache_dir) if params.cache_dir is not None else results_dir()

    @staticmethod
    def can_flow(hole_diameter_m: float, grain_diameter_m: float) -> bool:
        """Whether a scene is worth running: D above k d (Beverloo's flux is zero below)."""
        return hole_diameter_m > physics.BEVERLOO_K * grain_diameter_m

    def __init__(self, params: DemParameters = DemParameters(), cache: str | os.PathLike | None = None, runner=None):
        """``cache``: the folder of scene results (default ``params.cache_dir``, else
        ``cache.results_dir()``); ``runner``: what runs a scene (default ``runner.run_scene``)."""
        from labflux.sim.dem import runner as _runner  # the engine (numba): not for a dry run (class methods only)

        self.params = params
        if cache is None:
            cache = params.cache_dir
        self.cache = Path(cache) if cache is not None else results_dir()
        self.cache.mkdir(parents=True, exist_ok=True)
        self._run: Callable[..., Any] = runner or _runner.run_scene  # a result, or its dict (a test's runner)
        self.computed = 0  # points simulated by this instance (not read from the cache)
        #: called with one line of text while a scene computes (``labflux run`` shows it under
        #: its bar): a scene is minutes of wall time during which the virtual clock stands still
        self.on_progress: Callable[[str], None] | None = None
        #: scene hash → scene name for every scene this instance used, cached or computed
        self.scenes_used: dict[str, str] = {}

    def result_for(self, state: FlowState) -> dict:
        scene = scene_for_state(state, self.params)
        self.scenes_used[scene.hash()] = scene.name
        cached = load_cached_result(scene, self.cache)
        if cached is not None:
            return cached
        if self.on_progress is None:
            res = self._run(scene, threads=self.params.threads)
        else:
            self.on_progress(f"DEM: simulating {scene.name} ({scene.fill.count or '?'} grains; cached once done)")
            line = SceneProgressLine(scene, self.on_progress)
            res = self._run(scene, threads=self.params.threads, progress=line, settle_progress=line.settle)
            self.on_progress("")
        d = result_dict(res) if hasattr(res, "to_dict") else dict(res)
        store_result(scene, d, self.cache)
        self.computed += 1
        return d

    def record_in(self, run_dir: Path) -> list[dict]:
        """Copy the results of the scenes used into ``run_dir/dem_results/`` (a run folder then
        says which DEM points it used, whatever happens to the cache) and list them."""
        dest = Path(run_dir) / "dem_results"
        listed = []
        for h, name in sorted(self.scenes_used.items(), key=lambda kv: kv[1]):
            src = self.cache / f"{h}.json"
            if src.exists():
                dest.mkdir(exist_ok=True)
                shutil.copyfile(src, dest / src.name)
            listed.append({"scene_hash": h, "scene": name, "result": f"dem_results/{h}.json" if src.exists() else None})
        return listed

    def mean_flux_kg_s(self, state: FlowState) -> float:
        if not self.can_flow(state.hole_diameter_m, state.grain_diameter_m):
            return 0.0
        res = self.result_for(state)
        if res.get("clogged_at_s") is not None:
            return 0.0  # an arch closed the hole in the DEM: no steady flow
        return float(res["flux_kg_s"])
