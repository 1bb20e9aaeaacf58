"""Two-body verification of the contact law against the closed forms of reference dem.md."""

import math

import numpy as np
import pytest

from conftest import DEM_HANG_S
from labflux.sim.dem import contact
from labflux.sim.dem.engine import Engine, Material

pytestmark = pytest.mark.timeout(DEM_HANG_S)

R = 1.0e-3  # 2 mm grains
V0 = 0.3


def _collide(restitution, friction=0.0, steps_per_contact=100, wall=False):
    mat = Material(restitution=restitution, friction=friction)
    m = mat.density_kg_m3 * 4 / 3 * math.pi * R**3
    if wall:
        meff, reff = m, R
    else:
        meff, reff = m / 2, R / 2
    t_h = contact.hertz_contact_time_s(meff, reff, mat.e_eff, V0)
    dt = t_h / steps_per_contact
    gap = 1e-6
    if wall:
        x = np.array([[5e-3, 5e-3, R + gap]])
        v = np.array([[0.0, 0.0, -V0]])
    else:
        x = np.array([[5e-3, 5e-3, 5e-3], [5e-3, 5e-3, 5e-3 + 2 * R + gap]])
        v = np.array([[0.0, 0.0, V0 / 2], [0.0, 0.0, -V0 / 2]])
    eng = Engine(x, np.full(len(x), R), mat, (10e-3, 10e-3), dt, g_m_s2=0.0, velocities=v, threads=1)
    touching = []

    def obs(e):
        if wall:
            touching.append(e.x[0, 2] < R)
        else:
            touching.append(np.linalg.norm(e.x[1] - e.x[0]) < 2 * R)

    nsteps = int(3 * steps_per_contact)
    eng.run(nsteps, observe=obs, observe_every=1)
    vrel = eng.v[0, 2] if wall else eng.v[1, 2] - eng.v[0, 2]
    return vrel / V0, sum(touching) * dt, t_h


# Glass beads: e = 0.9-0.97. The LIGGGHTS closed form, with the force kept repulsive, holds
# within 1 % for e >= 0.8 (measured: 0.718 at e = 0.7, 0.549 at e = 0.5; see docs/dem.md).
@pytest.mark.parametrize("e", [0.97, 0.9, 0.8])
def test_pair_impact_restitution_within_1_percent(e):
    e_out, _, _ = _collide(e)
    assert e_out == pytest.approx(e, rel=0.01)


@pytest.mark.parametrize("e", [0.97, 0.9, 0.85])
def test_floor_impact_restitution_within_1_percent(e):
    e_out, _, _ = _collide(e, wall=True)
    assert e_out == pytest.approx(e, rel=0.01)


@pytest.mark.parametrize("wall", [False, True])
def test_undamped_contact_lasts_the_hertz_time(wall):
    e_out, t_contact, t_h = _collide(1.0, wall=wall)
    assert e_out == pytest.approx(1.0, rel=1e-3)
    assert t_contact == pytest.approx(t_h, rel=0.02)


def test_no_attractive_force_at_the_end_of_a_damped_contact():
    # strong damping: the dashpot alone would pull the spheres together while they separate
    mat = Material(restitution=0.1, friction=0.0)
    m = mat.density_kg_m3 * 4 / 3 * math.pi * R**3
    t_h = contact.hertz_contact_time_s(m / 2, R / 2, mat.e_eff, V0)
    x = np.array([[5e-3, 5e-3, 5e-3], [5e-3, 5e-3, 5e-3 + 2 * R + 1e-6]])
    v = np.array([[0.0, 0.0, V0 / 2], [0.0, 0.0, -V0 / 2]])
    eng = Engine(x, np.full(2, R), mat, (10e-3, 10e-3), t_h / 100, g_m_s2=0.0, velocities=v, threads=1)
    fz = []
    eng.run(400, observe=lambda e: fz.append(e.f[1, 2]), observe_every=1)
    assert min(fz) >= 0.0  # the upper sphere is never pulled down
    assert eng.v[1, 2] - eng.v[0, 2] > 0.0  # and they do separate


def test_dt_rule_refuses_what_it_cannot_resolve():
    ts = contact.time_scales(0.5e-3, 2500.0, 5e7, 0.3, 0.4)
    # the LIGGGHTS bed scene's dt (26 % of t_R) is accepted
    contact.check_dt(5e-6, ts)
    from labflux.errors import UserError

    with pytest.raises(UserError, match="Rayleigh"):
        contact.check_dt(0.5 * ts.rayleigh_s, ts)
    assert ts.default_dt_s() < ts.limit_dt_s()


def test_cylinder_wall_impact_restitution_and_containment():
    # a grain thrown sideways at a vertical wall of radius 6 mm (no gravity) bounces back with e
    mat = Material(restitution=0.9, friction=0.0)
    rc = 6e-3
    x = np.array([[10e-3 + rc - R - 1e-6, 10e-3, 5e-3]])
    v = np.array([[V0, 0.0, 0.0]])
    m = mat.density_kg_m3 * 4 / 3 * math.pi * R**3
    t_h = contact.hertz_contact_time_s(m, R, mat.e_eff, V0)
    eng = Engine(x, np.full(1, R), mat, (20e-3, 20e-3), t_h / 100, g_m_s2=0.0, velocities=v, threads=1,
                 cylinder_diameter_m=2 * rc)
    eng.run(300)
    assert -eng.v[0, 0] / V0 == pytest.approx(0.9, rel=0.01)
    assert np.hypot(eng.x[0, 0] - 10e-3, eng.x[0, 1] - 10e-3) < rc
