"""Run a scene: settle (hole closed, the bed cached), then flow until the stopping rule is met.

The fill is ``fill.py``, the disk cache ``cache.py``, what is recorded ``observe.py`` and the
flux estimate ``steady_flux.py``.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from labflux import physics
from labflux.sim.dem import cache, steady_flux
from labflux.sim.dem.engine import Engine, Insertion, Vibration
from labflux.sim.dem.fill import make_engine
from labflux.sim.dem.observe import Observers, packing_fraction, write_snapshot
from labflux.sim.dem.scene import Scene


def _insertion(scene: Scene, bed_top_m: float) -> Insertion | None:
    c = scene.container
    if c.hole_diameter_mm <= 0:
        return None
    if c.insert_low_mm is not None and c.insert_high_mm is not None:  # both or neither
        lo, hi = c.insert_low_mm * 1e-3, c.insert_high_mm * 1e-3
    else:
        lo, hi = bed_top_m + scene.d_m, bed_top_m + 6 * scene.d_m
    return Insertion(lo, hi, c.insert_speed_m_s, c.insert_every_steps)


def settled_engine(
    scene: Scene,
    threads: int | None = None,
    dt_s: float | None = None,
    use_cache: bool = True,
    progress=None,
    cache_dir: Path | None = None,
):
    """Engine after the settle (hole closed, no drive); the settled state is cached on disk, in
    ``cache_dir`` (default ``cache.cache_dir()``).

    ``progress(t_s, settle_s)`` is called every ~0.05 s of settling. Returns (engine, settle wall
    seconds spent now, settle particle-steps done now)."""
    dt = dt_s if dt_s is not None else scene.base_dt()
    eng = make_engine(scene, threads, dt)
    nsettle = int(round(scene.run.settle_s / dt))
    path = cache.settled_bed_path(scene, dt, cache_dir) if use_cache else None
    if path is not None and nsettle > 0 and cache.load_settled_bed(path, eng):
        return eng, 0.0, 0
    t0 = time.perf_counter()
    chunk = max(1, int(round(0.05 / dt))) if progress is not None else max(nsettle, 1)
    while eng.step < nsettle:
        eng.run(min(chunk, nsettle - eng.step))
        if progress is not None:
            progress(eng.t, scene.run.settle_s)
    wall = time.perf_counter() - t0
    if path is not None and nsettle > 0:
        cache.store_settled_bed(path, eng)
    return eng, wall, nsettle * len(eng.x)


def restart(eng: Engine, threads: int | None = None, dt_s: float | None = None) -> Engine:
    """A fresh engine (t = 0, no drive, floor closed) from another's grains."""
    e = Engine(
        eng.x,
        eng.rad,
        eng.mat,
        (eng.lx, eng.ly),
        dt_s or eng.dt,
        skin_m=eng.skin,
        z_sink_m=eng.z_sink,
        cylinder_diameter_m=2.0 * eng.rcyl,
        g_m_s2=eng.g,
        threads=threads or eng.threads,
        velocities=eng.v,
    )
    if threads is None:
        e.thread_choice = eng.thread_choice  # the same count, for the same reason
    e.w[:] = eng.w
    e.whist[:] = eng.whist
    e.chist[:] = eng.chist
    return e


