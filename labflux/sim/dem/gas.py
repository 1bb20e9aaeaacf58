"""A gas of grains in a periodic box: the undamped test bed of the DEM's energy checks."""

from __future__ import annotations

import numpy as np

from labflux.sim.dem.engine import Engine, Material


def gas_engine(
    dt=1e-5, n_side=6, layers=6, restitution=1.0, friction=0.0, threads=None, d=2e-3, seed=5, speed=0.3, E=5e7
):
    """A jittered lattice of n_side² × layers grains with random velocities, on the floor of a
    periodic box: the gas of the energy checks (``labflux bench dem stress`` and
    tests/test_dem_engine.py)."""
    a = 1.6 * d
    L = n_side * a
    g = np.stack(
        np.meshgrid(np.arange(n_side) * a, np.arange(n_side) * a, d + np.arange(layers) * a, indexing="ij"), -1
    )
    x = g.reshape(-1, 3) + 0.25 * d * np.random.default_rng(seed).uniform(-1, 1, (n_side * n_side * layers, 3))
    x[:, 0] %= L
    x[:, 1] %= L
    x[:, 2] = np.maximum(x[:, 2], 0.6 * d)
    v = np.random.default_rng(seed + 1).normal(0.0, speed, x.shape)
    mat = Material(youngs_modulus_pa=E, restitution=restitution, friction=friction)
    return Engine(x, np.full(len(x), d / 2), mat, (L, L), dt, velocities=v, threads=threads)
