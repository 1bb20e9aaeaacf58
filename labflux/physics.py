"""The physics of flux through a hole from a shaken bed, defined once.

The simulator (``labflux.sim``) and the fits (``labflux.analysis``) both import these
functions, so a change here moves the model and its analysis together.

Sources: Chen et al., "Flux through a hole from a shaken granular medium" (the seed paper),
and ``shared/DESIGN.md``. Every default below is the paper's value unless its docstring says
it is an extension of the paper's laws.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from pydantic import ConfigDict
from pydantic.dataclasses import dataclass

#: Gravitational acceleration used throughout the paper [m/s²].
G_M_S2 = 9.81
#: Beverloo prefactor for the paper's glass beads (paper: 0.54 ± 0.03).
BEVERLOO_C = 0.54
#: Beverloo empty-annulus coefficient (paper: 1.3 ± 0.2, d = 0.91 mm).
BEVERLOO_K = 1.3
#: The exponent of (D − k d) in Beverloo's law: 5/2, from dimensional analysis (paper eq. 1).
BEVERLOO_EXPONENT = 2.5
#: Bulk density of the bed at rest [kg/m³] (paper: about 1.5 g/cm³).
BULK_DENSITY_KG_M3 = 1500.0
#: Density of a glass bead [kg/m³] (reference dem.md).
PARTICLE_DENSITY_KG_M3 = 2500.0
#: Slope of the dilation parameter α against grain diameter [1/mm] (paper: 23.4 ± 1.0).
ALPHA_SLOPE_PER_MM = 23.4
#: Its standard error [1/mm] (paper: ± 1.0), so α(0.91 mm) = 21.3 ± 0.9.
ALPHA_SLOPE_STDERR_PER_MM = 1.0
#: The gap ratio s/d at which Φ/Φ0 stops falling with v_max (paper: a plateau at s/d ≈ 0.4).
PLATEAU_GAP_RATIO = 0.4
#: Inner diameter of the paper's vessel [m].
VESSEL_DIAMETER_M = 0.152
#: Smallest hole-to-grain ratio at which grains flow unvibrated (paper: D/d ≥ 3.6).
MIN_HOLE_TO_GRAIN_RATIO = 3.6

# What a protocol's grains and hole can be at all, on any rig (beyond: no grains, no hole; a
# value there is a typo or a unit slip, refused before anything is planned):
#: grain diameter [mm]: fine powder to gravel
GRAIN_DIAMETER_RANGE_MM = (0.01, 50.0)
#: hole diameter [mm]
HOLE_DIAMETER_RANGE_MM = (0.1, 500.0)
#: grains across the hole, D/d: above 1 a grain fits through; far past 1000 no orifice flow of a lab vessel
HOLE_TO_GRAIN_RATIO_RANGE = (1.0, 1000.0)
#: density of the grains' solid [kg/m³]: expanded polystyrene beads to osmium
PARTICLE_DENSITY_RANGE_KG_M3 = (10.0, 23_000.0)
#: packing fraction, bulk over particle density, of a bed of grains (loosest fibres to densest packings)
PACKING_FRACTION_RANGE = (0.2, 0.95)


def beverloo_flux_kg_s(
    hole_diameter_m,
    grain_diameter_m,
    bulk_density_kg_m3=BULK_DENSITY_KG_M3,
    c=BEVERLOO_C,
    k=BEVERLOO_K,
    g_m_s2=G_M_S2,
    exponent=BEVERLOO_EXPONENT,
):
    """Unvibrated flux Φ0 = C ρ_B g^½ (D − k d)^{5/2} [kg/s] (paper eq. 1).

    Zero where the hole is smaller than the empty annulus (D ≤ k d). Works on arrays.
    ``exponent`` is there to test the law (a fit with the exponent free): the gap is then
    measured in grain diameters, Φ0 = C ρ_B g^½ d^{5/2} (D/d − k)^n, so C stays dimensionless.
    """
    d = np.asarray(grain_diameter_m, float)
    gap_m = np.maximum(np.asarray(hole_diameter_m, float) - k * d, 0.0)
    if exponent == BEVERLOO_EXPONENT:
        out = c * bulk_density_kg_m3 * np.sqrt(g_m_s2) * gap_m**2.5
    else:
        out = c * bulk_density_kg_m3 * np.sqrt(g_m_s2) * d**2.5 * (gap_m / d) ** exponent
    return float(out) if np.ndim(out) == 0 else out


def angular_frequency_rad_s(frequency_hz):
    """ω = 2π f [rad/s] of a sinusoidal drive at f [Hz]."""
    out = 2.0 * np.pi * np.asarray(frequency_hz, float)
    return float(out) if np.ndim(out) == 0 else out


def amplitude_m(frequency_hz, gamma, g_m_s2=G_M_S2):
    """Peak displacement A = Γ g / ω² [m]."""
    out = np.asarray(gamma, float) * g_m_s2 / np.asarray(angular_frequency_rad_s(frequency_hz)) ** 2
    return float(out) if np.ndim(out) == 0 else out


def peak_velocity_m_s(frequency_hz, gamma, g_m_s2=G_M_S2):
    """Peak velocity v_max = A ω = Γ g / ω [m/s]."""
    out = np.asarray(gamma, float) * g_m_s2 / np.asarray(angular_frequency_rad_s(frequency_hz))
    return float(out) if np.ndim(out) == 0 else out


def gamma_from_amplitude(frequency_hz, amplitude_m_, g_m_s2=G_M_S2):
    """Γ = A ω² / g for a peak displacement A [m] at frequency f [Hz]."""
    out = np.asarray(amplitude_m_, float) * np.asarray(angular_frequency_rad_s(frequency_hz)) ** 2 / g_m_s2
    return float(out) if np.ndim(out) == 0 else out


def peak_velocity_from_amplitude(frequency_hz, amplitude_m_):
    """Peak velocity v_max = A ω [m/s] of a displacement A sin(ω t) [m] at frequency f [Hz]."""
    out = np.asarray(amplitude_m_, float) * np.asarray(angular_frequency_rad_s(frequency_hz))
    return float(out) if np.ndim(out) == 0 else out


def amplitude_from_vmax(frequency_hz, vmax_m_s):
    """Peak displacement A = v_max / ω [m] for a peak velocity v_max [m/s] at frequency f [Hz]."""
    out = np.asarray(vmax_m_s, float) / np.asarray(angular_frequency_rad_s(frequency_hz))
    return float(out) if np.ndim(out) == 0 else out


def gamma_from_vmax(frequency_hz, vmax_m_s, g_m_s2=G_M_S2):
    """Γ = v_max ω / g for a peak velocity v_max [m/s] at frequency f [Hz]."""
    out = np.asarray(vmax_m_s, float) * np.asarray(angular_frequency_rad_s(frequency_hz)) / g_m_s2
    return float(out) if np.ndim(out) == 0 else out


def frequency_from_vmax(vmax_m_s, gamma, g_m_s2=G_M_S2):
    """The frequency [Hz] at which acceleration Γ has peak velocity v_max: f = Γ g / (2π v_max)."""
    out = np.asarray(gamma, float) * g_m_s2 / (2.0 * np.pi * np.asarray(vmax_m_s, float))
    return float(out) if np.ndim(out) == 0 else out


def frequency_from_amplitude(amplitude_m_, gamma, g_m_s2=G_M_S2):
    """The frequency [Hz] at which acceleration Γ has peak displacement A: f = √(Γ g / A) / 2π."""
    out = np.sqrt(np.asarray(gamma, float) * g_m_s2 / np.asarray(amplitude_m_, float)) / (2.0 * np.pi)
    return float(out) if np.ndim(out) == 0 else out


def frequency_from_amplitude_and_vmax(amplitude_m_, vmax_m_s):
    """The frequency [Hz] of a drive with peak displacement A [m] and peak velocity v_max [m/s]:
    f = (v_max / A) / 2π."""
    out = np.asarray(vmax_m_s, float) / np.asarray(amplitude_m_, float) / (2.0 * np.pi)
    return float(out) if np.ndim(out) == 0 else out


def alpha_for_grain(grain_diameter_m, alpha_slope_per_mm=ALPHA_SLOPE_PER_MM):
    """Dilation parameter α ∝ d (paper, Fig. 4 inset): 21.3 for 0.91 mm, 46.8 for 2 mm."""
    return alpha_slope_per_mm * np.asarray(grain_diameter_m, float) * 1e3


def gap_ratio(vmax_m_s, alpha, grain_diameter_m, g_m_s2=G_M_S2):
    """Mean gap over grain diameter from the energy balance α m s g = m v_max² (paper eq. 2)."""
    return np.asarray(vmax_m_s, float) ** 2 / (alpha * g_m_s2 * np.asarray(grain_diameter_m, float))


def dilation_flux_ratio(vmax_m_s, alpha, grain_diameter_m, g_m_s2=G_M_S2):
    """The paper's law Φ/Φ0 = (1 + v_max²/(α g d))^-3 (eq. 5); this is what the fits use."""
    return (1.0 + gap_ratio(vmax_m_s, alpha, grain_diameter_m, g_m_s2)) ** -3


