"""Flux models: the mean flux of a bed in a given state, a role every layer may use.

A model answers one question, the mean flux Φ [kg/s] through the hole for a setup, a drive
and a bed depth. The planner asks it to follow the inventory and estimate the lab time (on
any backend); the simulated rig's SimWorld asks it for the flow and adds the noise (grain
counting, repeat scatter). The continuum model is the paper's laws (``labflux.physics``);
the DEM model (``labflux.sim.dem``) plugs in behind the same protocol.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Protocol

from labflux import physics


@dataclass(frozen=True)
class FlowState:
    """What the flux depends on: the setup, the drive (f = 0 or Γ = 0: not vibrated), the bed."""

    hole_diameter_m: float
    grain_diameter_m: float
    bulk_density_kg_m3: float
    frequency_hz: float
    gamma: float
    bed_layers: float


class FluxModel(Protocol):
    # read-only members, as a frozen dataclass has them
    @property
    def name(self) -> str: ...

    #: True for a model too costly to follow transients (the DEM): the SimWorld then asks it
    #: for the shaker's set-point and the bed depth to ten layers only.
    @property
    def steady_state_only(self) -> bool: ...

    def mean_flux_kg_s(self, state: FlowState) -> float:
        """Mean flux [kg/s] in this state (0 when the hole cannot flow)."""


@dataclass(frozen=True)
class ContinuumFluxModel:
    """Beverloo × the dilation law, extended (see ``physics.ContinuumParameters``)."""

    params: physics.ContinuumParameters = physics.ContinuumParameters()
    name: str = "continuum"
    steady_state_only: bool = False
    #: (Φ0, Φ/Φ0) by the state less its depth, and Φ0 by the setup (D, d, ρ_B): pure functions
    #: of them and ``params``, asked again for each tenth of a layer the bed drains (the depth's
    #: factor is the cheap one)
    _factors: dict = field(default_factory=dict, init=False, compare=False, repr=False)
    _phi0: dict = field(default_factory=dict, init=False, compare=False, repr=False)

    def mean_flux_kg_s(self, state: FlowState) -> float:
        p = self.params
        key = (state.hole_diameter_m, state.grain_diameter_m, state.bulk_density_kg_m3, state.frequency_hz, state.gamma)
        factors = self._factors.get(key)
        if factors is None:
            # Φ0 by the setup alone: the loop's Γ steps make a new key each chunk, not a new Φ0
            phi0 = self._phi0.get(key[:3])
            if phi0 is None:
                phi0 = self._phi0[key[:3]] = physics.beverloo_flux_kg_s(
                    state.hole_diameter_m,
                    state.grain_diameter_m,
                    state.bulk_density_kg_m3,
                    p.beverloo_c,
                    p.beverloo_k,
                    p.g_m_s2,
                )
            ratio = physics.continuum_flux_ratio(state.frequency_hz, state.gamma, state.grain_diameter_m, p)
            if len(self._factors) > 100_000:
                self._factors.clear()
            self._factors[key] = factors = (phi0, ratio)
        phi0, ratio = factors
        return phi0 * ratio * physics.bed_mass_factor(state.bed_layers, p)


#: The central difference's step, relative to the input (Γ, D, d): small against the model's
#: curvature, far above the ``bed_rest_fraction`` cache's rounding of Γ (1e-9) and float noise.
SENSITIVITY_RELATIVE_STEP = 1e-4


@dataclass(frozen=True)
class FluxSensitivities:
    """How a model's flux moves with its inputs at one state: ∂ ln Φ / ∂x, the relative change
    of Φ per unit of x (× Φ: the GUM's sensitivity coefficient c_x = ∂Φ/∂x). Zero for Γ where
    the point is not vibrated; NaN where the model gives no flow to differentiate."""

    per_gamma: float  #: ∂ ln Φ / ∂Γ
    per_hole_diameter_m: float  #: ∂ ln Φ / ∂D [1/m]
    per_grain_diameter_m: float  #: ∂ ln Φ / ∂d [1/m]


def log_sensitivities(
    model: FluxModel, state: FlowState, relative_step: float = SENSITIVITY_RELATIVE_STEP
) -> FluxSensitivities:
    """∂ ln Φ / ∂Γ, ∂D and ∂d of ``model`` at ``state``, by central differences of ln Φ with
    a step ``relative_step`` × the input (the model stays the one source: any model, its laws
    as they are, kinks included). The bed's depth is held: its factor cancels in ln Φ."""

    def log_slope(name: str) -> float:
        x = float(getattr(state, name))
        h = relative_step * abs(x)
        if not h > 0:
            return math.nan
        up = model.mean_flux_kg_s(dataclasses.replace(state, **{name: x + h}))
        down = model.mean_flux_kg_s(dataclasses.replace(state, **{name: x - h}))
        if not (up > 0 and down > 0):
            return math.nan
        return (math.log(up) - math.log(down)) / (2.0 * h)

    vibrated = state.frequency_hz > 0 and state.gamma > 0
    return FluxSensitivities(
        per_gamma=log_slope("gamma") if vibrated else 0.0,
        per_hole_diameter_m=log_slope("hole_diameter_m"),
        per_grain_diameter_m=log_slope("grain_diameter_m"),
    )
