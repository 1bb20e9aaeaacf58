"""Run a scene: fill, settle (hole closed), then flow until the stopping rule is met."""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from labflux import physics
from labflux.sim.dem import analysis, kernels
from labflux.sim.dem.engine import Engine, Insertion, Material, Vibration
from labflux.sim.dem.scene import Scene


def cache_dir() -> Path:
    """Where settled beds and scene results are kept (``LABFLUX_DEM_CACHE`` overrides)."""
    p = Path(os.environ.get("LABFLUX_DEM_CACHE", Path.home() / ".cache" / "labflux" / "dem"))
    p.mkdir(parents=True, exist_ok=True)
    return p


def initial_grains(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Jittered simple-cubic lattice: sites (i a, j a, k a) with z in [z_low, z_high]."""
    fl, c, gr = scene.fill, scene.container, scene.grains
    d = scene.d_m
    if fl.method == "random":
        return _random_fill(scene)
    dmax = d * (1 + gr.size_spread)
    a = fl.lattice_spacing_mm * 1e-3 if fl.lattice_spacing_mm else dmax * (math.pi / 6 / 0.35) ** (1 / 3)
    lx, ly = c.box_x_mm * 1e-3, c.box_y_mm * 1e-3
    nx, ny = max(1, int(round(lx / a))), max(1, int(round(ly / a)))
    ax, ay = lx / nx, ly / ny
    k0 = math.ceil(fl.z_low_mm * 1e-3 / a - 1e-9)
    k1 = math.floor(fl.z_high_mm * 1e-3 / a + 1e-9)
    zs = a * np.arange(max(k0, 0), k1 + 1)
    if zs.size == 0:
        zs = np.array([fl.z_low_mm * 1e-3])
    zz, yy, xx = np.meshgrid(zs, ay * np.arange(ny), ax * np.arange(nx), indexing="ij")
    x = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], 1)
    if fl.count is not None:
        x = x[: fl.count]
    rng = np.random.default_rng(fl.seed)
    j = fl.jitter_mm * 1e-3
    if j > 0:
        x = x + rng.uniform(-j, j, x.shape)
    x[:, 0] %= lx
    x[:, 1] %= ly
    r = np.full(len(x), 0.5 * d)
    if gr.size_spread > 0:
        r *= 1 + rng.uniform(-gr.size_spread, gr.size_spread, len(x))
    return x, r


def _random_fill(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    fl, c, gr = scene.fill, scene.container, scene.grains
    lx, ly = c.box_x_mm * 1e-3, c.box_y_mm * 1e-3
    z0, z1 = fl.z_low_mm * 1e-3, fl.z_high_mm * 1e-3
    rng = np.random.default_rng(fl.seed)
    r0 = 0.5 * scene.d_m
    n = fl.count or int(fl.volume_fraction * lx * ly * (z1 - z0) / (4 / 3 * math.pi * r0**3))
    r = np.full(n, r0)
    if gr.size_spread > 0:
        r *= 1 + rng.uniform(-gr.size_spread, gr.size_spread, n)
    x = kernels.random_fill(r, lx, ly, z0, z1, fl.volume_fraction, fl.seed)
    return x, r


def material(scene: Scene) -> Material:
    g = scene.grains
    return Material(g.density_kg_m3, g.youngs_modulus_pa, g.poisson_ratio, g.restitution, g.friction)


def _insertion(scene: Scene, bed_top_m: float) -> Insertion | None:
    c = scene.container
    if c.hole_diameter_mm <= 0:
        return None
    if c.insert_low_mm is not None:
        lo, hi = c.insert_low_mm * 1e-3, c.insert_high_mm * 1e-3
    else:
        lo, hi = bed_top_m + scene.d_m, bed_top_m + 6 * scene.d_m
    return Insertion(lo, hi, c.insert_speed_m_s, c.insert_every_steps)


def make_engine(scene: Scene, threads: int | None = None, dt_s: float | None = None) -> Engine:
    x, r = initial_grains(scene)
    c = scene.container
    if c.lateral == "cylinder":  # keep the grains inside the wall
        rc = 0.5 * c.cylinder_m
        inside = np.hypot(x[:, 0] - 0.5e-3 * c.box_x_mm, x[:, 1] - 0.5e-3 * c.box_y_mm) < rc - r
        x, r = x[inside], r[inside]
    dt = dt_s if dt_s is not None else scene.resolved_dt()
    skin = scene.run.skin_mm * 1e-3 if scene.run.skin_mm else 0.2 * scene.d_m
    return Engine(
        x, r, material(scene), (c.box_x_mm * 1e-3, c.box_y_mm * 1e-3), dt,
        skin_m=skin, hole_diameter_m=0.0, cylinder_diameter_m=c.cylinder_m, z_sink_m=-c.sink_depth_mm * 1e-3,
        g_m_s2=scene.run.g_m_s2, threads=threads or scene.run.threads, seed=scene.fill.seed,
    )


def _settle_key(scene: Scene, dt: float) -> str:
    import hashlib, json
    data = scene.model_dump(include={"grains": True, "fill": True, "container": {"box_x_mm", "box_y_mm"}, "run": {"settle_s", "skin_mm", "g_m_s2"}})
    data["dt"] = dt
    if scene.container.lateral == "cylinder":
        data["cylinder_diameter_mm"] = scene.container.cylinder_diameter_mm
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def settled_engine(scene: Scene, threads: int | None = None, dt_s: float | None = None, use_cache: bool = True,
                   progress=None):
    """Engine after the settle (hole closed, no drive); the settled state is cached on disk.

    ``progress(t_s, settle_s)`` is called every ~0.05 s of settling. Returns (engine, settle wall
    seconds spent now, settle particle-steps done now)."""
    dt = dt_s if dt_s is not None else scene.base_dt()
    eng = make_engine(scene, threads, dt)
    nsettle = int(round(scene.run.settle_s / dt))
    path = cache_dir() / f"settled-{_settle_key(scene, dt)}.npz"
    if use_cache and path.exists() and nsettle > 0:
        z = np.load(path)
        eng.x[:], eng.v[:], eng.w[:], eng.whist[:] = z["x"], z["v"], z["w"], z["whist"]
        if "chist" in z:
            eng.chist[:] = z["chist"]
        return eng, 0.0, 0
    t0 = time.perf_counter()
    chunk = max(1, int(round(0.05 / dt))) if progress is not None else max(nsettle, 1)
    while eng.step < nsettle:
        eng.run(min(chunk, nsettle - eng.step))
        if progress is not None:
            progress(eng.t, scene.run.settle_s)
    wall = time.perf_counter() - t0
    if use_cache and nsettle > 0:
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, x=eng.x, v=eng.v, w=eng.w, whist=eng.whist, chist=eng.chist)
        os.replace(tmp, path)
    # a fresh engine from the settled state (time restarts at 0)
    return eng, wall, nsettle * len(eng.x)


def restart(eng: Engine, threads: int | None = None, dt_s: float | None = None) -> Engine:
    """A fresh engine (t = 0, no drive, floor closed) from another's grains."""
    e = Engine(eng.x, eng.rad, eng.mat, (eng.lx, eng.ly), dt_s or eng.dt, skin_m=eng.skin, z_sink_m=eng.z_sink,
               cylinder_diameter_m=2.0 * eng.rcyl,
               g_m_s2=eng.g, threads=threads or eng.threads, velocities=eng.v)
    e.w[:] = eng.w
    e.whist[:] = eng.whist
    e.chist[:] = eng.chist
    return e


def packing_fraction(x: np.ndarray, r: np.ndarray, lx: float, ly: float, z0: float, z1: float, rcyl: float = 0.0) -> float:
    """Volume fraction from grain centres in the slab z0 < z < z1 (as the reference counts it);
    inside the cylinder of radius rcyl when there is one."""
    m = (x[:, 2] > z0) & (x[:, 2] < z1)
    area = math.pi * rcyl * rcyl if rcyl > 0 else lx * ly
    return float(np.sum(4.0 / 3.0 * math.pi * r[m] ** 3) / (area * (z1 - z0)))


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
    settle_wall_s: float = 0.0   # 0 when the settled bed came from the cache
    flow_wall_s: float = 0.0
    #: the last outflow before an arch closed the hole (``analysis.clogged_since``); None: it flowed
    clogged_at_s: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def run_scene(scene: Scene, threads: int | None = None, progress=None, use_cache: bool = True, dt_s: float | None = None,
              vibration_frame: str | None = None, keep_engine: bool = False,
              snapshot_dir: str | os.PathLike | None = None, settle_progress=None) -> SceneResult:
    """Fill, settle (cached), open the hole, drive, count until the stopping rule is met.

    ``progress(engine, estimate)`` is called after each ~0.1 s chunk of flow,
    ``settle_progress(t_s, settle_s)`` during a settle that is not cached.

    With ``snapshot_dir`` and ``[observe] snapshots_every_s``, each snapshot is written there as
    it is taken (``write_snapshot``), so a run cut short keeps the ones before the cut."""
    t_wall0 = time.perf_counter()
    dt = dt_s if dt_s is not None else scene.resolved_dt()
    # the settle runs undriven at the scene's base step (shared by all drives of a scene);
    # the flow at dt, a whole fraction of the drive period
    settled, settle_wall, settle_psteps = settled_engine(scene, threads, dt_s if dt_s is not None else scene.base_dt(), use_cache,
                                                         progress=settle_progress)
    t_flow0 = time.perf_counter()
    d = scene.d_m
    lx, ly = settled.lx, settled.ly
    zs = settled.x[:, 2]
    bed_top = float(np.quantile(zs, 0.99))
    phi_settled = packing_fraction(settled.x, settled.rad, lx, ly, 0.25 * bed_top, 0.75 * bed_top, settled.rcyl)
    eng = restart(settled, dt_s=dt)
    c = scene.container
    eng.rhole = 0.5 * c.hole_diameter_mm * 1e-3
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
    obs = _Observers(scene, eng, vib, bed_top, snapshot_sink=sink)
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
        est = analysis.steady_flux(times, counts, 0.0, eng.t, bin_s)
        if progress is not None:
            progress(eng, est)
        if c.hole_diameter_mm > 0:
            clogged_at = analysis.clogged_since(times, eng.t)
            if clogged_at is not None:  # an arch over the hole: nothing more will be counted
                break
        if target is not None and est.counted > 0 and est.relative_error <= target and est.window_s >= 0.3:
            break
    if est is None:
        est = analysis.FluxEstimate(0.0, math.inf, 0.0, 0, 0.0, math.inf, math.inf)
    m = physics.grain_mass_kg(d, scene.grains.density_kg_m3)
    rho_b = phi_settled * scene.grains.density_kg_m3
    bev = physics.beverloo_flux_kg_s(c.hole_diameter_mm * 1e-3, d, rho_b) if c.hole_diameter_mm > 0 else 0.0
    out = SceneResult(
        scene=scene.name, scene_hash=scene.hash(), flux_kg_s=est.rate_per_s * m, flux_err_kg_s=est.stderr_per_s * m,
        rate_grains_s=est.rate_per_s, grains_counted=est.counted, transient_s=est.transient_s, window_s=est.window_s,
        flow_s=eng.t, settle_s=scene.run.settle_s, n_grains=len(eng.x), dt_s=dt, steps=eng.step,
        wall_s=time.perf_counter() - t_wall0, threads=eng.threads, packing_fraction_settled=phi_settled,
        beverloo_kg_s=bev,
        vibration=None if vib is None else dict(frequency_hz=vib.frequency_hz, amplitude_m=vib.amplitude_m,
                                                gamma=vib.gamma, vmax_m_s=vib.vmax_m_s, frame=vib.frame),
        observables=obs.summary(), settle_wall_s=settle_wall, flow_wall_s=time.perf_counter() - t_flow0,
        clogged_at_s=clogged_at,
    )
    if scene.observe.flux:
        # the outflow record itself, so a result can be re-analysed: (step, grains) pairs
        out.observables["outflow_steps"] = [int(k) for k in eng.counter.steps]
        out.observables["outflow_counts"] = [int(c) for c in eng.counter.counts]
    if keep_engine:
        out.engine = eng
    return out


def write_snapshot(path: Path, eng: Engine) -> None:
    """The grains in play (parked outflow excluded) at eng.t, one Parquet file, atomically:
    columns grain, t_s, x_m, y_m, z_m (lab frame: the floor's offset added), radius_m, vx_m_s,
    vy_m_s, vz_m_s."""
    import pandas as pd

    a = eng.active.astype(bool)
    zf = vf = 0.0
    if eng.vib is not None and eng.vib.frame == "vessel":  # the vessel frame moves with the floor
        zf = eng.floor_z_lab(eng.t)
        vf = eng.vib.amplitude_m * eng.vib.omega * math.cos(eng.vib.omega * eng.t)
    x, v = eng.x[a], eng.v[a]
    df = pd.DataFrame({"grain": np.flatnonzero(a).astype(np.int32), "t_s": eng.t, "x_m": x[:, 0], "y_m": x[:, 1],
                       "z_m": x[:, 2] + zf, "radius_m": eng.rad[a], "vx_m_s": v[:, 0], "vy_m_s": v[:, 1],
                       "vz_m_s": v[:, 2] + vf})
    tmp = path.with_name(path.name + ".part")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, path)


