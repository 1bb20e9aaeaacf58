"""A point's uncertainty budget in the manner of the GUM (JCGM 100): each input's standard
uncertainty times its sensitivity coefficient, the components combined in quadrature.

The result is the point's flux Φ (the mean of its repeats) at its nominal Γ, hole D and grains
d. The inputs, uncorrelated within a point, and their components [kg/s]:

- the repeats' scatter (Type A): ``u_repeats_kg_s`` = s/√n, the standard deviation of the
  mean of the n repeats (one repeat: its fit's own stated error);
- the balance's mass scale (Type B): ``u_balance_kg_s`` = u_rel(balance) Φ, as Φ = dm/dt
  scales with the balance's sensitivity (an offset cancels in a slope);
- Γ's calibration (Type B): ``u_gamma_kg_s`` = |∂Φ/∂Γ| u_rel(Γ) Γ, the loop holding Γ by the
  accelerometers' readings; 0 for an unvibrated point;
- the hole's tolerance ±a_D (Type B, rectangular): ``u_hole_kg_s`` = |∂Φ/∂D| a_D/√3;
- the grains' tolerance ±a_d d (Type B, rectangular): ``u_grain_kg_s`` = |∂Φ/∂d| a_d d/√3.

The sensitivities are ∂Φ/∂x = Φ ∂ ln Φ_model/∂x: the continuum model's relative slope at the
point (``labflux.flux_model.log_sensitivities``, the paper's laws) scaled to the measured Φ.
Combined: ``flux_u_kg_s`` = √(Σ u_i²); expanded: ``flux_expanded_u_kg_s`` = k u_c. The
inputs come from the rig file's ``[uncertainty]`` (``labflux.rigspec.UncertaintySpec``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass

from labflux.flux_model import ContinuumFluxModel, FlowState, FluxModel, log_sensitivities
from labflux.rigspec import UncertaintySpec
from labflux.store.contract import BUDGET_COLUMNS

#: The components, in the order the summary and the report give them: column → what it is.
BUDGET_COMPONENTS: dict[str, str] = {
    "u_repeats_kg_s": "repeats' scatter (Type A)",
    "u_balance_kg_s": "balance's mass scale",
    "u_gamma_kg_s": "Γ's calibration",
    "u_hole_kg_s": "hole's tolerance",
    "u_grain_kg_s": "grains' tolerance",
}
#: The model is the paper's laws: the sensitivities are its relative slopes
_MODEL: FluxModel = ContinuumFluxModel()


@dataclass(frozen=True)
class PointBudget:
    """One point's budget: the components, the sensitivity coefficients and the combination
    [kg/s; the coefficients per unit Γ and per metre]. NaN where it cannot be stated."""

    flux_u_kg_s: float  #: combined standard uncertainty u_c
    flux_expanded_u_kg_s: float  #: U = k u_c
    u_repeats_kg_s: float
    u_balance_kg_s: float
    u_gamma_kg_s: float
    u_hole_kg_s: float
    u_grain_kg_s: float
    coverage_factor: float
    sens_gamma_kg_s: float  #: ∂Φ/∂Γ
    sens_hole_diameter_kg_s_m: float  #: ∂Φ/∂D
    sens_grain_diameter_kg_s_m: float  #: ∂Φ/∂d

    def columns(self) -> dict[str, float]:
        return asdict(self)


# the summary's columns of the budget are the data contract's, named there
assert tuple(PointBudget.__dataclass_fields__) == BUDGET_COLUMNS


def uncertainty_spec(rig_spec) -> UncertaintySpec:
    """The rig file's ``[uncertainty]`` (the defaults for a rig spec without one)."""
    return getattr(rig_spec, "uncertainty", None) or UncertaintySpec()


#: The calibration certificates' roles (``labflux.calibration.CertificateInForce.role``) whose
#: relative standard uncertainty takes the place of an ``[uncertainty]`` default.
BALANCE_ROLE = "balance"
ACCELEROMETER_ROLES = ("accelerometer_a", "accelerometer_b")


def with_certificates(spec: UncertaintySpec, relative_u_by_role: Mapping[str, float]) -> UncertaintySpec:
    """``spec`` with the certificates in force where the rig has them: ``relative_u_by_role``
    maps a role to its certificate's u(value)/value. The balance's mass-scale certificate gives
    ``balance_scale_relative_u``; the accelerometers' give ``gamma_relative_u`` as the mean of
    the two (Γ is the mean of the two sensors: their errors taken as fully correlated, one
    laboratory and one conditioner, an upper bound for independent ones); one certificate of the
    two: its own. A role without a certificate keeps the spec's value."""
    changes: dict[str, float] = {}
    balance = relative_u_by_role.get(BALANCE_ROLE)
    if balance is not None:
        changes["balance_scale_relative_u"] = float(balance)
    sensors = [float(relative_u_by_role[r]) for r in ACCELEROMETER_ROLES if relative_u_by_role.get(r) is not None]
    if sensors:
        changes["gamma_relative_u"] = sum(sensors) / len(sensors)
    return spec.model_copy(update=changes) if changes else spec


