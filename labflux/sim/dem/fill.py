"""The grains before the settle: where they start (lattice or random fill) and the engine that
holds them, hole closed."""

from __future__ import annotations

import math

import numpy as np

from labflux.sim.dem import kernels
from labflux.sim.dem.engine import Engine, Material
from labflux.sim.dem.scene import Scene


def initial_grains(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Jittered simple-cubic lattice: sites (i a, j a, k a) with z in [z_low, z_high]."""
    fl, c, gr = scene.fill, scene.container, scene.grains
    d = scene.d_m
    if fl.method == "random":
        return _random_fill(scene)
    a = scene.lattice_spacing_m()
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
        x,
        r,
        material(scene),
        (c.box_x_mm * 1e-3, c.box_y_mm * 1e-3),
        dt,
        skin_m=skin,
        hole_diameter_m=0.0,
        cylinder_diameter_m=c.cylinder_m,
        z_sink_m=-c.sink_depth_mm * 1e-3,
        g_m_s2=scene.run.g_m_s2,
        threads=threads or scene.run.threads,
        seed=scene.fill.seed,
    )