@lru_cache(maxsize=4096)
def _bed_rest_fraction_cached(gamma: float) -> float:
    if gamma <= 1.0:
        return 1.0
    phi0 = math.asin(1.0 / gamma)

    # Height of a completely inelastic bed above the floor, in units of A, against the
    # phase advanced since take-off (floor at sin φ, bed in free fall with g/(Aω²) = 1/Γ).
    def height(dphi: float) -> float:
        return math.sin(phi0) + math.cos(phi0) * dphi - dphi * dphi / (2.0 * gamma) - math.sin(phi0 + dphi)

    # The first landing: scan one cycle on a fine grid (all at once), then bisect its step.
    n = 4000
    step = 2.0 * math.pi / n
    x = np.arange(1, n + 1) * step
    below = np.flatnonzero(math.sin(phi0) + math.cos(phi0) * x - x * x / (2.0 * gamma) - np.sin(phi0 + x) < 0.0)
    if below.size == 0:
        return 0.0  # in flight for a whole cycle or longer: never rests
    i = int(below[0]) + 1
    a, b = (i - 1) * step, i * step
    for _ in range(60):
        mid = 0.5 * (a + b)
        if height(mid) > 0.0:
            a = mid
        else:
            b = mid
    return max(0.0, 1.0 - 0.5 * (a + b) / (2.0 * math.pi))