def uncertainty_spec_of_manifest(manifest: Mapping) -> UncertaintySpec:
    """The ``[uncertainty]`` a run recorded with its rig (``manifest["rig"]["config"]``), with
    the certificates its manifest records in force (``calibrations.certificates``: each with its
    ``role`` and ``relative_standard_uncertainty``) in the place of the defaults; the defaults
    for a run that recorded none (written before the budget)."""
    manifest = manifest if isinstance(manifest, Mapping) else {}
    config = (manifest.get("rig") or {}).get("config") or {}
    table = config.get("uncertainty") if isinstance(config, Mapping) else None
    spec = UncertaintySpec.model_validate(table) if isinstance(table, Mapping) else UncertaintySpec()
    return with_certificates(spec, relative_u_of_calibrations(manifest.get("calibrations")))


def relative_u_of_calibrations(block) -> dict[str, float]:
    """role → u(value)/value of each certificate in a ``calibrations`` block (the manifest's, or
    the rig's as it starts a run: ``certificates``, each with its ``role``)."""
    entries = block.get("certificates", []) if isinstance(block, Mapping) else []
    return {
        str(e["role"]): float(e["relative_standard_uncertainty"])
        for e in entries
        if isinstance(e, Mapping) and "role" in e and isinstance(e.get("relative_standard_uncertainty"), int | float)
    }


def _finite(x) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return math.nan
    return x if math.isfinite(x) else math.nan


def point_budget(point: Mapping, spec: UncertaintySpec, model: FluxModel = _MODEL) -> PointBudget:
    """The budget of one point from its summary values: ``flux_kg_s``, ``flux_std_kg_s``,
    ``n_repeats``, ``flux_weighted_stderr_kg_s`` (one repeat), ``hole_diameter_m``,
    ``grain_diameter_m``, ``bulk_density_kg_m3``, ``vibrated``, ``frequency_hz``, ``gamma``."""
    flux = _finite(point.get("flux_kg_s"))
    n_value = _finite(point.get("n_repeats"))
    n = int(n_value) if math.isfinite(n_value) else 0
    std = _finite(point.get("flux_std_kg_s"))
    u_repeats = std / math.sqrt(n) if n > 1 and math.isfinite(std) else _finite(point.get("flux_weighted_stderr_kg_s"))
    vibrated = bool(point.get("vibrated"))
    gamma = _finite(point.get("gamma")) if vibrated else 0.0
    hole_m = _finite(point.get("hole_diameter_m"))
    grain_m = _finite(point.get("grain_diameter_m"))
    state = FlowState(
        hole_diameter_m=hole_m,
        grain_diameter_m=grain_m,
        bulk_density_kg_m3=_finite(point.get("bulk_density_kg_m3")),
        frequency_hz=_finite(point.get("frequency_hz")) if vibrated else 0.0,
        gamma=gamma,
        bed_layers=50.0,  # held: the depth's factor cancels in ln Φ
    )
    slopes = log_sensitivities(model, state)
    sens_gamma = flux * slopes.per_gamma
    sens_hole = flux * slopes.per_hole_diameter_m
    sens_grain = flux * slopes.per_grain_diameter_m
    u_balance = spec.balance_scale_relative_u * abs(flux)
    u_gamma = abs(sens_gamma) * spec.gamma_relative_u * gamma if vibrated else 0.0
    u_hole = abs(sens_hole) * spec.hole_diameter_tolerance_mm * 1e-3 / math.sqrt(3.0)
    u_grain = abs(sens_grain) * spec.grain_diameter_relative_tolerance * grain_m / math.sqrt(3.0)
    components = (u_repeats, u_balance, u_gamma, u_hole, u_grain)
    combined = math.sqrt(sum(u * u for u in components))  # NaN when any component is unknown
    return PointBudget(
        flux_u_kg_s=combined,
        flux_expanded_u_kg_s=spec.coverage_factor * combined,
        u_repeats_kg_s=u_repeats,
        u_balance_kg_s=u_balance,
        u_gamma_kg_s=u_gamma,
        u_hole_kg_s=u_hole,
        u_grain_kg_s=u_grain,
        coverage_factor=spec.coverage_factor,
        sens_gamma_kg_s=sens_gamma,
        sens_hole_diameter_kg_s_m=sens_hole,
        sens_grain_diameter_kg_s_m=sens_grain,
    )
