"""``labflux bench estimator``: coverage, bias and efficiency of the per-repeat flux estimator
(``labflux.analysis.flux.fit_flux``) on synthetic m(t) with known truth and on the simulated
balance, beside the Cramér–Rao bound of the same noise model."""

from __future__ import annotations

import math
import time

import numpy as np

from labflux import physics
from labflux.analysis.flux import fit_flux, flux_stderr_bound_kg_s, grain_count_stderr_kg_s
from labflux.hal import OperatorStep, SetupSI
from labflux.sim.config import SimRigConfig
from labflux.sim.rig import build_sim_rig
from labflux.sim.world import SimWorld

RATE_HZ = 10.0
DURATION_S = 120.0
TRANSIENT_S = 2.0
FLUX_KG_S = 5e-3
READABILITY_KG = 1e-5


def synthetic_cases(grain_kg: float) -> list[tuple[str, float, float, bool]]:
    """(name, random walk q [kg²/s], white σ [kg], with outliers) of the synthetic table."""
    q_grains = FLUX_KG_S * grain_kg
    return [
        ("random walk only (grains)", q_grains, 0.0, False),
        ("white only (5 mg)", 0.0, 5e-6, False),
        ("mixture: grains + 5 mg", q_grains, 5e-6, False),
        ("mixture: grains/100 + 20 mg", q_grains / 100, 2e-5, False),
        ("mixture: grains/1000 + 20 mg", q_grains / 1000, 2e-5, False),
        ("grains + 5 mg, spike and step", q_grains, 5e-6, True),
    ]


def synthetic_mt(rng, q_kg2_s: float, white_kg: float, outliers: bool):
    """m(t) at 10 Hz, 0.01 g steps, a 2 g settling transient in the first second, optionally
    a 50 g spike of two samples (a tap on the pan) and a 20 g step (a grain pile shifting)."""
    n = int(DURATION_S * RATE_HZ)
    t = np.arange(1, n + 1) / RATE_HZ
    walk = np.cumsum(math.sqrt(q_kg2_s / RATE_HZ) * rng.standard_normal(n))
    m = FLUX_KG_S * t + walk + white_kg * rng.standard_normal(n) + 2e-3 * np.exp(-5.0 * t)
    if outliers:
        i = int(rng.integers(200, n - 200))
        m[i : i + 2] += 0.05
        j = int(rng.integers(200, n - 200))
        m[j:] += 0.02 * (1 if abs(j - i) > 3 else 0)
    return t, np.round(m / READABILITY_KG) * READABILITY_KG


def _row(name, est, se, truth, crb, ms):
    est, se, truth = np.asarray(est), np.asarray(se), np.asarray(truth)
    cover = np.mean(np.abs(est - truth) < 1.96 * se) * 100
    bias = np.mean(est / truth - 1.0) * 100
    spread = np.std(est - truth, ddof=1)
    print(
        f"{name:34s} {cover:8.1f} {bias:+9.4f} {spread / np.mean(se):9.3f} {crb**2 / spread**2:8.3f} "
        f"{np.mean(se) / np.mean(truth) * 100:9.4f} {ms:7.3f}"
    )


def estimator(args) -> int:
    grain_kg = physics.grain_mass_kg(0.91e-3)
    rng = np.random.default_rng(args.seed)
    window_s = DURATION_S - TRANSIENT_S
    print(
        f"per-repeat flux: REML on random walk + white reading noise; {DURATION_S:g} s at {RATE_HZ:g} Hz, "
        f"first {TRANSIENT_S:g} s left out, 95 % intervals ±1.96 σ_stated"
    )
    header = f"{'case':34s} {'cover %':>8s} {'bias %':>9s} {'std/σ':>9s} {'CRB eff':>8s} {'σ/Φ %':>9s} {'ms/fit':>7s}"
    print(f"\nsynthetic m(t), Φ = {FLUX_KG_S * 1e3:g} g/s, 0.01 g steps, a 2 g transient; {args.trials} trials a case")
    print(header)
    for name, q, white, outliers in synthetic_cases(grain_kg):
        est, se, spent = [], [], 0.0
        for _ in range(args.trials):
            t, m = synthetic_mt(rng, q, white, outliers)
            t0 = time.perf_counter()
            fit = fit_flux(t, m, TRANSIENT_S)
            spent += time.perf_counter() - t0
            est.append(fit.flux_kg_s)
            se.append(fit.stderr_kg_s)
        white_eff = math.hypot(white, READABILITY_KG / math.sqrt(12))
        crb = flux_stderr_bound_kg_s(q, white_eff, RATE_HZ, window_s)
        _row(name, est, se, np.full(len(est), FLUX_KG_S), crb, spent / args.trials * 1e3)
    _simulated_rig(args, rng, header, grain_kg)
    print(
        "\ncover: share of 95 % intervals holding the truth; std/σ: scatter of the estimates over their "
        "mean stated error (1 = honest); CRB eff: Cramér–Rao variance of the same noise model (known "
        "levels, m0 unknown; white includes the 0.01 g steps) over the estimates' variance; σ/Φ: mean stated "
        "error. Simulated rig: truth is the world's mean flux over the fitted window."
    )
    return 0


