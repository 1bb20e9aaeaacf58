"""``labflux bench estimator``: the error of Φ from the simulated balance against acquisition
time and repeats, beside the two noise limits."""

from __future__ import annotations

import math


def register(bench_sub) -> None:
    e = bench_sub.add_parser("estimator", help="flux error against acquisition time and repeats")
    e.add_argument("--trials", type=int, default=200, help="simulated acquisitions per cell (default 200)")
    e.add_argument("--seed", type=int, default=0)
    e.set_defaults(func=estimator)


def estimator(args) -> int:
    """Error of Φ from the simulated balance against T and r, beside the two noise limits."""
    import numpy as np

    from labflux import physics
    from labflux.analysis.flux import cramer_rao_flux_stderr_kg_s, fit_slope
    from labflux.hal import OperatorStep, SetupSI
    from labflux.sim.config import SimRigConfig
    from labflux.sim.rig import build_sim_rig

    hole_m, grain_m = 6.4e-3, 0.91e-3
    setup = SetupSI(0, "bench", hole_m, grain_m, physics.BULK_DENSITY_KG_M3, physics.PARTICLE_DENSITY_KG_M3)
    cfg = SimRigConfig()
    # Without the repeat scatter, what is left is the measurement itself: grains and balance.
    no_scatter = cfg.model_copy(update={"continuum": physics.ContinuumParameters(repeat_scatter_fraction=0.0)})
    phi0 = physics.beverloo_flux_kg_s(hole_m, grain_m)
    grain_kg = physics.grain_mass_kg(grain_m)
    sigma_kg = math.hypot(cfg.sim_balance.noise_g * 1e-3, cfg.balance.readability_g * 1e-3 / math.sqrt(12))
    rate = cfg.balance.rate_hz
    print(f"Φ0 = {phi0 * 1e3:.3f} g/s through D = 6.4 mm, d = 0.91 mm; balance σ = {sigma_kg * 1e6:.2f} mg "
          f"(noise and 0.01 g steps), {rate:g} Hz; {args.trials} trials a cell")
    print(f"{'T [s]':>6} {'r':>3} {'error [%]':>10} {'CR bound [%]':>13} {'1/√N [%]':>9} "
          f"{'with scatter [%]':>17}")
    rng = np.random.default_rng(args.seed)
    for duration in (10.0, 30.0, 60.0, 120.0):
        for repeats in (1, 3, 5, 10):
            estimates = {}
            for label, config in (("bare", no_scatter), ("scatter", cfg)):
                rig = build_sim_rig(config)
                rig.operator.perform(OperatorStep("prepare", "", setup, fill_to_layers=50.0))
                means = []
                for trial in range(args.trials):
                    fluxes = []
                    for r in range(repeats):
                        rig.state.vessel_mass_kg = 50 * rig.state.layer_mass_kg  # hold the bed at 50 layers
                        rig.state.collected_kg = 0.0  # and the collector empty
                        rig.seed_repeat((args.seed, int(rng.integers(2**31)), r))
                        rig.balance.tare()
                        t, m = [], []
                        for block in rig.balance.stream(duration, 10.0):
                            t.append(block.t_s)
                            m.append(block.mass_kg)
                        fluxes.append(fit_slope(np.concatenate(t), np.concatenate(m), 0.0).flux_kg_s)
                    means.append(np.mean(fluxes))
                estimates[label] = np.std(means, ddof=1) / phi0 * 100
            crb = cramer_rao_flux_stderr_kg_s(sigma_kg, rate, duration, repeats) / phi0 * 100
            grains = phi0 * duration * repeats / grain_kg
            print(f"{duration:6.0f} {repeats:3d} {estimates['bare']:10.4f} {crb:13.2e} {100 / math.sqrt(grains):9.4f} "
                  f"{estimates['scatter']:17.3f}")
    print("error: standard deviation of the mean of r repeats over the trials, relative to Φ0, "
          "from the simulated balance without repeat scatter; 'with scatter' adds the model's "
          f"{cfg.continuum.repeat_scatter_fraction:.1%} repeat-to-repeat scatter (the paper's error bars).")
    return 0
