"""Closed forms of the Hertz–Mindlin contact with restitution damping (reference dem.md).

These are the LIGGGHTS ``hertz`` / ``tangential history`` formulas, so a scene compares with
LIGGGHTS one to one. The kernels in ``kernels.py`` use the same expressions per contact; this
module gives the pair constants, the time scales that bound dt, and the two-body closed forms
the tests check against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from labflux.errors import UserError

#: Highest dt allowed as a fraction of the Rayleigh time (LIGGGHTS's scenes run at 26 %;
#: above about 35 % the restitution of an impact drifts, see ``bench dem stress``).
RAYLEIGH_FRACTION_LIMIT = 0.30
#: Fewest steps a Hertz contact at the scene's impact speed may take.
MIN_STEPS_PER_CONTACT = 10
#: Fraction of the Rayleigh time and steps per contact used when a scene leaves dt unset.
RAYLEIGH_FRACTION_DEFAULT = 0.20
STEPS_PER_CONTACT_DEFAULT = 20


def beta_from_restitution(e: float) -> float:
    """β = ln e / √(ln² e + π²) (negative for e < 1, zero for e = 1)."""
    if e >= 1.0:
        return 0.0
    le = math.log(e)
    return le / math.sqrt(le * le + math.pi * math.pi)


def effective_modulus(e_pa: float, nu: float) -> float:
    """E* for two bodies of the same material: 1/E* = 2 (1 − ν²) / E."""
    return e_pa / (2.0 * (1.0 - nu * nu))


def effective_shear_modulus(e_pa: float, nu: float) -> float:
    """G* for two bodies of the same material: 1/G* = 2 · 2 (2 − ν)(1 + ν) / E."""
    return e_pa / (4.0 * (2.0 - nu) * (1.0 + nu))


def rayleigh_time_s(radius_m: float, density: float, e_pa: float, nu: float) -> float:
    """t_R = π r √(ρ/G) / (0.1631 ν + 0.8766), G = E / (2 (1 + ν))."""
    g = e_pa / (2.0 * (1.0 + nu))
    return math.pi * radius_m * math.sqrt(density / g) / (0.1631 * nu + 0.8766)


def hertz_contact_time_s(m_eff: float, r_eff: float, e_eff: float, v_impact: float) -> float:
    """Undamped Hertz contact duration t_H = 2.87 (m*² / (R* E*² v))^{1/5}."""
    return 2.87 * (m_eff * m_eff / (r_eff * e_eff * e_eff * max(v_impact, 1e-9))) ** 0.2


def max_overlap_m(m_eff: float, r_eff: float, e_eff: float, v_impact: float) -> float:
    """Largest undamped Hertz overlap δ_max = (15 m* v² / (16 E* √R*))^{2/5}."""
    return (15.0 * m_eff * v_impact**2 / (16.0 * e_eff * math.sqrt(r_eff))) ** 0.4


@dataclass(frozen=True)
class TimeScales:
    rayleigh_s: float
    hertz_s: float
    impact_speed_m_s: float

    def limit_dt_s(self) -> float:
        """Largest dt that is accepted."""
        return min(RAYLEIGH_FRACTION_LIMIT * self.rayleigh_s, self.hertz_s / MIN_STEPS_PER_CONTACT)

    def default_dt_s(self) -> float:
        """The cheapest dt that keeps the usual margins (20 % of t_R, 20 steps a contact)."""
        return min(RAYLEIGH_FRACTION_DEFAULT * self.rayleigh_s, self.hertz_s / STEPS_PER_CONTACT_DEFAULT)


def time_scales(radius_min_m: float, density: float, e_pa: float, nu: float, v_impact: float) -> TimeScales:
    """Time scales of the smallest grain pair at impact speed ``v_impact`` (grain on grain)."""
    m = density * 4.0 / 3.0 * math.pi * radius_min_m**3
    e_eff = effective_modulus(e_pa, nu)
    return TimeScales(
        rayleigh_s=rayleigh_time_s(radius_min_m, density, e_pa, nu),
        hertz_s=hertz_contact_time_s(0.5 * m, 0.5 * radius_min_m, e_eff, v_impact),
        impact_speed_m_s=v_impact,
    )


def check_dt(dt_s: float, scales: TimeScales, where: str = "scene") -> None:
    """Refuse a dt that cannot resolve the contacts (raises UserError naming the bound)."""
    if not (dt_s > 0.0 and math.isfinite(dt_s)):
        raise UserError(f"{where}: dt_s must be a positive number, got {dt_s!r}")
    fr = dt_s / scales.rayleigh_s
    steps = scales.hertz_s / dt_s
    if fr > RAYLEIGH_FRACTION_LIMIT:
        raise UserError(
            f"{where}: dt_s = {dt_s:.3g} s is unstable: {100 * fr:.0f} % of the Rayleigh time "
            f"{scales.rayleigh_s:.3g} s (allowed up to {100 * RAYLEIGH_FRACTION_LIMIT:.0f} %, "
            f"i.e. dt_s <= {scales.limit_dt_s():.3g} s)"
        )
    if steps < MIN_STEPS_PER_CONTACT:
        raise UserError(
            f"{where}: dt_s = {dt_s:.3g} s is unstable: a Hertz contact at "
            f"{scales.impact_speed_m_s:.3g} m/s lasts {scales.hertz_s:.3g} s = {steps:.1f} steps "
            f"(at least {MIN_STEPS_PER_CONTACT} required, i.e. dt_s <= {scales.limit_dt_s():.3g} s)"
        )
