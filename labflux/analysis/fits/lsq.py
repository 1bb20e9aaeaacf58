"""What every fit shares: an estimate with its standard error, the σ of a point, its floor, and
the weighted least-squares fit under the error policy of ``labflux.analysis.fits``."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.optimize import OptimizeWarning, curve_fit

from labflux.analysis.columns import MEASURED, FluxColumns
from labflux.errors import UserError


@dataclass(frozen=True)
class Estimate:
    value: float
    stderr: float

    def as_json(self) -> dict:
        return {"value": json_number(self.value), "stderr": json_number(self.stderr)}


def json_number(x):
    """A float for JSON: None for None, NaN and ±inf."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def point_sigma_kg_s(points: pd.DataFrame, flux: FluxColumns = MEASURED) -> np.ndarray:
    """σ of each point's mean ``flux`` (the measured Φ unless told): its SEM column if present,
    else std/√n (NaN if unknown)."""
    std = points[flux.std].to_numpy(float)
    n = points["n_repeats"].to_numpy(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        sem = np.where(n > 1, std / np.sqrt(n), np.nan)
    if flux.sem in points:
        given = points[flux.sem].to_numpy(float)
        sem = np.where(np.isfinite(given) & (given > 0), given, sem)
    return sem


#: A point's σ is floored at this share of the median relative σ of the fit's points.
SIGMA_FLOOR_OF_MEDIAN = 0.5


def floored_sigma(y, sigma) -> np.ndarray:
    """σ with a floor at ``SIGMA_FLOOR_OF_MEDIAN`` × the median relative σ × |y|.

    A standard deviation from five repeats is itself uncertain (±35 %), and now and then the
    repeats of one point agree by chance to a tenth of the true scatter; weighting by 1/σ²
    would then hand the fit to that point. The floor keeps every point's weight within a
    factor four of the typical one.
    """
    y = np.abs(np.asarray(y, float))
    sigma = np.asarray(sigma, float)
    rel = sigma / np.where(y > 0, y, np.nan)
    med = np.nanmedian(rel) if np.isfinite(rel).any() else np.nan
    if not np.isfinite(med):
        return sigma
    return np.maximum(sigma, SIGMA_FLOOR_OF_MEDIAN * med * y)


def weighted_fit(model, x, y, sigma, p0, bounds=(-np.inf, np.inf)):
    """curve_fit under the fits' error policy; returns (params, cov, chi2_red, dof, weighting)."""
    y = np.asarray(y, float)
    dof = y.size - len(p0)
    weighted = bool(np.all(np.isfinite(sigma)) and np.all(sigma > 0))
    if weighted:
        sigma = floored_sigma(y, sigma)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OptimizeWarning)
            if weighted:
                popt, pcov = curve_fit(
                    model, x, y, p0=p0, sigma=sigma, absolute_sigma=True, bounds=bounds, maxfev=20000
                )
            else:
                popt, pcov = curve_fit(model, x, y, p0=p0, bounds=bounds, maxfev=20000)
    except (RuntimeError, ValueError) as exc:
        raise UserError(f"the fit did not converge ({exc})") from None
    if not np.all(np.isfinite(pcov)):
        raise UserError("the points do not constrain the fit (its covariance is undefined)")
    resid = y - model(x, *popt)
    if weighted:
        chi2_red = float(np.sum((resid / sigma) ** 2) / dof) if dof > 0 else math.nan
        if math.isfinite(chi2_red) and chi2_red > 1.0:
            pcov = pcov * chi2_red
    else:
        chi2_red = math.nan
    return popt, pcov, chi2_red, dof, ("1/sem^2" if weighted else "unweighted")
