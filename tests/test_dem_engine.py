"""Many-body behaviour of the engine: energy, packing, history across rebuilds, frames."""

import math

import numpy as np
import pytest

from conftest import DEM_HANG_S
from labflux.sim.dem import observe, runner
from labflux.sim.dem.engine import Engine, Vibration
from labflux.sim.dem.gas import gas_engine
from labflux.sim.dem.scene import parse_scene

D = 2.0e-3


def _gas(**kw):
    return gas_engine(**{"dt": 1e-5, "threads": None, "seed": 3, **kw})  # None: the default count


@pytest.mark.timeout(DEM_HANG_S)
def test_undamped_frictionless_energy_conserved_over_1e4_steps():
    eng = _gas()
    e0 = eng.total_kinetic_energy() + eng.potential_energy()
    energies = []
    for _ in range(20):
        eng.run(500)
        energies.append(eng.total_kinetic_energy() + eng.potential_energy())
    assert eng.step == 10_000
    assert eng.rebuilds > 5  # grains did move through the lists
    drift = max(abs(e - e0) for e in energies) / e0
    assert drift < 1e-3


@pytest.mark.timeout(DEM_HANG_S)
def test_damping_does_dissipate():
    eng = _gas(restitution=0.5)
    e0 = eng.total_kinetic_energy() + eng.potential_energy()
    eng.run(3000)
    assert eng.total_kinetic_energy() + eng.potential_energy() < 0.98 * e0


@pytest.mark.timeout(DEM_HANG_S)
def test_frictionless_scene_never_rotates():
    eng = _gas(restitution=0.8, friction=0.0)
    eng.run(2000)
    assert not eng.friction and np.all(eng.w == 0.0)
    fr = _gas(restitution=0.8, friction=0.5)
    fr.run(2000)
    assert np.abs(fr.w).max() > 0.0


@pytest.mark.timeout(DEM_HANG_S)
def test_contact_history_survives_neighbour_rebuilds():
    """Rebuilding the lists every few steps changes nothing; dropping the history would."""
    a = _gas(restitution=0.6, friction=0.5, threads=1, speed=0.02)
    b = _gas(restitution=0.6, friction=0.5, threads=1, speed=0.02)
    a.run(8000)
    b.run(8000)
    forced = 0
    for _ in range(30):
        a.run(10)
        b.rebuild()
        forced += 1
        b.run(10)
    sticking = np.count_nonzero(np.abs(a.hist).sum(axis=0))  # hist[:, k]: one column a pair
    assert sticking > 50  # frictional contacts with a tangential spring loaded
    assert forced == 30 and b.rebuilds > a.rebuilds
    assert np.abs(a.x - b.x).max() < 1e-6 * D
    # the same with the history wiped at each rebuild ends elsewhere
    c = _gas(restitution=0.6, friction=0.5, threads=1, speed=0.02)
    c.run(8000)
    for _ in range(30):
        c.run(10)
        c.hist[:] = 0.0
        c.whist[:] = 0.0
        c.rebuild()
    assert np.abs(a.x - c.x).max() > 1e-4 * D



@pytest.mark.timeout(DEM_HANG_S)
def test_two_threads_follow_one_thread():
    """Each pair is computed alone and each grain sums its pairs in one fixed order whatever
    the thread count (kernels.pair_forces, kernels.advance): with 2 threads the trajectory,
    forces and torques are the 1-thread ones exactly."""
    one = _gas(restitution=0.6, friction=0.5, threads=1, speed=0.02)
    two = _gas(restitution=0.6, friction=0.5, threads=2, speed=0.02)
    seen = {1: [], 2: []}
    one.run(3000, observe=lambda e: seen[1].append((e.f.copy(), e.tq.copy())), observe_every=500)
    two.run(3000, observe=lambda e: seen[2].append((e.f.copy(), e.tq.copy())), observe_every=500)
    assert one.rebuilds > 1 and np.abs(one.w).max() > 0.0
    assert np.abs(one.f).max() > 0.0 and len(seen[1]) == len(seen[2]) == 6
    assert np.array_equal(one.x, two.x) and np.array_equal(one.v, two.v) and np.array_equal(one.w, two.w)
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(seen[1], seen[2]))


