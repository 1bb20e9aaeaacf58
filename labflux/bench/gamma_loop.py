"""``labflux bench gamma-loop``: how fast and how tightly the closed Γ loop settles on the
simulated plant across the envelope."""

from __future__ import annotations

import numpy as np
from rich.console import Console
from rich.table import Table

from labflux.control import GammaLoop
from labflux.flux_model import ContinuumFluxModel
from labflux.hal import SettleCriteria
from labflux.sim.clock import VirtualClock
from labflux.sim.config import SimRigConfig
from labflux.sim.plant import ShakerPlant, SimDriveOutput, SimVibrationSensors
from labflux.sim.world import SimWorld


def gamma_loop(args) -> int:
    cfg = SimRigConfig()
    table = Table(title="Γ loop on the simulated plant (from rest; settled = 3 updates under 0.1 dB)")
    for col in ("f (Hz)", "Γ", "within 1 % (s)", "settled (s)", "updates", "final error (%)", "max Γ / limit"):
        table.add_column(col, justify="right")
    worst = (0.0, 0.0, 0.0)
    for f in (6.0, 10.0, 14.4, 20.0, 60.0, 150.0, 400.0):
        for g in (1.25, 2.0, 4.0, 10.0):
            if cfg.envelope.drive_problems(f, g):
                continue
            clock = VirtualClock()
            world = SimWorld(cfg, ContinuumFluxModel(), clock)
            plant = ShakerPlant(world)
            loop = GammaLoop(
                SimDriveOutput(plant),
                SimVibrationSensors(plant),
                clock,
                cfg.envelope,
                lambda fr: args.nominal_gain_factor * plant.nominal_gain(fr),  # noqa: B023 - this iteration's loop
            )
            loop.drive(f, g)
            rep = loop.wait_settled(SettleCriteria(tolerance_db=0.1, hold_s=0.0, timeout_s=30.0))
            t = np.linspace(0.0, clock.now(), 8000)
            gam = plant.gamma_history(t)
            bad = np.nonzero(np.abs(gam / g - 1.0) > 0.01)[0]
            t1 = float(t[bad[-1] + 1]) if bad.size and bad[-1] + 1 < t.size else 0.0
            ratio = float(gam.max() / cfg.envelope.max_gamma_at(f))
            worst = (max(worst[0], t1), max(worst[1], rep.elapsed_s), max(worst[2], ratio))
            table.add_row(
                f"{f:g}",
                f"{g:g}",
                f"{t1:.2f}",
                f"{rep.elapsed_s:.2f}",
                str(loop.state.updates),
                f"{(gam[-1] / g - 1) * 100:+.2f}",
                f"{ratio:.4f}",
            )
    console = Console()
    console.print(table)
    console.print(
        f"worst: within 1 % after {worst[0]:.2f} s, settled after {worst[1]:.2f} s of simulated time; "
        f"largest Γ / envelope limit {worst[2]:.4f}"
    )
    return 0
