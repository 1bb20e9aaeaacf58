"""Every fit the points support, in order (Beverloo, Φ/Φ0, α, α against d, collapse), and
each one they cannot support with why."""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd

from labflux.analysis.columns import DEPTH_CORRECTED, FluxColumns
from labflux.analysis.fits.beverloo import BeverlooFit, fit_beverloo
from labflux.analysis.fits.collapse import CollapseResult, collapse_measure
from labflux.analysis.fits.cuts import DEFAULT_GAMMA_MIN, DEFAULT_VMAX_MAX_M_S
from labflux.analysis.fits.depth import correct_for_depth, correction_json
from labflux.analysis.fits.dilation import AlphaFit, SlopeResult, fit_alpha, fit_alpha_slope
from labflux.analysis.fits.lsq import json_number
from labflux.analysis.fits.reference import normalize
from labflux.errors import UserError


@dataclass
class Analysis:
    points: pd.DataFrame  #: normalised points table (all runs)
    beverloo: BeverlooFit | None = None
    alpha: list[AlphaFit] = field(default_factory=list)
    slope: SlopeResult | None = None
    collapse: CollapseResult | None = None
    collapse_all: CollapseResult | None = None  #: the same measure without the Γ cut
    refused: dict[str, str] = field(default_factory=dict)
    gamma_min: float | None = DEFAULT_GAMMA_MIN
    vmax_max: float | None = DEFAULT_VMAX_MAX_M_S
    flux: FluxColumns = DEPTH_CORRECTED  #: the Φ the fits, Φ0 and Φ/Φ0 are of

    def fits_json(self) -> dict:
        out: dict = {}
        if self.beverloo:
            out["C"] = self.beverloo.c.as_json()
            out["k"] = self.beverloo.k.as_json()
            out["beverloo"] = self.beverloo.as_json()
        if self.alpha:
            out["alpha"] = [a.as_json() for a in self.alpha]
        if self.slope:
            out["alpha_slope_per_mm"] = self.slope.slope_per_mm.as_json() | {
                "chi2_red": json_number(self.slope.chi2_red),
                "dof": self.slope.dof,
                "n_grain_sizes": self.slope.n_grain_sizes,
                "model": "alpha = slope * d[mm]",
            }
        if self.collapse:
            out["collapse"] = self.collapse.as_json()
            if self.collapse_all is not None and self.collapse_all.gamma_min != self.collapse.gamma_min:
                out["collapse"]["all_gamma"] = {
                    name: est.as_json() for name, est in self.collapse_all.scatter.items()
                } | {"n_points": self.collapse_all.n_points}
        sources = self.points.loc[self.points["vibrated"], "phi0_source"].dropna()
        out["flux"] = {"fitted": self.flux.words, "column": self.flux.value}
        out["phi0_source"] = sorted(set(sources))
        out["phi0"] = self.phi0_references()
        out["flux_ratio"] = self.flux_ratios()
        out["depth_correction"] = correction_json(self.points)
        out["cuts"] = {"gamma_min": json_number(self.gamma_min), "vmax_max_m_s": json_number(self.vmax_max)}
        out["refused"] = dict(self.refused)
        return out

    def phi0_references(self) -> list[dict]:
        """The Φ0 each setup's vibrated points are divided by, one entry a run and setup."""
        vib = self.points[self.points["vibrated"] & self.points[self.flux.phi0].notna()]
        out = []
        for (run_id, _), g in vib.groupby(["run_id", "setup_key"], sort=False):
            r = g.iloc[0]
            out.append(
                {
                    "run_id": run_id,
                    "hole_diameter_m": float(r["hole_diameter_m"]),
                    "grain_diameter_m": float(r["grain_diameter_m"]),
                    "value_kg_s": json_number(r[self.flux.phi0]),
                    "stderr_kg_s": json_number(r[self.flux.phi0_stderr]),
                    "flux": self.flux.words,
                    "source": r["phi0_source"],
                }
            )
        return out

    def flux_ratios(self) -> list[dict]:
        """Φ/Φ0 of every vibrated point with a reference, with its propagated standard error."""
        vib = self.points[self.points["vibrated"] & self.points["ratio"].notna()]
        return [
            {
                "run_id": r["run_id"],
                "point": int(r["point"]),
                "frequency_hz": float(r["frequency_hz"]),
                "gamma": float(r["gamma"]),
                "vmax_m_s": float(r["vmax_m_s"]),
                "value": json_number(r["ratio"]),
                "stderr": json_number(r["ratio_err"]),
            }
            for _, r in vib.iterrows()
        ]


def analyse(
    points: pd.DataFrame,
    gamma_min: float | None = DEFAULT_GAMMA_MIN,
    vmax_max: float | None = DEFAULT_VMAX_MAX_M_S,
    collapse_gamma_min: float | None = DEFAULT_GAMMA_MIN,
) -> Analysis:
    """Every fit the points support, of the depth-corrected Φ; each one they cannot support is
    in ``refused`` with why."""
    refused: dict[str, str] = {}
    flux = DEPTH_CORRECTED
    points = correct_for_depth(points)
    bev = None
    try:
        bev = fit_beverloo(points, flux=flux)
    except UserError as exc:
        refused["beverloo"] = str(exc)
    norm = normalize(points, bev, flux)
    result = Analysis(points=norm, beverloo=bev, refused=refused, gamma_min=gamma_min, vmax_max=vmax_max, flux=flux)
    if not norm["vibrated"].any():
        refused["alpha"] = "α fit refused: the runs have no vibrated point"
        refused["collapse"] = "collapse measure refused: the runs have no vibrated point"
        return result
    try:
        result.alpha, notes = fit_alpha(norm, gamma_min, vmax_max)
        if notes:
            refused["alpha"] = "; ".join(notes)
    except UserError as exc:
        refused["alpha"] = str(exc)
    if len(result.alpha) >= 2:
        result.slope = fit_alpha_slope(result.alpha)
    elif result.alpha:
        refused["alpha_slope_per_mm"] = (
            "α-against-d slope refused: it needs α at 2 or more grain sizes; the runs give 1"
        )
    try:
        result.collapse = collapse_measure(norm, collapse_gamma_min)
    except UserError as exc:
        refused["collapse"] = str(exc)
    if collapse_gamma_min is not None:
        try:
            result.collapse_all = collapse_measure(norm, None)
        except UserError:
            pass
    return result