def bed_rest_fraction(gamma) -> float:
    """Fraction of each cycle a completely inelastic bed rests on the floor.

    Take-off when the floor's downward acceleration exceeds g (sin φ0 = 1/Γ), free flight,
    landing on the floor. 0.58 at Γ = 1.25, 0.43 at 1.5, 0.26 at 2, 0 above Γ ≈ 3.30; 1 for Γ ≤ 1.
    """
    return _bed_rest_fraction_cached(round(float(gamma), 9))


@dataclass(frozen=True, config=ConfigDict(extra="forbid", allow_inf_nan=False))
class ContinuumParameters:
    """Parameters of the continuum flux model: the paper's laws, extended.

    Extensions of the paper (each documented in README "Physics"):

    - ``saturation_knee_gap_ratio``/``saturation_max_gap_ratio``: the gap ratio s/d of eq. 2 is
      kept as is up to the knee and then rolls over smoothly (C¹, tanh) to a maximum, so that
      Φ/Φ0 flattens near s/d ≈ 0.4 as the paper observes while eq. 5 stays intact (within 1.2 %)
      below v_max = 0.3 m/s for 0.91 mm beads.
    - ``takeoff_reference_gamma``: below Γ = 2 the bed rests on the floor for part of each cycle
      (``bed_rest_fraction``) at its rest density; the part of the rest fraction in excess of
      the one at Γ = 2 (where the paper takes the bed as fluidized) flows at Φ0. Continuous
      at Γ = 2, and equal to Φ0 for Γ ≤ 1 (no dilation).
    - ``bed_mass_coefficient``: Φ ∝ 1 + c ln(layers / reference_layers), so the flux varies by
      4.6 % between 20 and 90 layers with the default (paper: under 10 %).
    - ``repeat_scatter_fraction``: repeat-to-repeat scatter of Φ (relative standard deviation),
      the "few %" of the paper's error bars.
    """

    beverloo_c: float = BEVERLOO_C
    beverloo_k: float = BEVERLOO_K
    alpha_slope_per_mm: float = ALPHA_SLOPE_PER_MM
    saturation_knee_gap_ratio: float = PLATEAU_GAP_RATIO
    saturation_max_gap_ratio: float = 0.55
    takeoff_reference_gamma: float = 2.0
    bed_mass_coefficient: float = 0.03
    reference_layers: float = 50.0
    repeat_scatter_fraction: float = 0.015
    g_m_s2: float = G_M_S2


