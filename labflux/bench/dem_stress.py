"""Stress runs: dt up to the refusal limit, violent and gentle drives, a long run.

Each case reports the energy drift (undamped cases) or the largest overlap and any NaN.
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np

from labflux import physics
from labflux.errors import UserError
from labflux.flux_model import FlowState
from labflux.sim.dem import contact
from labflux.sim.dem.engine import Engine, Material, Vibration
from labflux.sim.dem.gas import gas_engine
from labflux.sim.dem.parameters import DemParameters
from labflux.sim.dem.runner import settled_engine
from labflux.sim.dem.scene import parse_scene
from labflux.sim.dem.state_scene import softened_modulus


def _impact_restitution(dt, e=0.9, v0=0.6, r=1e-3):
    mat = Material(restitution=e, friction=0.0)
    x = np.array([[5e-3, 5e-3, 5e-3], [5e-3, 5e-3, 5e-3 + 2 * r + 1e-7]])
    v = np.array([[0, 0, v0 / 2], [0, 0, -v0 / 2]])
    eng = Engine(x, np.full(2, r), mat, (10e-3, 10e-3), dt, g_m_s2=0.0, velocities=v, threads=1)
    m = mat.density_kg_m3 * 4 / 3 * math.pi * r**3
    th = contact.hertz_contact_time_s(m / 2, r / 2, mat.e_eff, v0)
    eng.run(int(3 * th / dt) + 10)
    return (eng.v[1, 2] - eng.v[0, 2]) / v0


def _bed(n=900, box_mm=16.0, E=5e7, d=2e-3, threads=None, dt=None):
    data: dict = {
        "name": "stress-bed",
        "grains": {"diameter_mm": d * 1e3, "youngs_modulus_pa": E, "friction": 0.5},
        "container": {"box_x_mm": box_mm, "box_y_mm": box_mm},
        "fill": {"method": "random", "z_low_mm": 1.0, "z_high_mm": 80.0, "count": n, "seed": 2},
        "run": {"settle_s": 0.2},
    }
    if dt:
        data["run"]["dt_s"] = dt
    sc = parse_scene(data)
    eng, _, _ = settled_engine(sc, threads, sc.resolved_dt())
    return eng, sc


def _shake(base, f, gamma, cycles, threads):
    a = physics.amplitude_m(f, gamma)
    period = 1.0 / f
    dt = period / math.ceil(period / base.dt)
    eng = Engine(
        base.x,
        base.rad,
        base.mat,
        (base.lx, base.ly),
        dt,
        velocities=base.v,
        threads=threads,
        vibration=Vibration(f, a, "vessel"),
    )
    eng.w[:] = base.w
    maxov = [0.0]
    ke = []

    def obs(e):
        ov = e.pair_overlaps()
        maxov[0] = max(maxov[0], float(ov.max()) if ov.size else 0.0)
        ke.append(e.total_kinetic_energy())

    steps = int(round(cycles * period / dt))
    eng.run(steps, observe=obs, observe_every=max(1, int(round(period / dt)) // 20))
    nan = not np.isfinite(eng.x).all() or not np.isfinite(eng.v).all()
    lift = float(np.mean(eng.x[:, 2]) - np.mean(base.x[:, 2]))
    return dict(
        f_hz=f,
        gamma=gamma,
        amplitude_m=a,
        dt_s=dt,
        steps=steps,
        cycles=cycles,
        max_pair_overlap_over_d=maxov[0] * 2,
        max_floor_overlap_m=eng.max_floor_overlap,
        floor_overlap_over_A=eng.max_floor_overlap / a,
        mean_ke_J=float(np.mean(ke)),
        nan=nan,
        mean_lift_m=lift,
    )


def run(args) -> int:
    say = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    out: dict = {}
    # 1. dt sweep up to the refusal limit: restitution of a 0.6 m/s impact, energy of an undamped gas
    ts = contact.time_scales(1e-3, 2500.0, 5e7, 0.3, 0.6)
    sweep = []
    say("dt sweep (d = 2 mm, E = 5e7 Pa): fraction of the Rayleigh time -> restitution (target 0.9), energy drift")
    for fr in (0.05, 0.1, 0.2, 0.26, 0.3, 0.35, 0.5):
        dt = fr * ts.rayleigh_s
        row: dict = dict(dt_s=dt, rayleigh_fraction=fr, steps_per_contact=ts.hertz_s / dt)
        try:
            contact.check_dt(dt, ts, "stress")
            row["accepted"] = True
        except UserError as exc:
            row["accepted"] = False
            row["refusal"] = str(exc)
        row["restitution"] = _impact_restitution(dt)
        g = gas_engine(dt, threads=args.threads)
        e0 = g.total_kinetic_energy() + g.potential_energy()
        nsteps = int(round(0.05 / dt))
        g.run(nsteps)
        e1 = g.total_kinetic_energy() + g.potential_energy()
        row["energy_drift_0.05s"] = (e1 - e0) / e0
        row["nan"] = not np.isfinite(g.x).all()
        sweep.append(row)
        say(
            f"  {fr:4.2f} t_R  dt = {dt:.2e} s ({row['steps_per_contact']:.0f} steps/contact): e = {row['restitution']:.4f}, "
            f"energy drift {100 * row['energy_drift_0.05s']:+.3f} %, NaN {row['nan']}, "
            f"{'accepted' if row['accepted'] else 'REFUSED: ' + row['refusal']}"
        )
    out["dt_sweep"] = sweep
    # 2. Gamma = 10 at 15 Hz (A = 11 mm) on a settled bed
    t0 = time.perf_counter()
    base, _ = _bed(threads=args.threads)
    r = _shake(base, 15.0, 10.0, 5, args.threads)
    r["wall_s"] = time.perf_counter() - t0
    out["gamma10_15hz"] = r
    say(
        f"Gamma = 10 at 15 Hz (A = {r['amplitude_m'] * 1e3:.1f} mm, {r['cycles']} cycles, {r['steps']} steps): "
        f"largest pair overlap {100 * r['max_pair_overlap_over_d']:.2f} % of d, NaN {r['nan']}, bed lifted {r['mean_lift_m'] * 1e3:.1f} mm"
    )
    # 3. 400 Hz at Gamma = 1.25 (A = 1.9 um): the stiffness rule raises E so the static overlap stays << A

    st = FlowState(14e-3, 2e-3, 1500.0, 400.0, 1.25, 12)
    E = softened_modulus(st, DemParameters(), 12)
    t0 = time.perf_counter()
    base, sc = _bed(n=900, E=E, threads=args.threads)
    r = _shake(base, 400.0, 1.25, 20, args.threads)
    r["youngs_modulus_pa"] = E
    r["wall_s"] = time.perf_counter() - t0
    out["gamma1.25_400hz"] = r
    say(
        f"Gamma = 1.25 at 400 Hz (A = {r['amplitude_m'] * 1e6:.2f} um, E = {E:.2e} Pa, dt = {r['dt_s']:.2e} s, {r['steps']} steps): "
        f"floor overlap {r['max_floor_overlap_m'] * 1e6:.3f} um = {r['floor_overlap_over_A']:.2f} A, NaN {r['nan']}"
    )
    # 4. a long undamped run: energy drift
    dt = 0.2 * ts.rayleigh_s
    g = gas_engine(dt, threads=args.threads)
    e0 = g.total_kinetic_energy() + g.potential_energy()
    drifts = []
    t0 = time.perf_counter()
    chunk = max(1, args.long_steps // 20)
    done = 0
    while done < args.long_steps:
        g.run(chunk)
        done += chunk
        drifts.append((g.total_kinetic_energy() + g.potential_energy() - e0) / e0)
    ov = g.pair_overlaps()
    r = dict(
        steps=done,
        dt_s=dt,
        n=len(g.x),
        max_abs_energy_drift=float(np.max(np.abs(drifts))),
        final_energy_drift=float(drifts[-1]),
        max_pair_overlap_over_d=float(ov.max() * 2) if ov.size else 0.0,
        nan=not np.isfinite(g.x).all(),
        wall_s=time.perf_counter() - t0,
    )
    out["long_run"] = r
    say(
        f"long undamped run: {done} steps, {len(g.x)} grains: max |energy drift| {100 * r['max_abs_energy_drift']:.4f} %, "
        f"NaN {r['nan']}"
    )
    anynan = (
        any(s["nan"] for s in sweep if s["accepted"])
        or out["gamma10_15hz"]["nan"]
        or out["gamma1.25_400hz"]["nan"]
        or r["nan"]
    )
    refused = [s["rayleigh_fraction"] for s in sweep if not s["accepted"]]
    say(f"summary: NaN in an accepted run: {anynan}; refused dt (fractions of t_R): {refused}")
    if args.json:
        print(json.dumps(out))
    return 0