@dataclass
class SceneResult:
    scene: str
    scene_hash: str
    flux_kg_s: float
    flux_err_kg_s: float
    rate_grains_s: float
    grains_counted: int
    transient_s: float
    window_s: float
    flow_s: float
    settle_s: float
    n_grains: int
    dt_s: float
    steps: int
    wall_s: float
    threads: int
    packing_fraction_settled: float
    beverloo_kg_s: float
    vibration: dict | None = None
    observables: dict = field(default_factory=dict)
    settle_wall_s: float = 0.0  # 0 when the settled bed came from the cache
    flow_wall_s: float = 0.0
    #: the last outflow before an arch closed the hole (``steady_flux.clogged_since``); None: it flowed
    clogged_at_s: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def run_scene(
    scene: Scene,
    threads: int | None = None,
    progress=None,
    use_cache: bool = True,
    dt_s: float | None = None,
    vibration_frame: str | None = None,
    keep_engine: bool = False,
    snapshot_dir: str | os.PathLike | None = None,
    settle_progress=None,
    cache_dir: Path | None = None,
) -> SceneResult:
    """Fill, settle (cached), open the hole, drive, count until the stopping rule is met.

    ``progress(engine, estimate)`` is called after each ~0.1 s chunk of flow,
    ``settle_progress(t_s, settle_s)`` during a settle that is not cached.

    With ``snapshot_dir`` and ``[observe] snapshots_every_s``, each snapshot is written there as
    it is taken (``write_snapshot``), so a run cut short keeps the ones before the cut.
    ``cache_dir`` is where the settled bed is kept (default ``cache.cache_dir()``)."""
    t_wall0 = time.perf_counter()
    dt = dt_s if dt_s is not None else scene.resolved_dt()
    # the settle runs undriven at the scene's base step (shared by all drives of a scene);
    # the flow at dt, a whole fraction of the drive period
    settled, settle_wall, settle_psteps = settled_engine(
        scene,
        threads,
        dt_s if dt_s is not None else scene.base_dt(),
        use_cache,
        progress=settle_progress,
        cache_dir=cache_dir,
    )
    t_flow0 = time.perf_counter()
    d = scene.d_m
    lx, ly = settled.lx, settled.ly
    zs = settled.x[:, 2]
    bed_top = float(np.quantile(zs, 0.99))
    phi_settled = packing_fraction(settled.x, settled.rad, lx, ly, 0.25 * bed_top, 0.75 * bed_top, settled.rcyl)
    eng = restart(settled, dt_s=dt)
    c = scene.container
    eng.rhole = 0.5 * c.hole_diameter_m
    eng.ins = _insertion(scene, bed_top)
    vib = None
    if scene.vibration is not None:
        f, a = scene.vibration.resolved()
        frame = vibration_frame or scene.vibration.frame
        vib = Vibration(f, a, frame)
        eng.vib = vib
        if frame == "floor":
            eng.v[:, 2] += vib.vmax_m_s
    period_steps = int(round(1.0 / (vib.frequency_hz * dt))) if vib else 0
    # bins of about 0.01 s (a whole number of periods), checks every ~0.1 s
    if vib:
        bin_steps = period_steps * max(1, int(round(0.01 / (period_steps * dt))))
    else:
        bin_steps = max(1, int(round(0.01 / dt)))
    bin_s = bin_steps * dt
    chunk = bin_steps * max(1, int(round(0.1 / bin_s)))
    run = scene.run
    if run.duration_s is not None:
        t_stop, target = run.duration_s, None
    elif run.target_precision is not None:
        t_stop, target = run.max_duration_s, run.target_precision
    else:
        t_stop, target = min(run.max_duration_s, 2.0), None
    sink = None
    if snapshot_dir is not None and scene.observe.snapshots_every_s > 0:
        sdir = Path(snapshot_dir)
        sdir.mkdir(parents=True, exist_ok=True)

        def sink(k, eng_):
            write_snapshot(sdir / f"snapshot_{k:05d}.parquet", eng_)

    obs = Observers(scene, eng, vib, bed_top, snapshot_sink=sink)
    obs.snapshot(eng)  # the first at t = 0, as the flow starts
    est = None
    clogged_at = None
    while eng.t < t_stop - 0.5 * dt:
        nsteps = min(chunk, int(round((t_stop - eng.t) / dt)))
        eng.run(nsteps, observe=obs if obs.active else None, observe_every=obs.every)
        if not np.isfinite(eng.x[eng.active.astype(bool)]).all():
            raise FloatingPointError(f"{scene.name}: NaN/inf in positions at t = {eng.t:.4f} s")
        times, cum = eng.counted()
        counts = np.asarray(eng.counter.counts, float)
        est = steady_flux.steady_flux(times, counts, 0.0, eng.t, bin_s)
        if progress is not None:
            progress(eng, est)
        if c.hole_diameter_mm > 0:
            clogged_at = steady_flux.clogged_since(times, eng.t)
            if clogged_at is not None:  # an arch over the hole: nothing more will be counted
                break
        if target is not None and est.counted > 0 and est.relative_error <= target and est.window_s >= 0.3:
            break
    if est is None:
        est = steady_flux.FluxEstimate(0.0, math.inf, 0.0, 0, 0.0, math.inf, math.inf)
    m = physics.grain_mass_kg(d, scene.grains.density_kg_m3)
    rho_b = phi_settled * scene.grains.density_kg_m3
    bev = physics.beverloo_flux_kg_s(c.hole_diameter_m, d, rho_b) if c.hole_diameter_m > 0 else 0.0
    out = SceneResult(
        scene=scene.name,
        scene_hash=scene.hash(),
        flux_kg_s=est.rate_per_s * m,
        flux_err_kg_s=est.stderr_per_s * m,
        rate_grains_s=est.rate_per_s,
        grains_counted=est.counted,
        transient_s=est.transient_s,
        window_s=est.window_s,
        flow_s=eng.t,
        settle_s=scene.run.settle_s,
        n_grains=len(eng.x),
        dt_s=dt,
        steps=eng.step,
        wall_s=time.perf_counter() - t_wall0,
        threads=eng.threads,
        packing_fraction_settled=phi_settled,
        beverloo_kg_s=bev,
        vibration=None
        if vib is None
        else dict(
            frequency_hz=vib.frequency_hz,
            amplitude_m=vib.amplitude_m,
            gamma=vib.gamma,
            vmax_m_s=vib.vmax_m_s,
            frame=vib.frame,
        ),
        observables=obs.summary(),
        settle_wall_s=settle_wall,
        flow_wall_s=time.perf_counter() - t_flow0,
        clogged_at_s=clogged_at,
    )
    if scene.observe.flux:
        # the outflow record itself, so a result can be re-analysed: (step, grains) pairs
        out.observables["outflow_steps"] = [int(k) for k in eng.counter.steps]
        out.observables["outflow_counts"] = [int(c) for c in eng.counter.counts]
    if keep_engine:
        out.engine = eng  # type: ignore[attr-defined]  # rides on the result, outside its fields
    return out