def saturated_gap_ratio(raw_gap_ratio, knee: float, maximum: float):
    """s/d from eq. 2, rolled over smoothly above ``knee`` towards ``maximum`` (C¹)."""
    x = np.asarray(raw_gap_ratio, float)
    span = maximum - knee
    rolled = knee + span * np.tanh((x - knee) / span)
    return np.where(x <= knee, x, rolled)


def takeoff_weight(gamma, reference_gamma: float = 2.0) -> float:
    """Share of the flow at rest density because the bed sits on the floor (Γ < reference)."""
    gamma = float(gamma)
    if gamma >= reference_gamma:
        return 0.0
    ref = bed_rest_fraction(reference_gamma)
    return min(1.0, max(0.0, (bed_rest_fraction(gamma) - ref) / (1.0 - ref)))


def continuum_flux_ratio(
    frequency_hz: float,
    gamma: float,
    grain_diameter_m: float,
    params: ContinuumParameters = ContinuumParameters(),  # noqa: B008 - frozen; ruff names this module after the clone folder (root __init__.py)
) -> float:
    """Φ/Φ0 of the continuum model for a sinusoidal drive (1 when not vibrated)."""
    if frequency_hz <= 0.0 or gamma <= 0.0:
        return 1.0
    vmax = peak_velocity_m_s(frequency_hz, gamma, params.g_m_s2)
    alpha = alpha_for_grain(grain_diameter_m, params.alpha_slope_per_mm)
    raw = gap_ratio(vmax, alpha, grain_diameter_m, params.g_m_s2)
    s = float(saturated_gap_ratio(raw, params.saturation_knee_gap_ratio, params.saturation_max_gap_ratio))
    dilated = (1.0 + s) ** -3
    w = takeoff_weight(gamma, params.takeoff_reference_gamma)
    return w + (1.0 - w) * dilated


def bed_mass_factor(layers: float, params: ContinuumParameters = ContinuumParameters()) -> float:  # noqa: B008 - frozen, as above
    """Weak dependence of Φ on the bed's depth in grain layers (1 at ``reference_layers``)."""
    layers = max(float(layers), 1.0)
    return 1.0 + params.bed_mass_coefficient * math.log(layers / params.reference_layers)


def layer_mass_kg(
    grain_diameter_m: float,
    bulk_density_kg_m3: float = BULK_DENSITY_KG_M3,
    vessel_diameter_m: float = VESSEL_DIAMETER_M,
) -> float:
    """Mass of one grain layer in the vessel: ρ_B π R² d (24.8 g for 0.91 mm beads)."""
    return bulk_density_kg_m3 * math.pi * (vessel_diameter_m / 2.0) ** 2 * grain_diameter_m


def grain_mass_kg(grain_diameter_m: float, particle_density_kg_m3: float = PARTICLE_DENSITY_KG_M3) -> float:
    """Mass of one spherical grain (0.986 mg for a 0.91 mm glass bead)."""
    return particle_density_kg_m3 * math.pi * grain_diameter_m**3 / 6.0


def stream_impact_load_kg(flux_kg_s: float, fall_height_m: float, g_m_s2: float = G_M_S2) -> float:
    """Extra load on a balance of a stream landing after a free fall of ``fall_height_m``:
    the momentum flux Φ √(2 g h) over g, in kg (a balance reads force as mass)."""
    return flux_kg_s * math.sqrt(2.0 * g_m_s2 * fall_height_m) / g_m_s2


def beverloo_log_sensitivities(hole_diameter_m: float, grain_diameter_m: float, k: float = BEVERLOO_K):
    """∂ ln Φ0 / ∂D and ∂ ln Φ0 / ∂d [1/m] of Beverloo's law Φ0 ∝ (D − k d)^{5/2}:
    5/2 / (D − k d) and −5/2 k / (D − k d) (NaN where the hole cannot flow, D ≤ k d)."""
    gap_m = hole_diameter_m - k * grain_diameter_m
    if not gap_m > 0:
        return math.nan, math.nan
    return BEVERLOO_EXPONENT / gap_m, -BEVERLOO_EXPONENT * k / gap_m
