"""Build the simulated rig: one SimWorld, its devices, a virtual clock."""

from __future__ import annotations

from pathlib import Path

from labflux.flux_model import ContinuumFluxModel, FluxModel
from labflux.hal import Rig
from labflux.sim.clock import VirtualClock
from labflux.sim.config import SimRigConfig
from labflux.sim.devices import SimBalance, SimOperator, SimShaker
from labflux.sim.world import SimWorld
from labflux.tomlfile import load_model


def make_flux_model(config: SimRigConfig) -> FluxModel:
    if config.flux_model == "continuum":
        return ContinuumFluxModel(config.continuum)
    from labflux.sim.dem.model import DemFluxModel  # the DEM (its scene modules, numba when it runs): a DEM rig only

    return DemFluxModel.from_rig_config(config)


def load_sim_config(path: str | Path | None) -> SimRigConfig:
    """The simulated rig's configuration from a TOML file, or the defaults."""
    if path is None:
        return SimRigConfig()
    return load_model(Path(path), SimRigConfig, what="simulated rig file")


#: Wall seconds an unpaced simulation holds its m(t) chunks before writing them (``Rig``).
UNPACED_CHUNK_FLUSH_AFTER_S = 1.0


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
        # Unpaced, a repeat takes milliseconds and nobody watches it unfold: its chunks are
        # written together (at its end, or after a second of wall time: a costly flux model).
        # Paced (--speed), each is written as it arrives, for the live view.
        chunk_flush_after_s=UNPACED_CHUNK_FLUSH_AFTER_S if speed is None else 0.0,
        emergency_off=shaker.emergency_off,
    )