def _simulated_rig(args, rng, header, grain_kg) -> None:
    hole_m, grain_m = 6.4e-3, 0.91e-3
    setup = SetupSI(0, "bench", hole_m, grain_m, physics.BULK_DENSITY_KG_M3, physics.PARTICLE_DENSITY_KG_M3)
    cfg = SimRigConfig()
    cfg = cfg.model_copy(update={"continuum": physics.ContinuumParameters(repeat_scatter_fraction=0.0)})
    rig = build_sim_rig(cfg)
    world = rig.state
    assert isinstance(world, SimWorld)
    rig.operator.perform(OperatorStep("prepare", "", setup, fill_to_layers=90.0))
    est, se, truth, spent = [], [], [], 0.0
    chunk_s = 10.0
    for trial in range(args.rig_trials):
        world.vessel_mass_kg = 90 * world.layer_mass_kg  # each from a full bed, as after a refill
        world.collected_kg = 0.0
        rig.seed_repeat((args.seed, trial))
        rig.balance.tare()
        t_parts, m_parts, flux_parts = [], [], []
        t0 = rig.clock.now()
        chunk_flux = world.mean_flux_kg_s()  # the world's flux for the next chunk
        for block in rig.balance.stream(DURATION_S, chunk_s):
            t_parts.append(block.t_s - t0)
            m_parts.append(block.mass_kg)
            flux_parts.append(np.full(len(block.t_s), chunk_flux))
            chunk_flux = world.mean_flux_kg_s()
        t, m, flux = np.concatenate(t_parts), np.concatenate(m_parts), np.concatenate(flux_parts)
        c0 = time.perf_counter()
        fit = fit_flux(t, m, TRANSIENT_S, grain_kg=grain_kg)
        spent += time.perf_counter() - c0
        est.append(fit.flux_kg_s)
        se.append(fit.stderr_kg_s)
        truth.append(float(flux[t > fit.t_start_s].mean()))  # the flux of each increment fitted
    phi = float(np.mean(truth))
    white = math.hypot(cfg.sim_balance.noise_g * 1e-3, READABILITY_KG / math.sqrt(12))
    crb = flux_stderr_bound_kg_s(phi * grain_kg, white, cfg.balance.rate_hz, DURATION_S - TRANSIENT_S)
    print(
        f"\nsimulated rig (D = 6.4 mm, d = 0.91 mm, unvibrated, from 90 layers, repeat scatter off, "
        f"Φ ≈ {phi * 1e3:.3f} g/s); {args.rig_trials} acquisitions"
    )
    print(header)
    _row("simulated balance", est, se, truth, crb, spent / args.rig_trials * 1e3)
    limit = grain_count_stderr_kg_s(phi, grain_kg, DURATION_S - TRANSIENT_S)
    print(
        f"grain-count limit √(Φ m_grain / T) = {limit / phi * 100:.4f} %; least stated error "
        f"{min(se) / phi * 100:.4f} %; the balance alone (white noise only) would allow "
        f"{flux_stderr_bound_kg_s(0.0, white, cfg.balance.rate_hz, DURATION_S - TRANSIENT_S) / phi * 100:.2e} %"
    )
