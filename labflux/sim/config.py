"""Configuration of the simulated rig: every model parameter, the paper's values as defaults.

Given as a TOML file to ``labflux run --rig SIMRIG.toml`` (all keys optional), e.g.::

    flux_model = "continuum"
    [continuum]
    repeat_scatter_fraction = 0.02
    [sim_balance]
    noise_g = 0.01
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from labflux import physics
from labflux.rigspec import RigSpec


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SimBalanceConfig(_Model):
    """The simulated balance's physics beyond its spec (readings, noise, the falling stream)."""

    noise_g: float = Field(0.005, ge=0, description="white reading noise, standard deviation")
    fall_height_mm: float = Field(100.0, ge=0, description="drop from the hole to the collector")


class SimShakerConfig(_Model):
    """Shaker plant: first-order approach of Γ to the loop's set-point, two imperfect sensors."""

    response_time_s: float = Field(0.25, gt=0, description="time constant of Γ under closed loop")
    ramp_down_s: float = Field(0.5, ge=0, description="ramp from the set-point to zero on stop")
    sensor_noise_fraction: float = Field(0.002, ge=0, description="relative noise of one Γ reading")
    sensor_mismatch_fraction: float = Field(
        0.005, ge=0, description="sensor b reads this much higher than sensor a (calibration)"
    )


class SimRigConfig(RigSpec):
    """The simulated rig: its spec (envelope, vessel, balance) plus the models behind it."""

    flux_model: Literal["continuum", "dem"] = "continuum"
    continuum: physics.ContinuumParameters = physics.ContinuumParameters()
    sim_balance: SimBalanceConfig = SimBalanceConfig()
    sim_shaker: SimShakerConfig = SimShakerConfig()
