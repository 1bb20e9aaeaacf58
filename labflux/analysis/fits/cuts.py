"""The cuts of the dilation-law fit and the collapse measure (Γ at least, v_max at most) and the
fewest points each fit is made on. Light (no pandas, no scipy): the adaptive design plans with
these values, and ``labflux run`` asks ``fits_within_reach`` before it loads the analysis."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd

#: The paper's cuts for the dilation-law fit: fluidized (Γ ≥ 2) and low peak velocity.
DEFAULT_GAMMA_MIN = 2.0
DEFAULT_VMAX_MAX_M_S = 0.3
#: α of one grain size is fitted on at least this many points within the cuts.
MIN_ALPHA_POINTS = 3
#: Points at or above this many hole diameters are needed for a two-parameter Beverloo fit.
MIN_BEVERLOO_HOLES = 3
#: ... and for the fit with the exponent free as well (C, k, n).
MIN_BEVERLOO_HOLES_FREE_EXPONENT = 4
#: Points of one grain size needed for the collapse measure.
MIN_COLLAPSE_POINTS = 8
#: Slack on the cut values, so a point set at the cut (Γ = 2 within float noise) is kept.
CUT_TOL = 1e-9


def gamma_at_least(gamma: pd.Series, gamma_min: float) -> pd.Series:
    return gamma >= gamma_min - CUT_TOL


def vmax_at_most(vmax: pd.Series, vmax_max: float) -> pd.Series:
    return vmax <= vmax_max + CUT_TOL


def cut_text(gamma_min, vmax_max) -> str:
    """The cuts in words: "Γ ≥ 2 and v_max ≤ 0.3 m/s", or "no cut"."""
    parts = []
    if gamma_min is not None:
        parts.append(f"Γ ≥ {gamma_min:g}")
    if vmax_max is not None:
        parts.append(f"v_max ≤ {vmax_max:g} m/s")
    return " and ".join(parts) if parts else "no cut"


def fits_within_reach(
    rows: list[dict], gamma_min: float = DEFAULT_GAMMA_MIN, vmax_max: float = DEFAULT_VMAX_MAX_M_S
) -> list[str]:
    """The fits whose counts of points a run's summary ``rows`` meet, of "beverloo", "alpha" and
    "collapse": a necessary condition only (each fit asks more, e.g. a Φ0 reference), so an
    empty list means that no fit can be made and the analysis need not be loaded to say so."""

    def grain_key(row) -> int:
        return round(float(row["grain_diameter_m"]) * 1e7)

    def number(row, key) -> float:
        value = row.get(key)
        return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else float("nan")

    reach = []
    unvibrated_holes = {
        round(number(r, "hole_diameter_m") * 1e7) for r in rows if not r.get("vibrated") and number(r, "flux_kg_s") > 0
    }
    if len(unvibrated_holes) >= MIN_BEVERLOO_HOLES:
        reach.append("beverloo")
    vibrated = [r for r in rows if r.get("vibrated") and number(r, "gamma") >= gamma_min - CUT_TOL]
    in_alpha_cuts: dict[int, int] = {}
    by_grain: dict[int, int] = {}
    for r in vibrated:
        by_grain[grain_key(r)] = by_grain.get(grain_key(r), 0) + 1
        if number(r, "vmax_m_s") <= vmax_max + CUT_TOL:
            in_alpha_cuts[grain_key(r)] = in_alpha_cuts.get(grain_key(r), 0) + 1
    if any(n >= MIN_ALPHA_POINTS for n in in_alpha_cuts.values()):
        reach.append("alpha")
    if any(n >= MIN_COLLAPSE_POINTS for n in by_grain.values()):
        reach.append("collapse")
    return reach
