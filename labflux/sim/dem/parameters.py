"""``DemParameters``: the DEM flux model's material, stopping rule and cache, and the ``[dem]``
section of a sim rig file (one pydantic model for both).

Imports no numba (nor anything of the engine), so reading a rig file stays cheap.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from labflux import physics


class DemParameters(BaseModel):
    """What the ``dem`` flux model builds its scenes from (every key optional in ``[dem]``).

    The defaults are the calibrated ones; ``docs/dem.md`` ("The paper's beads") has the tables.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    youngs_modulus_pa: float | None = Field(
        None,
        gt=1e4,
        description="softened glass; None scales the LIGGGHTS discharge scene's 5e7 Pa at "
        "d = 2 mm with d (the same E/(ρ g d), the stiffness the friction was calibrated at); raised for high f",
    )
    poisson_ratio: float = Field(0.3, ge=0, lt=0.5)
    restitution: float = Field(0.9, gt=0, le=1)
    friction: float = Field(
        0.15,
        ge=0,
        le=2,
        description="calibrated on the unvibrated flux of the paper's 0.91 mm beads through "
        "D = 6.4 mm towards Beverloo with C = 0.54, k = 1.3 (docs/dem.md, `bench dem calibrate`)",
    )
    density_kg_m3: float = Field(physics.PARTICLE_DENSITY_KG_M3, gt=0)
    target_precision: float = Field(0.02, gt=0, lt=1, description="stop when SE(Φ)/Φ reaches this")
    max_duration_s: float = Field(4.0, gt=0, description="longest flow of one scene")
    settle_s: float = Field(0.3, ge=0, description="settle with the hole closed before the flow")
    max_layers: float = Field(30.0, gt=0, description="bed depth cap in grain layers (Φ depends on it by < 10 %)")
    box_grains: float = Field(
        26.0,
        gt=2,
        description="the periodic box's least width in grain diameters (at least 2.5 D): the "
        "calibration scenes' 24 mm for 0.91 mm beads; smaller only for rehearsals",
    )
    threads: int | None = Field(None, ge=1, description="numba threads (None: the free cores, threads.choose_threads)")
    cache_dir: str | None = Field(None, description="folder of scene results (None: the DEM result cache)")
    overlap_to_amplitude: float = Field(
        0.1, gt=0, description="static base overlap allowed as a fraction of the drive amplitude (reference dem.md)"
    )
    force_chain_factor: float = Field(
        4.0,
        gt=0,
        description="largest base contact force over the mean column weight: force chains "
        "(`bench dem stress` at 400 Hz: with 1 the floor overlap peaked at 0.42 A, not 0.1 A)",
    )
