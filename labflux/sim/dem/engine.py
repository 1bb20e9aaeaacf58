"""The DEM engine: grains on a floor with a hole, periodic laterally, optionally shaken.

``Engine`` owns the state and drives the kernels of ``kernels.py``: velocity Verlet, cell
lists with a skin rebuilt when a grain has moved more than half the skin (history kept by
pair), the floor moving in the lab frame or still in the vessel frame with g_eff(t), grains
below the sink plane counted (time and mass) and put back on top, without overlap, at the
next rebuild.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from labflux import physics
from labflux.physics import G_M_S2
from labflux.sim.dem import contact, kernels
from labflux.sim.dem.threads import choose_threads


@dataclass(frozen=True)
class Material:
    density_kg_m3: float = 2500.0
    youngs_modulus_pa: float = 5.0e7
    poisson_ratio: float = 0.3
    restitution: float = 0.9
    friction: float = 0.5

    @property
    def e_eff(self) -> float:
        return contact.effective_modulus(self.youngs_modulus_pa, self.poisson_ratio)

    @property
    def g_eff(self) -> float:
        return contact.effective_shear_modulus(self.youngs_modulus_pa, self.poisson_ratio)

    @property
    def damping_coefficient(self) -> float:
        """−2 √(5/6) β: the dashpot is this × √(S m*)."""
        return -2.0 * math.sqrt(5.0 / 6.0) * contact.beta_from_restitution(self.restitution)


@dataclass(frozen=True)
class Vibration:
    """Floor at z = A sin(ω t): ``frame = "vessel"`` (still floor, g_eff(t)) or ``"floor"``."""

    frequency_hz: float
    amplitude_m: float
    frame: str = "vessel"

    @property
    def omega(self) -> float:
        return physics.angular_frequency_rad_s(self.frequency_hz)

    @property
    def gamma(self) -> float:
        return physics.gamma_from_amplitude(self.frequency_hz, self.amplitude_m)

    @property
    def vmax_m_s(self) -> float:
        return physics.peak_velocity_from_amplitude(self.frequency_hz, self.amplitude_m)


@dataclass(frozen=True)
class Insertion:
    """Where grains that left are put back: random x, y, z in [z_low, z_high], moving down."""

    z_low_m: float
    z_high_m: float
    speed_m_s: float = 0.3
    every_steps: int = 1000


@dataclass
class Counter:
    """Grains that crossed the sink plane: step index and mass of each batch."""

    steps: list = field(default_factory=list)
    counts: list = field(default_factory=list)
    mass_kg: list = field(default_factory=list)


class Engine:
    def __init__(
        self,
        positions: np.ndarray,
        radii: np.ndarray,
        material: Material,
        box_xy_m: tuple[float, float],
        dt_s: float,
        *,
        skin_m: float | None = None,
        hole_diameter_m: float = 0.0,
        cylinder_diameter_m: float = 0.0,
        z_sink_m: float = -math.inf,
        g_m_s2: float = G_M_S2,
        vibration: Vibration | None = None,
        insertion: Insertion | None = None,
        threads: int | None = None,
        seed: int = 1,
        velocities: np.ndarray | None = None,
    ):
        self.x = np.ascontiguousarray(positions, dtype=np.float64).copy()
        n = self.x.shape[0]
        self.rad = np.ascontiguousarray(radii, dtype=np.float64).copy()
        self.mat = material
        self.mass = material.density_kg_m3 * 4.0 / 3.0 * math.pi * self.rad**3
        self.inv_inertia = 1.0 / (0.4 * self.mass * self.rad**2)
        self.lx, self.ly = float(box_xy_m[0]), float(box_xy_m[1])
        self.dt = float(dt_s)
        self.skin = float(skin_m if skin_m is not None else 0.2 * 2.0 * self.rad.min())
        self.rhole = 0.5 * float(hole_diameter_m)
        self.rcyl = 0.5 * float(cylinder_diameter_m)  # 0: periodic box, no lateral wall
        self.z_sink = float(z_sink_m)
        self.g = float(g_m_s2)
        self.vib = vibration
        self.ins = insertion
        self.friction = material.friction > 0.0
        self.rng = np.random.default_rng(seed)
        #: the thread count and why (``threads.choose_threads``: given, or the free cores)
        self.thread_choice = choose_threads(threads, limit=numba.config.NUMBA_NUM_THREADS)
        self.threads = self.thread_choice.threads
        numba.set_num_threads(self.threads)
        self.v = np.zeros((n, 3)) if velocities is None else np.array(velocities, dtype=np.float64)
        self.w = np.zeros((n, 3))
        # force and torque at the full step where run() stopped or observed (kernels.advance
        # keeps them in registers between the two kicks of the other steps)
        self.f = np.zeros((n, 3))
        self.tq = np.zeros((n, 3))
        self.whist = np.zeros((n, 3))
        self.chist = np.zeros((n, 3))
        self.active = np.ones(n, np.uint8)
        self.thread_out = np.zeros((self.threads, 5))
        self.maxn = 16  # width of the rows the list is built in (kernels.build_neighbours)
        # half list in compressed rows, in two parts (kernels.compress_neighbours): the pairs in
        # contact at the rebuild (hot: row i's partners are nbr[first[i]:first[i + 1]]), then the
        # others (cold: nbr[firstc[i]:firstc[i + 1]], from hot_end on); nn[i] partners in all.
        # pair_i[k] is the row of pair k; rinc[rfirst[i]:rfirst[i + 1]] are the pairs where grain i
        # is the partner, hot ones before rcold[i] (kernels.incidence).
        self.first = np.zeros(n + 1, np.int64)
        self.firstc = np.zeros(n + 1, np.int64)
        self.hot_end = 0
        self.cold_dirty = np.zeros(0, np.uint8)  # a group of cold pairs computed at the last step
        self.nbr = np.zeros(0, np.int32)
        self.pair_i = np.zeros(0, np.int32)
        self.rfirst = np.zeros(n + 1, np.int64)
        self.rcold = np.zeros(n, np.int64)
        self.cold_grain = np.zeros(n, np.uint8)  # grains with a cold pair computed this step
        self.rinc = np.zeros(0, np.int32)
        self.nn = np.zeros(n, np.int32)
        # tangential displacement of each pair, one row a component: hist[:, k]
        self.hist = np.zeros((3, 0)) if self.friction else np.zeros((3, 1))
        # the pair pass's output (kernels.pair_forces): force in rows 0:3, n × F_t in 3:6
        self.pf = np.zeros((6 if self.friction else 3, 0))
        self.x0 = self.x.copy()
        self.step = 0
        self.t = 0.0
        self.rebuilds = 0
        self.counter = Counter()
        self.kinetic_energy = 0.0
        self.max_floor_overlap = 0.0
        self.max_pair_overlap = 0.0
        self._started = False
        if self.vib is not None and self.vib.frame == "floor":
            # grains at rest relative to the floor, which moves up at A ω at t = 0
            self.v[:, 2] += self.vib.vmax_m_s

    # -- the drive ---------------------------------------------------------------------
    def floor_state(self, t: float) -> tuple[float, float, float]:
        """(floor z, floor vz, gravity along z) at time t in the frame the engine runs in."""
        if self.vib is None:
            return 0.0, 0.0, -self.g
        if self.vib.frame == "floor":
            return self.floor_z_lab(t), self.floor_vz_lab(t), -self.g
        a, om = self.vib.amplitude_m, self.vib.omega
        return 0.0, 0.0, -self.g + a * om * om * math.sin(om * t)

    def floor_z_lab(self, t: float) -> float:
        """The floor's height A sin(ω t) in the lab frame (0 undriven)."""
        return 0.0 if self.vib is None else self.vib.amplitude_m * math.sin(self.vib.omega * t)

    def floor_vz_lab(self, t: float) -> float:
        """The floor's velocity A ω cos(ω t) in the lab frame (0 undriven)."""
        if self.vib is None:
            return 0.0
        a, om = self.vib.amplitude_m, self.vib.omega
        return a * om * math.cos(om * t)

    # -- neighbour lists ---------------------------------------------------------------
    def rebuild(self) -> None:
        if self.ins is not None:
            self._reinsert()
        act = self.active.astype(bool)
        cell = 2.0 * self.rad.max() + self.skin
        ncx = max(3, int(self.lx / cell))
        ncy = max(3, int(self.ly / cell))
        if act.any():
            z = self.x[act, 2]
            zlo, zhi = float(z.min()), float(z.max())
        else:
            zlo, zhi = 0.0, cell
        ncz = max(1, int((zhi - zlo) / cell) + 1)
        cell_start = np.zeros(ncx * ncy * ncz + 1, np.int64)
        cell_items = np.zeros(self.x.shape[0], np.int64)
        cid = kernels.bin_grains(
            self.x, self.active, self.lx, self.ly, zlo, cell, ncx, ncy, ncz, cell_start, cell_items
        )
        while True:
            rows = np.empty((self.x.shape[0], self.maxn), np.int32)
            nn = np.zeros(self.x.shape[0], np.int32)
            longest = kernels.build_neighbours(
                self.x,
                self.rad,
                cid,
                self.lx,
                self.ly,
                ncx,
                ncy,
                ncz,
                cell_start,
                cell_items,
                self.skin,
                rows,
                nn,
            )
            if longest <= self.maxn:
                break
            self.maxn = int(longest) + 4
        self.first, self.firstc, self.nbr, self.pair_i, self.hist, self.hot_end = kernels.compress_neighbours(
            rows, nn, self.x, self.rad, self.lx, self.ly, self.first, self.firstc, self.nbr, self.hist, self.friction
        )
        ncold = self.nbr.shape[0] - self.hot_end
        # every cold group is computed at the next step: a history copied from the old list is zeroed there
        self.cold_dirty = np.ones(-(-ncold // kernels.COLD_GROUP), np.uint8)
        self.rfirst, self.rcold, self.rinc = kernels.incidence(self.nbr, self.hot_end, self.x.shape[0])
        self.pf = np.zeros((self.pf.shape[0], self.nbr.shape[0]))  # a cold pair not yet computed has no force
        self.nn = nn
        self.x0[:] = self.x
        self.rebuilds += 1

    def _reinsert(self) -> None:
        waiting = np.flatnonzero(self.active == 0)
        if waiting.size == 0:
            return
        ins = self.ins
        assert ins is not None, "grains wait for reinsertion only where the scene has a hole"
        zf = self.floor_z_lab(self.t) if (self.vib is not None and self.vib.frame == "floor") else 0.0
        _, vzf, _ = self.floor_state(self.t)
        for i in waiting:
            r = self.rad[i]
            for _ in range(50):
                p = np.array(
                    [
                        self.rng.uniform(0.0, self.lx),
                        self.rng.uniform(0.0, self.ly),
                        zf + self.rng.uniform(ins.z_low_m + r, max(ins.z_high_m - r, ins.z_low_m + r)),
                    ]
                )
                if self.rcyl > 0.0 and math.hypot(p[0] - 0.5 * self.lx, p[1] - 0.5 * self.ly) > self.rcyl - r:
                    continue
                if not kernels.overlaps_any(p, r, self.x, self.rad, self.active, self.lx, self.ly, 0.0):
                    self.x[i] = p
                    self.v[i] = (0.0, 0.0, vzf - ins.speed_m_s)
                    self.w[i] = 0.0
                    self.f[i] = 0.0
                    self.f[i, 2] = -self.mass[i] * self.g
                    self.tq[i] = 0.0
                    self.whist[i] = 0.0
                    self.chist[i] = 0.0
                    self.active[i] = 1
                    break

    # -- time stepping -----------------------------------------------------------------
    def _step(self, start: bool, t: float) -> None:
        """Pair forces at t, the second half kick, and with ``start`` the next first half kick
        and drift (``kernels.pair_forces``, then ``kernels.advance``)."""
        zf, vzf, gz = self.floor_state(t)
        m = self.mat
        cdamp = m.damping_coefficient
        kernels.pair_forces(
            self.x,
            self.v,
            self.w,
            self.rad,
            self.mass,
            self.pair_i,
            self.nbr,
            self.hist,
            self.pf,
            self.hot_end,
            self.cold_dirty,
            self.cold_grain,
            self.lx,
            self.ly,
            m.e_eff,
            m.g_eff,
            cdamp,
            m.friction,
            self.dt,
            self.friction,
            self.threads,
        )
        kernels.advance(
            start,
            self.x,
            self.v,
            self.w,
            self.f,
            self.tq,
            self.rad,
            self.mass,
            self.inv_inertia,
            self.active,
            self.whist,
            self.chist,
            self.x0,
            self.first,
            self.firstc,
            self.rfirst,
            self.rcold,
            self.rinc,
            self.pf,
            self.cold_grain,
            self.dt,
            gz,
            zf,
            vzf,
            0.5 * self.lx,
            0.5 * self.ly,
            self.rhole,
            self.rcyl,
            m.e_eff,
            m.g_eff,
            cdamp,
            m.friction,
            self.friction,
            self.lx,
            self.ly,
            self.z_sink,
            self.thread_out,
        )

    def _start_pass(self) -> None:
        kernels.start_pass(
            self.x,
            self.v,
            self.w,
            self.f,
            self.tq,
            self.mass,
            self.inv_inertia,
            self.active,
            self.x0,
            self.dt,
            self.friction,
            self.lx,
            self.ly,
            self.z_sink,
            self.thread_out,
        )

    def _start(self) -> None:
        """Forces at t = 0 so the first half kick has them."""
        self.rebuild()
        self._step(False, self.t)
        # finish() kicked v by dt/2 with f(0); undo that so v stays v(0)
        self.v -= 0.5 * self.dt * self.f / self.mass[:, None]
        if self.friction:
            self.w -= 0.5 * self.dt * self.tq * self.inv_inertia[:, None]
        self._started = True

    def run(self, nsteps: int, observe=None, observe_every: int = 0) -> None:
        """Advance ``nsteps`` steps; ``observe(engine)`` is called every ``observe_every`` steps."""
        if nsteps <= 0:
            return
        if not self._started:
            self._start()
        half_skin2 = (0.5 * self.skin) ** 2
        tout = self.thread_out
        ins_every = self.ins.every_steps if self.ins is not None else 0
        self._start_pass()
        for k in range(nsteps):
            self.step += 1
            self.t = self.step * self.dt
            nexit = tout[:, 2].sum()
            if nexit > 0:
                self.counter.steps.append(self.step)
                self.counter.counts.append(int(nexit))
            if tout[:, 1].max() > half_skin2 or (
                ins_every and self.step % ins_every == 0 and nexit + self.n_waiting > 0
            ):
                self.rebuild()
            last = k == nsteps - 1
            obs = observe is not None and observe_every and self.step % observe_every == 0
            self._step(not (last or obs), self.t)
            self.kinetic_energy = float(tout[:, 0].sum())
            ov = float(tout[:, 3].max())
            if ov > self.max_floor_overlap:
                self.max_floor_overlap = ov
            if obs:
                observe(self)  # sees x(t), v(t) at the full step
                if not last:
                    self._start_pass()
        # last pass was finish only: state is x(t), v(t)

    @property
    def n_waiting(self) -> int:
        return int((self.active == 0).sum())

    # -- observables -------------------------------------------------------------------
    def total_kinetic_energy(self) -> float:
        """Translational + rotational kinetic energy of the active grains (at a full step)."""
        a = self.active.astype(bool)
        ke = 0.5 * np.sum(self.mass[a, None] * self.v[a] ** 2)
        if self.friction:
            ke += 0.5 * np.sum(self.w[a] ** 2 / self.inv_inertia[a, None])
        return float(ke)

    def potential_energy(self) -> float:
        """Gravity (lab-frame g, floor still) plus Hertz elastic energy (8/15) E* √R* δ^{5/2}."""
        a = self.active.astype(bool)
        e = self.mat.e_eff
        pe = float(np.sum(self.mass[a] * self.g * self.x[a, 2]))
        pe += _hertz_energy(self.x, self.rad, self.pair_i, self.nbr, self.lx, self.ly, e)
        zf = self.floor_state(self.t)[0]
        dz = np.abs(self.x[a, 2] - zf)
        ov = np.maximum(self.rad[a] - dz, 0.0)
        pe += float(np.sum(8.0 / 15.0 * e * np.sqrt(self.rad[a]) * ov**2.5))
        return pe

    def pair_overlaps(self) -> np.ndarray:
        return _pair_overlaps(self.x, self.rad, self.pair_i, self.nbr, self.lx, self.ly)

    def counted(self) -> tuple[np.ndarray, np.ndarray]:
        """(times [s], cumulative grains) of the outflow events."""
        s = np.asarray(self.counter.steps, float) * self.dt
        c = np.cumsum(np.asarray(self.counter.counts, float))
        return s, c


@numba.njit(cache=True, inline="always")
def _pair_distance(x, i, j, lx, ly):
    """Centre distance of grains i and j, periodic in x and y."""
    d0 = kernels.min_image(x[i, 0] - x[j, 0], lx)
    d1 = kernels.min_image(x[i, 1] - x[j, 1], ly)
    d2 = x[i, 2] - x[j, 2]
    return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


@numba.njit(cache=True)
def _hertz_energy(x, rad, pair_i, nbr, lx, ly, e_eff):
    tot = 0.0
    for k in range(nbr.shape[0]):
        i = pair_i[k]
        j = nbr[k]
        r = _pair_distance(x, i, j, lx, ly)
        dl = rad[i] + rad[j] - r
        if dl > 0.0:
            reff = rad[i] * rad[j] / (rad[i] + rad[j])
            tot += 8.0 / 15.0 * e_eff * math.sqrt(reff) * dl**2.5
    return tot


@numba.njit(cache=True)
def _pair_overlaps(x, rad, pair_i, nbr, lx, ly):
    """Each grain's largest overlap with a partner of its row, over the pair's r_i + r_j."""
    out = np.zeros(x.shape[0])
    for k in range(nbr.shape[0]):
        i = pair_i[k]
        j = nbr[k]
        r = _pair_distance(x, i, j, lx, ly)
        dl = (rad[i] + rad[j] - r) / (rad[i] + rad[j])
        if dl > out[i]:
            out[i] = dl
    return out
