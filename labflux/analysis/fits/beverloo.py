"""Beverloo: C and k (and optionally the exponent) of Φ0 on the unvibrated points."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from labflux import physics
from labflux.analysis.columns import MEASURED, FluxColumns
from labflux.analysis.fits.cuts import MIN_BEVERLOO_HOLES, MIN_BEVERLOO_HOLES_FREE_EXPONENT
from labflux.analysis.fits.lsq import Estimate, json_number, point_sigma_kg_s, weighted_fit
from labflux.errors import UserError


@dataclass
class BeverlooFit:
    c: Estimate
    k: Estimate
    covariance: np.ndarray
    chi2_red: float
    dof: int
    n_points: int
    n_holes: int
    weighting: str
    grain_diameters_m: list[float]
    used: pd.Index  #: rows of the points table in the fit
    #: the exponent of (D/d − k): 5/2 held fixed (stderr 0), or fitted (``free_exponent``)
    n: Estimate = Estimate(physics.BEVERLOO_EXPONENT, 0.0)

    @property
    def free_exponent(self) -> bool:
        return self.covariance.shape[0] == 3

    def phi0(self, hole_diameter_m: float, grain_diameter_m: float, bulk_density_kg_m3: float) -> Estimate:
        """Φ0 from the fit, with the error propagated through the (C, k[, n]) covariance."""

        def f(p):
            n = p[2] if len(p) == 3 else physics.BEVERLOO_EXPONENT
            return physics.beverloo_flux_kg_s(
                hole_diameter_m, grain_diameter_m, bulk_density_kg_m3, p[0], p[1], exponent=n
            )

        p = [self.c.value, self.k.value] + ([self.n.value] if self.free_exponent else [])
        value = f(p)
        grad = np.zeros(len(p))
        for i, x in enumerate(p):
            h = 1e-6 * max(abs(x), 1e-3)
            up, down = list(p), list(p)
            up[i], down[i] = x + h, x - h
            grad[i] = (f(up) - f(down)) / (2 * h)
        return Estimate(value, float(math.sqrt(max(grad @ self.covariance @ grad, 0.0))))

    def as_json(self) -> dict:
        return {
            "chi2_red": json_number(self.chi2_red),
            "dof": self.dof,
            "n_points": self.n_points,
            "n_holes": self.n_holes,
            "weighting": self.weighting,
            "grain_diameter_m": [json_number(d) for d in self.grain_diameters_m],
            **({"exponent": self.n.as_json()} if self.free_exponent else {}),
        }


def fit_beverloo(points: pd.DataFrame, free_exponent: bool = False, flux: FluxColumns = MEASURED) -> BeverlooFit:
    """C and k of Φ0 = C ρ_B g^½ (D − k d)^{5/2} on the unvibrated points (ρ_B, d per point).

    With ``free_exponent`` the exponent n is fitted too, Φ0 = C ρ_B g^½ d^{5/2} (D/d − k)^n: the
    test of the law itself (the DEM's hole sweep, ``labflux bench dem beverloo``). ``flux``: which
    Φ it fits (``labflux analyze``: the depth-corrected one)."""
    rows = points[(~points["vibrated"]) & np.isfinite(points[flux.value]) & (points[flux.value] > 0)]
    holes = np.unique(np.round(rows["hole_diameter_m"].to_numpy() * 1e7))
    need = MIN_BEVERLOO_HOLES_FREE_EXPONENT if free_exponent else MIN_BEVERLOO_HOLES
    if holes.size < need:
        what = "C, k and the exponent" if free_exponent else "C and k"
        raise UserError(
            f"Beverloo fit refused: it needs unvibrated points (vibrated = false) at {need} or more "
            f"hole diameters to fit {what}; the runs have {holes.size}"
        )
    D = rows["hole_diameter_m"].to_numpy(float)
    d = rows["grain_diameter_m"].to_numpy(float)
    rho = rows["bulk_density_kg_m3"].to_numpy(float)
    y = rows[flux.value].to_numpy(float)
    sigma = point_sigma_kg_s(rows, flux)

    def model(x, c, k):
        return physics.beverloo_flux_kg_s(x[0], x[1], x[2], c, k)

    # Start from the straight line (Φ0 / ρ_B g^½)^{2/5} = C^{2/5} (D − k d).
    lin = (y / (rho * math.sqrt(physics.G_M_S2))) ** 0.4
    slope, intercept = np.polyfit(D, lin, 1)
    c0 = float(np.clip(max(slope, 1e-3) ** 2.5, 1e-4, 5.0))
    k0 = -intercept / (max(slope, 1e-3) * float(np.mean(d)))
    k0 = k0 if 0 < k0 < float(np.min(D / d)) else physics.BEVERLOO_K
    x = np.vstack([D, d, rho])
    try:
        popt, pcov, chi2_red, dof, weighting = weighted_fit(
            model, x, y, sigma, p0=[c0, k0], bounds=([1e-6, -10.0], [10.0, float(np.min(D / d))])
        )
        if free_exponent:  # from the 5/2 fit's C and k

            def model_n(x, c, k, n):
                return physics.beverloo_flux_kg_s(x[0], x[1], x[2], c, k, exponent=n)

            popt, pcov, chi2_red, dof, weighting = weighted_fit(
                model_n,
                x,
                y,
                sigma,
                p0=[popt[0], popt[1], physics.BEVERLOO_EXPONENT],
                bounds=([1e-6, -10.0, 0.5], [100.0, float(np.min(D / d)) - 1e-6, 6.0]),
            )
    except UserError as exc:
        raise UserError(f"Beverloo fit refused: {exc}") from None
    err = np.sqrt(np.diag(pcov))
    extra = {"n": Estimate(float(popt[2]), float(err[2]))} if free_exponent else {}
    return BeverlooFit(
        c=Estimate(float(popt[0]), float(err[0])),
        k=Estimate(float(popt[1]), float(err[1])),
        covariance=pcov,
        chi2_red=chi2_red,
        dof=dof,
        n_points=int(y.size),
        n_holes=int(holes.size),
        weighting=weighting,
        grain_diameters_m=sorted({float(x) for x in np.round(d, 9)}),
        used=rows.index,
        **extra,
    )