def results_dir() -> Path:
    """Scene results by scene hash, shared by ``labflux simulate``, the DEM flux model and
    ``labflux bench dem beverloo``: a scene computed once is never computed again."""
    p = cache_dir() / "results"
    p.mkdir(parents=True, exist_ok=True)
    return p


def result_path(scene: Scene, where: Path | None = None) -> Path:
    return (where or results_dir()) / f"{scene.hash()}.json"


def load_cached_result(scene: Scene, where: Path | None = None) -> dict | None:
    import json

    path = result_path(scene, where)
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):  # a torn or foreign file: compute again
        return None


def store_result(scene: Scene, result: dict, where: Path | None = None) -> Path:
    """Write a result atomically (a crash leaves the old file or none, never half a file)."""
    import json

    path = result_path(scene, where)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result))
    os.replace(tmp, path)
    return path


def result_dict(res: SceneResult) -> dict:
    """A result as stored and printed: everything but the kinetic-energy trace (large)."""
    d = res.to_dict()
    d["observables"] = {k: v for k, v in d["observables"].items() if k != "kinetic_energy_J"}
    return d


class _Observers:
    """What the scene asked to record, sampled every ``every`` steps (nothing if nothing asked)."""

    def __init__(self, scene: Scene, eng: Engine, vib, bed_top: float, snapshot_sink=None):
        o = scene.observe
        self.snapshot_sink = snapshot_sink  # (index, engine) -> None; else kept in memory
        self.scene, self.vib = scene, vib
        self.want_profile = o.packing_profile
        self.want_phase = o.base_contact_phase and vib is not None
        self.want_ke = o.kinetic_energy
        self.snap_every = o.snapshots_every_s
        self.active = self.want_profile or self.want_phase or self.want_ke or self.snap_every > 0
        if vib is not None:
            per = int(round(1.0 / (vib.frequency_hz * eng.dt)))
            self.every = max(1, per // 20)
        else:
            self.every = max(1, int(round(0.005 / eng.dt)))
        self.zedges = np.linspace(0.0, bed_top + 3 * scene.d_m, 41)
        self.profile = np.zeros(40)
        self.nprof = 0
        self.phase_bins = np.zeros(20)
        self.phase_n = np.zeros(20)
        self.ke = []
        self.snaps = []
        self.next_snap = 0.0

    def __call__(self, eng: Engine) -> None:
        a = eng.active.astype(bool)
        zf = eng.floor_state(eng.t)[0]
        if self.want_profile:
            z = eng.x[a, 2] - zf
            vol = 4.0 / 3.0 * math.pi * eng.rad[a] ** 3
            h, _ = np.histogram(z, bins=self.zedges, weights=vol)
            self.profile += h / (eng.lx * eng.ly * np.diff(self.zedges))
            self.nprof += 1
        if self.want_phase:
            ph = (eng.t * self.vib.frequency_hz) % 1.0
            k = min(int(ph * 20), 19)
            touching = np.sum(eng.x[a, 2] - zf < eng.rad[a])
            self.phase_bins[k] += touching
            self.phase_n[k] += 1
        if self.want_ke:
            self.ke.append((eng.t, eng.total_kinetic_energy()))
        self.snapshot(eng)

    def snapshot(self, eng: Engine) -> None:
        if self.snap_every > 0 and eng.t >= self.next_snap - 0.5 * eng.dt:
            if self.snapshot_sink is not None:
                self.snapshot_sink(len(self.snaps), eng)
                self.snaps.append((eng.t, None))
            else:
                self.snaps.append((eng.t, eng.x[eng.active.astype(bool)].copy()))
            self.next_snap += self.snap_every

    def summary(self) -> dict:
        out = {}
        if self.want_profile and self.nprof:
            out["packing_profile"] = {"z_m": (0.5 * (self.zedges[1:] + self.zedges[:-1])).tolist(),
                                      "phi": (self.profile / self.nprof).tolist()}
        if self.want_phase:
            out["base_contacts_by_phase"] = (self.phase_bins / np.maximum(self.phase_n, 1)).tolist()
        if self.want_ke:
            out["kinetic_energy_J"] = self.ke
        if self.snaps:
            out["snapshots"] = len(self.snaps)
            out["snapshot_times_s"] = [float(t) for t, _ in self.snaps]
        return out
