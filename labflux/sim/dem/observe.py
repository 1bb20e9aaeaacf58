"""What a scene records while it flows: packing, base contacts by phase, kinetic energy,
snapshots (to Parquet as they are taken), and the packing fraction of a bed."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from labflux.sim.dem.engine import Engine
from labflux.sim.dem.scene import Scene


def packing_fraction(
    x: np.ndarray, r: np.ndarray, lx: float, ly: float, z0: float, z1: float, rcyl: float = 0.0
) -> float:
    """Volume fraction from grain centres in the slab z0 < z < z1 (as the reference counts it);
    inside the cylinder of radius rcyl when there is one."""
    m = (x[:, 2] > z0) & (x[:, 2] < z1)
    area = math.pi * rcyl * rcyl if rcyl > 0 else lx * ly
    return float(np.sum(4.0 / 3.0 * math.pi * r[m] ** 3) / (area * (z1 - z0)))


def write_snapshot(path: Path, eng: Engine) -> None:
    """The grains in play (parked outflow excluded) at eng.t, one Parquet file, atomically:
    columns grain, t_s, x_m, y_m, z_m (lab frame: the floor's offset added), radius_m, vx_m_s,
    vy_m_s, vz_m_s."""
    import pandas as pd  # heavy: only for a run that asks for snapshots, not on every scene worker

    a = eng.active.astype(bool)
    zf = vf = 0.0
    if eng.vib is not None and eng.vib.frame == "vessel":  # the vessel frame moves with the floor
        zf = eng.floor_z_lab(eng.t)
        vf = eng.floor_vz_lab(eng.t)
    x, v = eng.x[a], eng.v[a]
    df = pd.DataFrame(
        {
            "grain": np.flatnonzero(a).astype(np.int32),
            "t_s": eng.t,
            "x_m": x[:, 0],
            "y_m": x[:, 1],
            "z_m": x[:, 2] + zf,
            "radius_m": eng.rad[a],
            "vx_m_s": v[:, 0],
            "vy_m_s": v[:, 1],
            "vz_m_s": v[:, 2] + vf,
        }
    )
    tmp = path.with_name(path.name + ".part")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, path)


class Observers:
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
        self.ke: list[tuple[float, float]] = []  #: (t, kinetic energy)
        self.snaps: list[tuple[float, np.ndarray | None]] = []  #: (t, positions; None when sunk to snapshot_sink)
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
        out: dict[str, object] = {}
        if self.want_profile and self.nprof:
            out["packing_profile"] = {
                "z_m": (0.5 * (self.zedges[1:] + self.zedges[:-1])).tolist(),
                "phi": (self.profile / self.nprof).tolist(),
            }
        if self.want_phase:
            out["base_contacts_by_phase"] = (self.phase_bins / np.maximum(self.phase_n, 1)).tolist()
        if self.want_ke:
            out["kinetic_energy_J"] = self.ke
        if self.snaps:
            out["snapshots"] = len(self.snaps)
            out["snapshot_times_s"] = [float(t) for t, _ in self.snaps]
        return out
