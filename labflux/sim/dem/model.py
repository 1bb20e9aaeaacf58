"""The ``dem`` flux model of the simulated rig: a DEM scene per FlowState, cached by hash.

Each state becomes a scene (``scene_for_state``): glass-like grains of the state's diameter
in a periodic box around the hole, sized as the calibration scenes (protocols/scenes/paper_beads/:
box ≥ max(2.5 D, 26 d) wide, bed ≥ max(2 D, 20 d) deep; a periodic box has no wall, so the
reference's D + 30 d silo-wall rule does not apply), a closed-floor settle, then the flow, in the vessel frame
when vibrated, until Φ's standard error reaches ``target_precision``. The result is stored under
the scene's hash in ``cache_dir()/results`` so a campaign never computes a point twice.

The DEM finds its own bulk density: ``FlowState.bulk_density_kg_m3`` is not an input, and the
bed depth is capped at ``max_layers`` (the flux depends on depth by under 10 %, paper).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from labflux import physics
from labflux.flux_model import FlowState
from labflux.sim.dem import cache as cache_mod


@dataclass(frozen=True)
class DemParameters:
    #: softened glass: None scales the LIGGGHTS discharge scene's 5e7 Pa at d = 2 mm with d
    #: (the same E/(ρ g d), the stiffness the friction was calibrated at); raised for high f
    youngs_modulus_pa: float | None = None
    poisson_ratio: float = 0.3
    restitution: float = 0.9
    #: calibrated on the unvibrated flux of the paper's 0.91 mm beads through D = 6.4 mm towards
    #: Beverloo with C = 0.54, k = 1.3 (docs/dem.md, ``bench dem calibrate``): Φ0/Beverloo =
    #: 1.050 ± 0.015 at μ = 0.1, 0.982 ± 0.014 at μ = 0.15, 0.944 ± 0.014 at μ = 0.2; the law is
    #: met at μ = 0.137 ± 0.008. The hole sweep at 0.15 gives C = 0.546, k = 1.33 (n = 5/2).
    friction: float = 0.15
    density_kg_m3: float = physics.PARTICLE_DENSITY_KG_M3
    target_precision: float = 0.02
    max_duration_s: float = 4.0
    settle_s: float = 0.3
    max_layers: float = 30.0
    threads: int | None = None
    #: static base overlap allowed as a fraction of the drive amplitude (reference dem.md)
    overlap_to_amplitude: float = 0.1
    #: largest base contact force over the mean column weight: force chains (measured by
    #: ``bench dem stress`` at 400 Hz: with 1 the floor overlap peaked at 0.42 A, not 0.1 A)
    force_chain_factor: float = 4.0


#: The LIGGGHTS discharge scene's softened E over its grain diameter: 5e7 Pa / 2 mm. At the
#: same E/d (and so the same E/(ρ g d)) scenes of any d are the same dimensionless problem.
LIGGGHTS_E_PER_D_PA_M = 5.0e7 / 2.0e-3


def softened_modulus(state: FlowState, p: DemParameters, layers: float) -> float:
    """Smallest E ≥ the base modulus (``youngs_modulus_pa``, or E/d scaled) whose static overlap under the bed stays below
    ``overlap_to_amplitude`` × A (the binding rule at high f, small A); capped at glass."""
    e = p.youngs_modulus_pa if p.youngs_modulus_pa is not None else LIGGGHTS_E_PER_D_PA_M * state.grain_diameter_m
    if state.frequency_hz > 0 and state.gamma > 0:
        a = physics.amplitude_m(state.frequency_hz, state.gamma)
        r = 0.5 * state.grain_diameter_m
        m = physics.grain_mass_kg(state.grain_diameter_m, p.density_kg_m3)
        force = p.force_chain_factor * m * physics.G_M_S2 * layers * (1 + state.gamma)
        # δ = (3 F / (4 E* √R))^{2/3} ≤ q A  →  E* ≥ 3 F / (4 √R (q A)^{3/2})
        e_star = 3 * force / (4 * math.sqrt(r) * (p.overlap_to_amplitude * a) ** 1.5)
        e = max(e, 2 * (1 - p.poisson_ratio**2) * e_star)
    return min(e, 63e9)


#: The periodic box's least width in grain diameters: the calibration scenes' 24 mm for 0.91 mm
#: beads (the LIGGGHTS discharge scene: 25 d).
BOX_GRAINS = 26.0


def scene_for_state(state: FlowState, p: DemParameters = DemParameters()):
    from labflux.sim.dem.scene import parse_scene

    d_mm = state.grain_diameter_m * 1e3
    dh_mm = state.hole_diameter_m * 1e3
    box = max(2.5 * dh_mm, BOX_GRAINS * d_mm)
    layers = min(max(state.bed_layers, max(2 * dh_mm, 20 * d_mm) / d_mm), p.max_layers)
    height = layers * d_mm
    data = {
        "name": f"dem-d{d_mm:g}-D{dh_mm:g}-f{state.frequency_hz:g}-G{state.gamma:g}",
        "grains": {"diameter_mm": d_mm, "density_kg_m3": p.density_kg_m3,
                   "youngs_modulus_pa": softened_modulus(state, p, layers), "poisson_ratio": p.poisson_ratio,
                   "restitution": p.restitution, "friction": p.friction},
        "container": {"box_x_mm": box, "box_y_mm": box, "hole_diameter_mm": dh_mm, "sink_depth_mm": 4 * d_mm,
                      "insert_low_mm": height + 2 * d_mm, "insert_high_mm": height + 7 * d_mm},
        "fill": {"method": "random", "z_low_mm": 0.5 * d_mm, "z_high_mm": 2 * height,
                 "count": int(0.6 * box * box * height / (math.pi / 6 * d_mm**3))},
        "run": {"settle_s": p.settle_s, "target_precision": p.target_precision, "max_duration_s": p.max_duration_s},
    }
    if state.frequency_hz > 0 and state.gamma > 0:
        data["vibration"] = {"frequency_hz": state.frequency_hz, "gamma": state.gamma, "frame": "vessel"}
    return parse_scene(data, where=data["name"])


def dem_config_model():
    """The pydantic model of a ``[dem]`` section for the sim rig file (all keys optional)."""
    from pydantic import BaseModel, ConfigDict, Field

    class DemConfig(BaseModel):
        model_config = ConfigDict(extra="forbid", frozen=True)
        youngs_modulus_pa: float | None = Field(DemParameters.youngs_modulus_pa, gt=1e4)
        poisson_ratio: float = Field(DemParameters.poisson_ratio, ge=0, lt=0.5)
        restitution: float = Field(DemParameters.restitution, gt=0, le=1)
        friction: float = Field(DemParameters.friction, ge=0, le=2)
        density_kg_m3: float = Field(DemParameters.density_kg_m3, gt=0)
        target_precision: float = Field(DemParameters.target_precision, gt=0, lt=1)
        max_duration_s: float = Field(DemParameters.max_duration_s, gt=0)
        settle_s: float = Field(DemParameters.settle_s, ge=0)
        max_layers: float = Field(DemParameters.max_layers, gt=0)
        threads: int | None = Field(None, ge=1)
        cache_dir: str | None = None

    return DemConfig


class SceneProgressLine:
    """Turns the runner's per-chunk callback into a line: simulated time, Φ's error against the
    target, and the wall time left, extrapolated with the error falling as 1/√(window)."""

    def __init__(self, scene, emit, clock=None):
        import time

        self.scene, self.emit = scene, emit
        self.clock = clock or time.perf_counter
        self.t0 = self.clock()
        self._first = None  # (wall, simulated time) at the first report: the settle is behind it

    def settle(self, t_s: float, settle_s: float) -> None:
        """While the bed settles (hole closed): how far, and the time left at the pace so far."""
        wall = self.clock() - self.t0
        left = wall * (settle_s - t_s) / t_s if t_s > 0 else math.inf
        line = f"DEM {self.scene.name}: settling the bed, {t_s:.2f} of {settle_s:.2f} s"
        if math.isfinite(left):
            line += f", about {_fmt_wall(left)} left"
        self.emit(line)

    def __call__(self, eng, est) -> None:
        wall = self.clock() - self.t0
        if self._first is None:
            self._first = (wall, eng.t)
        w0, t0 = self._first
        wall_per_sim_s = (wall - w0) / (eng.t - t0) if eng.t > t0 else wall / max(eng.t, 1e-12)
        target = self.scene.run.target_precision
        line = f"DEM {self.scene.name}: {eng.t:.2f} s simulated"
        if est.counted > 0 and math.isfinite(est.relative_error):
            m = physics.grain_mass_kg(self.scene.d_m, self.scene.grains.density_kg_m3)
            line += f", Φ = {est.rate_per_s * m * 1e3:.2f} g/s, error {100 * est.relative_error:.1f} %"
            if target is not None:
                line += f" (target {100 * target:.1f} %)"
                if est.relative_error > target and est.window_s > 0:
                    more_s = est.window_s * ((est.relative_error / target) ** 2 - 1.0)
                    left_s = min(more_s, max(self.scene.run.max_duration_s - eng.t, 0.0)) * wall_per_sim_s
                    line += f", about {_fmt_wall(left_s)} left"
        line += f", {_fmt_wall(wall)} so far"
        self.emit(line)


def _fmt_wall(s: float) -> str:
    return f"{s / 60:.0f} min" if s >= 90 else f"{s:.0f} s"


class DemFluxModel:
    """FluxModel backed by the DEM (``flux_model = "dem"`` in the sim rig config)."""

    name = "dem"
    steady_state_only = True  # one scene per set-point and depth band, not one per loop step

    @classmethod
    def from_rig_config(cls, config) -> "DemFluxModel":
        """From the sim rig config's optional ``dem`` section (see ``dem_config_model``)."""
        sec = getattr(config, "dem", None)
        if sec is None:
            return cls()
        d = sec.model_dump() if hasattr(sec, "model_dump") else dict(sec)
        cache = d.pop("cache_dir", None)
        return cls(DemParameters(**d), cache=cache)

    def __init__(self, params: DemParameters = DemParameters(), cache: str | os.PathLike | None = None, runner=None):
        from labflux.sim.dem import runner as _runner

        self.params = params
        self.cache = Path(cache) if cache is not None else cache_mod.results_dir()
        self.cache.mkdir(parents=True, exist_ok=True)
        self._run = runner or _runner.run_scene
        self.computed = 0  # points simulated by this instance (not read from the cache)
        #: called with one line of text while a scene computes (``labflux run`` shows it under
        #: its bar): a scene is minutes of wall time during which the virtual clock stands still
        self.on_progress = None
        #: scene hash → scene name for every scene this instance used, cached or computed
        self.scenes_used: dict[str, str] = {}

    def result_for(self, state: FlowState) -> dict:
        scene = scene_for_state(state, self.params)
        self.scenes_used[scene.hash()] = scene.name
        cached = cache_mod.load_cached_result(scene, self.cache)
        if cached is not None:
            return cached
        if self.on_progress is None:
            res = self._run(scene, threads=self.params.threads)
        else:
            self.on_progress(f"DEM: simulating {scene.name} ({scene.fill.count or '?'} grains; cached once done)")
            line = SceneProgressLine(scene, self.on_progress)
            res = self._run(scene, threads=self.params.threads, progress=line, settle_progress=line.settle)
            self.on_progress("")
        d = cache_mod.result_dict(res) if hasattr(res, "to_dict") else dict(res)
        cache_mod.store_result(scene, d, self.cache)
        self.computed += 1
        return d

    def record_in(self, run_dir: Path) -> list[dict]:
        """Copy the results of the scenes used into ``run_dir/dem_results/`` (a run folder then
        says which DEM points it used, whatever happens to the cache) and list them."""
        import shutil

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
        if state.hole_diameter_m <= physics.BEVERLOO_K * state.grain_diameter_m:
            return 0.0
        res = self.result_for(state)
        if res.get("clogged_at_s") is not None:
            return 0.0  # an arch closed the hole in the DEM: no steady flow
        return float(res["flux_kg_s"])
