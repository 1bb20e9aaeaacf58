"""Build the simulated rig: one SimWorld, its devices, a virtual clock."""

from __future__ import annotations

from pathlib import Path

from labflux.hal import Rig
from labflux.sim.clock import VirtualClock
from labflux.sim.config import SimRigConfig
from labflux.sim.devices import SimBalance, SimOperator, SimShaker
from labflux.flux_model import ContinuumFluxModel, FluxModel
from labflux.sim.world import SimWorld


def make_flux_model(config: SimRigConfig) -> FluxModel:
    if config.flux_model == "continuum":
        return ContinuumFluxModel(config.continuum)
    from labflux.sim.dem.model import DemFluxModel  # heavy (numba): only when asked for

    return DemFluxModel.from_rig_config(config)


def load_sim_config(path: str | Path | None) -> SimRigConfig:
    """The simulated rig's configuration from a TOML file, or the defaults."""
    if path is None:
        return SimRigConfig()
    from labflux.tomlfile import load_model

    return load_model(Path(path), SimRigConfig, what="simulated rig file")


def build_sim_rig(config: SimRigConfig | None = None, speed: float | None = None) -> Rig:
    config = config or SimRigConfig()
    clock = VirtualClock(speed=speed)
    world = SimWorld(config, make_flux_model(config), clock)
    shaker = SimShaker(world, config.envelope)
    return Rig(
        balance=SimBalance(world),
        shaker=shaker,
        accelerometers=shaker.loop,  # as on hardware: Γ read through the loop that holds it
        clock=clock,
        operator=SimOperator(world),
        backend="sim",
        description={"backend": "sim", "config": config.model_dump(mode="json")},
        state=world,
        # Virtual time costs nothing, Python calls do: write in 10 s chunks (Γ is then read
        # every 10 s). The same at every --speed, so a paced run gives the very same data.
        stream_chunk_s=10.0,
        durable=False,
        emergency_off=shaker.emergency_off,
    )