def _approaching_pair(**kw):
    """Two grains of 1 mm, 0.2 mm apart and closing at 0.6 m/s, no gravity, skin 0.5 mm: in the
    list, but apart, when it is built (a cold pair), and in contact 330 steps later, before any
    grain has moved the half skin that would rebuild the list."""
    from labflux.sim.dem.engine import Material

    x = np.array([[0.004, 0.005, 0.01], [0.0052, 0.005, 0.01]])
    v = np.array([[0.3, 0.0, 0.0], [-0.3, 0.0, 0.0]])
    return Engine(x, np.full(2, 0.0005), Material(restitution=0.9, friction=0.5), (0.01, 0.01), 1e-6, skin_m=5e-4,
                  g_m_s2=0.0, velocities=v, threads=1, **kw)


@pytest.mark.timeout(DEM_HANG_S)
def test_a_pair_apart_at_the_rebuild_still_collides_as_one_listed_in_contact():
    """The list's cold part (pairs apart at the rebuild) is only tested for overlap until one of
    a group touches: the collision must be the one a list rebuilt at every step gives, where
    the pair is in the hot part from its first contact."""
    cold = _approaching_pair()
    cold.run(1)
    assert cold.hot_end == 0 and len(cold.nbr) == 1  # listed, apart
    cold.run(1200)
    assert cold.rebuilds == 1  # no rebuild: the contact was found in the cold part
    hot = _approaching_pair()
    for _ in range(1201):
        hot.run(1)
        hot.rebuild()
    assert hot.hot_end == 0 and hot.rebuilds > 1000
    e_out = (cold.v[1, 0] - cold.v[0, 0]) / 0.6
    assert 0.88 < e_out < 0.92  # restitution 0.9: the grains did collide
    assert np.abs(cold.v - hot.v).max() < 1e-9 and np.abs(cold.x - hot.x).max() < 1e-12
    # and apart again, the cold pair's history is zero
    assert not cold.hist.any()


def _bed_scene(**run):
    return parse_scene({
        "name": "test-bed",
        "grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7, "restitution": 0.9, "friction": 0.3},
        "container": {"box_x_mm": 16.0, "box_y_mm": 16.0},
        "fill": {"method": "random", "z_low_mm": 1.0, "z_high_mm": 60.0, "count": 900, "seed": 11},
        "run": {"dt_s": 1e-5, "settle_s": 0.2, **run},
    })


@pytest.fixture(scope="module")
def settled_bed():
    eng, _, _ = runner.settled_engine(_bed_scene(), threads=2, use_cache=False)
    return eng


@pytest.mark.timeout(DEM_HANG_S)
def test_poured_bed_settles_to_random_packing(settled_bed):
    eng = settled_bed
    assert eng.total_kinetic_energy() < 1e-3 * eng.mass.sum() * 9.81 * D  # at rest
    top = np.quantile(eng.x[:, 2], 0.98)
    phi = observe.packing_fraction(eng.x, eng.rad, eng.lx, eng.ly, 3 * D, top - 3 * D)
    assert 0.58 <= phi <= 0.64
    assert eng.max_floor_overlap < 0.01 * D


def _shaken_bed(base, frame, gamma=3.0, f=60.0):
    a = gamma * 9.81 / (2 * math.pi * f) ** 2
    period = 1.0 / f
    dt = period / int(math.ceil(period / 1e-5))
    eng = Engine(base.x, base.rad, base.mat, (base.lx, base.ly), dt, velocities=base.v, threads=2,
                 vibration=Vibration(f, a, frame))
    eng.w[:] = base.w
    steps = int(round(period / dt))
    heights = []

    def obs(e):
        heights.append(np.mean(e.x[:, 2]) - e.floor_state(e.t)[0])

    eng.run(2 * steps)  # let it reach the periodic state
    per_cycle = []
    for _ in range(5):
        heights.clear()
        eng.run(steps, observe=obs, observe_every=max(1, steps // 25))
        per_cycle.append(np.mean(heights))
    return np.array(per_cycle), a


@pytest.mark.timeout(DEM_HANG_S)
def test_vessel_frame_and_moving_floor_agree(settled_bed):
    rest = np.mean(settled_bed.x[:, 2])
    hv, a = _shaken_bed(settled_bed, "vessel")
    hf, _ = _shaken_bed(settled_bed, "floor")
    # the drive lifts the bed off its rest height (so the comparison is not trivial) ...
    assert hv.mean() - rest > 0.05 * a
    # ... by the same amount in both frames
    err = math.hypot(hv.std(ddof=1), hf.std(ddof=1)) / math.sqrt(len(hv))
    assert abs(hv.mean() - hf.mean()) < max(3 * err, 0.02 * a)
