"""Configuration of the simulated rig: every model parameter, the paper's values as defaults.

Given as a TOML file to ``labflux run --rig SIMRIG.toml`` (all keys optional), e.g.::

    flux_model = "continuum"
    [continuum]
    repeat_scatter_fraction = 0.02
    [sim_balance]
    noise_g = 0.01
    [dem]                      # with flux_model = "dem"
    friction = 0.15
    [uncertainty]              # the budget's inputs, as a hardware rig file has them
    hole_diameter_tolerance_mm = 0.05
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from labflux import physics
from labflux.rigspec import RigSpec
from labflux.sim.dem.parameters import DemParameters


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SimBalanceConfig(_Model):
    """The simulated balance's physics beyond its spec (readings, noise, the falling stream)."""

    noise_g: float = Field(0.005, ge=0, description="white reading noise, standard deviation")
    fall_height_mm: float = Field(100.0, ge=0, description="drop from the hole to the collector")


class PlantConfig(_Model):
    """Generator volts → Γ of the vessel (see ``labflux.sim.plant``)."""

    gain_gamma_per_vpp: float = Field(2.0, gt=0, description="G0: Γ per Vpp well above the suspension resonance")
    resonance_hz: float = Field(8.0, gt=0, description="suspension resonance f0")
    quality: float = Field(1.5, gt=0, description="Q of the suspension resonance")
    coil_cutoff_hz: float = Field(2000.0, gt=0, description="amplifier/coil low-pass")
    compression_vpp: float = Field(12.0, gt=0, description="drive at which the gain has fallen by 1/√2")
    time_constant_s: float = Field(0.015, gt=0, description="lag of Γ behind a change of drive")
    sensor_phase_deg_b: float = Field(0.0, description="phase of sensor b relative to a (mounting)")
    harmonic_2f: float = Field(0.01, ge=0, description="2f content of the acceleration, relative")


class SimShakerConfig(_Model):
    """The simulated shaker: its plant (under the closed loop of ``labflux.control``), the
    ramp down on stop, and two imperfect rim sensors."""

    plant: PlantConfig = PlantConfig()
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
    #: The ``[dem]`` section: the DEM's material, stopping rule and cache (``labflux.sim.dem.parameters``).
    dem: DemParameters | None = None
