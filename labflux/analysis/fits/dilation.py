"""The dilation law: α of Φ/Φ0 = (1 + v_max²/(α g d))^-3 per grain size on the cut points,
and α against d."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from labflux import physics
from labflux.analysis.fits.cuts import (
    DEFAULT_GAMMA_MIN,
    DEFAULT_VMAX_MAX_M_S,
    MIN_ALPHA_POINTS,
    cut_text,
    gamma_at_least,
    vmax_at_most,
)
from labflux.analysis.fits.lsq import Estimate, json_number, weighted_fit
from labflux.analysis.fits.reference import require_references
from labflux.errors import UserError


@dataclass
class AlphaFit:
    grain_diameter_m: float
    alpha: Estimate
    stderr_stat: float
    stderr_phi0: float
    chi2_red: float
    dof: int
    n_points: int
    gamma_min: float | None
    vmax_max_m_s: float | None
    weighting: str
    used: pd.Index

    def as_json(self) -> dict:
        return {
            "grain_diameter_m": json_number(self.grain_diameter_m),
            "value": json_number(self.alpha.value),
            "stderr": json_number(self.alpha.stderr),
            "stderr_stat": json_number(self.stderr_stat),
            "stderr_phi0": json_number(self.stderr_phi0),
            "chi2_red": json_number(self.chi2_red),
            "dof": self.dof,
            "n_points": self.n_points,
            "gamma_min": json_number(self.gamma_min),
            "vmax_max_m_s": json_number(self.vmax_max_m_s),
            "weighting": self.weighting,
        }


@dataclass
class SlopeResult:
    slope_per_mm: Estimate
    chi2_red: float
    dof: int
    n_grain_sizes: int


def _alpha_cut(norm: pd.DataFrame, gamma_min: float | None, vmax_max: float | None) -> pd.Series:
    keep = norm["vibrated"] & np.isfinite(norm["ratio"]) & (norm["ratio"] > 0) & (norm["vmax_m_s"] > 0)
    if gamma_min is not None:
        keep &= gamma_at_least(norm["gamma"], gamma_min)
    if vmax_max is not None:
        keep &= vmax_at_most(norm["vmax_m_s"], vmax_max)
    return keep


def _fit_alpha_once(rows: pd.DataFrame, ratio: np.ndarray, d: float):
    v = rows["vmax_m_s"].to_numpy(float)
    sigma = rows["ratio_sem"].to_numpy(float)

    def model(x, alpha):
        return physics.dilation_flux_ratio(x, alpha, d)

    # Start from the straight line r^(-1/3) − 1 = v²/(α g d) through the origin.
    x = v**2 / (physics.G_M_S2 * d)
    yl = ratio ** (-1.0 / 3.0) - 1.0
    inv = float(np.sum(x * yl) / np.sum(x * x)) if np.sum(x * x) > 0 else 0.0
    a0 = 1.0 / inv if inv > 0 else physics.alpha_for_grain(d)
    a0 = float(np.clip(a0, 1e-2, 1e5))
    return weighted_fit(model, v, ratio, sigma, p0=[a0], bounds=([1e-3], [1e7]))


def fit_alpha(
    norm: pd.DataFrame,
    gamma_min: float | None = DEFAULT_GAMMA_MIN,
    vmax_max: float | None = DEFAULT_VMAX_MAX_M_S,
) -> tuple[list[AlphaFit], list[str]]:
    """α of Φ/Φ0 = (1 + v_max²/(α g d))^-3 for each grain size, on the cut points.

    Returns the fits and the reasons grain sizes were refused; raises UserError when no grain
    size can be fitted.
    """
    vib = norm[norm["vibrated"]]
    if vib.empty:
        raise UserError("α fit refused: the runs have no vibrated point")
    if gamma_min is not None and not gamma_at_least(vib["gamma"], gamma_min).any():
        raise UserError(
            f"α fit refused: no vibrated point with Γ ≥ {gamma_min:g} (the dilation law holds for a fluidized bed); "
            f"the runs reach Γ = {vib['gamma'].max():g}"
        )
    require_references(norm)
    keep = _alpha_cut(norm, gamma_min, vmax_max)
    fits, refused = [], []
    for _, grp_all in vib.groupby(np.round(vib["grain_diameter_m"] * 1e7)):
        d = float(grp_all["grain_diameter_m"].iloc[0])
        grp = norm.loc[grp_all.index[keep.loc[grp_all.index].to_numpy()]]
        if len(grp) < MIN_ALPHA_POINTS:
            refused.append(
                f"α fit for d = {d * 1e3:g} mm refused: {len(grp)} point(s) with a Φ0 reference and "
                f"{cut_text(gamma_min, vmax_max)}; it needs at least {MIN_ALPHA_POINTS}"
            )
            continue
        ratio = grp["ratio"].to_numpy(float)
        try:
            popt, pcov, chi2_red, dof, weighting = _fit_alpha_once(grp, ratio, d)
        except UserError as exc:
            refused.append(f"α fit for d = {d * 1e3:g} mm refused: {exc}")
            continue
        alpha = float(popt[0])
        stat = float(math.sqrt(pcov[0, 0]))
        # The reference Φ0 is common to its hole's points: move each by its stderr, refit.
        sys2 = 0.0
        for key, sub in grp.groupby("phi0_ref"):
            rel = float(sub["phi0_rel_err"].iloc[0])
            if not math.isfinite(rel) or rel <= 0:
                continue
            shifted = ratio.copy()
            mask = (grp["phi0_ref"] == key).to_numpy()
            shifted[mask] = ratio[mask] / (1.0 + rel)
            p_shift = _fit_alpha_once(grp, shifted, d)[0]
            sys2 += (float(p_shift[0]) - alpha) ** 2
        sys = math.sqrt(sys2)
        fits.append(
            AlphaFit(
                grain_diameter_m=d,
                alpha=Estimate(alpha, math.sqrt(stat**2 + sys2)),
                stderr_stat=stat,
                stderr_phi0=sys,
                chi2_red=chi2_red,
                dof=dof,
                n_points=len(grp),
                gamma_min=gamma_min,
                vmax_max_m_s=vmax_max,
                weighting=weighting,
                used=grp.index,
            )
        )
    if not fits:
        raise UserError("; ".join(refused))
    return fits, refused


def fit_alpha_slope(alpha_fits: list[AlphaFit]) -> SlopeResult:
    """Slope of α = slope × d[mm] (α ∝ d, the paper's Fig. 4 inset), weighted by α's stderr."""
    if len(alpha_fits) < 2:
        raise UserError(
            f"α-against-d slope refused: it needs α at 2 or more grain sizes; the runs give {len(alpha_fits)}"
        )
    d = np.array([f.grain_diameter_m for f in alpha_fits])
    a = np.array([f.alpha.value for f in alpha_fits])
    s = np.array([f.alpha.stderr for f in alpha_fits])

    def model(x, slope):
        return physics.alpha_for_grain(x, slope)

    p0 = [float(np.sum(a * d * 1e3) / np.sum((d * 1e3) ** 2))]
    try:
        popt, pcov, chi2_red, dof, _ = weighted_fit(model, d, a, s, p0=p0)
    except UserError as exc:
        raise UserError(f"α-against-d slope refused: {exc}") from None
    return SlopeResult(Estimate(float(popt[0]), float(math.sqrt(pcov[0, 0]))), chi2_red, dof, len(alpha_fits))
