"""The paper's fits: Beverloo C and k, Φ/Φ0, the dilation parameter α, α against d, and a
collapse measure.

The model functions come from ``labflux.physics`` (defined once, shared with the simulator).

Weights and errors, one policy for every fit:

- A point's flux is the mean of its repeats; its statistical uncertainty is the standard
  error of that mean, σ = std/√n (``flux_sem_kg_s``), the paper's error bar (std) over √n.
  Fits weight by 1/σ², with σ floored at half the median relative σ of the fit's points (a
  std from five repeats is itself uncertain; see ``floored_sigma``).
- Standard errors come from the covariance with those absolute σ, multiplied by √(χ²/dof)
  when χ²/dof > 1 (the Birge ratio: scatter beyond the error bars widens the errors, it
  never narrows them). χ²/dof is reported with every fit.
- Where a point's σ is missing (one repeat), the fit is unweighted and its errors come from
  the residual scatter alone; ``weighting`` says which.
- Φ/Φ0 carries the uncertainty of its reference Φ0 separately: it is common to every point
  of one hole and grains, so the α fit uses the points' own σ and adds the shift of α when
  each reference moves by its standard error, in quadrature (``stderr_phi0``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.optimize import OptimizeWarning, curve_fit

from labflux import physics
from labflux.errors import UserError

#: The paper's cuts for the dilation-law fit: fluidized (Γ ≥ 2) and low peak velocity.
DEFAULT_GAMMA_MIN = 2.0
DEFAULT_VMAX_MAX_M_S = 0.3
#: Points at or above this many hole diameters are needed for a two-parameter Beverloo fit.
MIN_BEVERLOO_HOLES = 3
#: ... and for the fit with the exponent free as well (C, k, n).
MIN_BEVERLOO_HOLES_FREE_EXPONENT = 4
#: Points needed for the one-parameter α fit of one grain size.
MIN_ALPHA_POINTS = 3
#: Share of the points in each local fit of the master curve (collapse measure).
COLLAPSE_SPAN = 0.25
#: Points of one grain size needed for the collapse measure.
MIN_COLLAPSE_POINTS = 8

_TOL = 1e-9


@dataclass(frozen=True)
class Estimate:
    value: float
    stderr: float

    def as_json(self) -> dict:
        return {"value": _num(self.value), "stderr": _num(self.stderr)}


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
            return physics.beverloo_flux_kg_s(hole_diameter_m, grain_diameter_m, bulk_density_kg_m3, p[0], p[1],
                                              exponent=n)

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
            "chi2_red": _num(self.chi2_red),
            "dof": self.dof,
            "n_points": self.n_points,
            "n_holes": self.n_holes,
            "weighting": self.weighting,
            "grain_diameter_m": [_num(d) for d in self.grain_diameters_m],
            **({"exponent": self.n.as_json()} if self.free_exponent else {}),
        }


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
            "grain_diameter_m": _num(self.grain_diameter_m),
            "value": _num(self.alpha.value),
            "stderr": _num(self.alpha.stderr),
            "stderr_stat": _num(self.stderr_stat),
            "stderr_phi0": _num(self.stderr_phi0),
            "chi2_red": _num(self.chi2_red),
            "dof": self.dof,
            "n_points": self.n_points,
            "gamma_min": _num(self.gamma_min),
            "vmax_max_m_s": _num(self.vmax_max_m_s),
            "weighting": self.weighting,
        }


@dataclass
class SlopeResult:
    slope_per_mm: Estimate
    chi2_red: float
    dof: int
    n_grain_sizes: int


@dataclass
class CollapseResult:
    """Weighted r.m.s. scatter of Φ/Φ0 about a smooth master curve, per abscissa."""

    scatter: dict[str, Estimate]
    n_points: int
    gamma_min: float | None
    span: float
    residuals: dict[str, np.ndarray] = field(default_factory=dict)
    master: dict[str, np.ndarray] = field(default_factory=dict)
    used: pd.Index | None = None
    note: str | None = None

    def as_json(self) -> dict:
        out = {name: est.as_json() for name, est in self.scatter.items()}
        out.update(
            n_points=self.n_points,
            gamma_min=_num(self.gamma_min),
            span=self.span,
            measure="weighted r.m.s. of Φ/Φ0 about a leave-one-out local-linear master curve in log x",
        )
        if self.note:
            out["note"] = self.note
        return out


def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def point_sigma_kg_s(points: pd.DataFrame) -> np.ndarray:
    """σ of each point's mean flux: ``flux_sem_kg_s`` if present, else std/√n (NaN if unknown)."""
    std = points["flux_std_kg_s"].to_numpy(float)
    n = points["n_repeats"].to_numpy(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        sem = np.where(n > 1, std / np.sqrt(n), np.nan)
    if "flux_sem_kg_s" in points:
        given = points["flux_sem_kg_s"].to_numpy(float)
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


def _weighted_fit(model, x, y, sigma, p0, bounds=(-np.inf, np.inf)):
    """curve_fit under the module's error policy; returns (params, cov, chi2_red, dof, weighting)."""
    y = np.asarray(y, float)
    dof = y.size - len(p0)
    weighted = bool(np.all(np.isfinite(sigma)) and np.all(sigma > 0))
    if weighted:
        sigma = floored_sigma(y, sigma)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OptimizeWarning)
            if weighted:
                popt, pcov = curve_fit(model, x, y, p0=p0, sigma=sigma, absolute_sigma=True, bounds=bounds, maxfev=20000)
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


# --------------------------------------------------------------------------------------------
# Beverloo


def fit_beverloo(points: pd.DataFrame, free_exponent: bool = False) -> BeverlooFit:
    """C and k of Φ0 = C ρ_B g^½ (D − k d)^{5/2} on the unvibrated points (ρ_B, d per point).

    With ``free_exponent`` the exponent n is fitted too, Φ0 = C ρ_B g^½ d^{5/2} (D/d − k)^n: the
    test of the law itself (the DEM's hole sweep, ``labflux bench dem beverloo``)."""
    rows = points[(~points["vibrated"]) & np.isfinite(points["flux_kg_s"]) & (points["flux_kg_s"] > 0)]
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
    y = rows["flux_kg_s"].to_numpy(float)
    sigma = point_sigma_kg_s(rows)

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
        popt, pcov, chi2_red, dof, weighting = _weighted_fit(
            model, x, y, sigma, p0=[c0, k0], bounds=([1e-6, -10.0], [10.0, float(np.min(D / d))])
        )
        if free_exponent:  # from the 5/2 fit's C and k
            def model_n(x, c, k, n):
                return physics.beverloo_flux_kg_s(x[0], x[1], x[2], c, k, exponent=n)

            popt, pcov, chi2_red, dof, weighting = _weighted_fit(
                model_n, x, y, sigma, p0=[popt[0], popt[1], physics.BEVERLOO_EXPONENT],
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


# --------------------------------------------------------------------------------------------
# Φ/Φ0


def _pooled_reference(y: np.ndarray, sem: np.ndarray) -> tuple[float, float]:
    if np.all(np.isfinite(sem) & (sem > 0)):
        w = 1.0 / sem**2
        return float(np.sum(w * y) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w)))
    return float(np.mean(y)), (float(np.std(y, ddof=1) / math.sqrt(y.size)) if y.size > 1 else math.nan)


def phi0_references(points: pd.DataFrame) -> tuple[dict, dict]:
    """Φ0 of each hole-and-grains pair from its unvibrated points (inverse-variance mean):
    per run, keyed (run_id, setup_key), and over all runs, keyed setup_key."""
    rows = points[(~points["vibrated"]) & np.isfinite(points["flux_kg_s"]) & (points["flux_kg_s"] > 0)]
    sem_all = point_sigma_kg_s(rows)
    per_run, pooled = {}, {}
    for keys, table in ((["run_id", "setup_key"], per_run), (["setup_key"], pooled)):
        for key, grp in rows.groupby(keys if len(keys) > 1 else keys[0]):
            sem = sem_all[rows.index.get_indexer(grp.index)]
            value, stderr = _pooled_reference(grp["flux_kg_s"].to_numpy(float), sem)
            table[key] = {"value": value, "stderr": stderr, "n_points": int(len(grp))}
    return per_run, pooled


def normalize(points: pd.DataFrame, beverloo: BeverlooFit | None = None) -> pd.DataFrame:
    """Φ/Φ0 for every point, with Φ0 from the unvibrated points of the same hole and grains
    (of the same run when it has them, else of the other runs), or else from the Beverloo fit
    (only for grain sizes the fit saw).

    Adds ``phi0_kg_s``, ``phi0_stderr_kg_s``, ``phi0_source`` ("unvibrated", "unvibrated,
    other runs", "beverloo" or None), ``phi0_ref`` (which reference: points sharing it share
    its error), ``ratio``, ``ratio_err`` (the error bar: the point's std and Φ0's stderr
    propagated), ``ratio_sem`` (the point's own σ of the mean, for weighting) and
    ``phi0_rel_err``.
    """
    out = points.copy()
    per_run, pooled = phi0_references(points)
    phi0 = np.full(len(out), np.nan)
    phi0_err = np.full(len(out), np.nan)
    source: list[str | None] = [None] * len(out)
    ref_id: list[str | None] = [None] * len(out)
    fitted_d = {round(x * 1e7) for x in beverloo.grain_diameters_m} if beverloo else set()
    for i, (run_id, key, D, d, rho) in enumerate(
        zip(out["run_id"], out["setup_key"], out["hole_diameter_m"], out["grain_diameter_m"], out["bulk_density_kg_m3"])
    ):
        if (run_id, key) in per_run:
            ref = per_run[(run_id, key)]
            phi0[i], phi0_err[i], source[i], ref_id[i] = ref["value"], ref["stderr"], "unvibrated", f"{run_id}:{key}"
        elif key in pooled:
            ref = pooled[key]
            phi0[i], phi0_err[i], source[i], ref_id[i] = ref["value"], ref["stderr"], "unvibrated, other runs", f"*:{key}"
        elif beverloo is not None and key[1] in fitted_d:
            est = beverloo.phi0(D, d, rho)
            if est.value > 0:
                phi0[i], phi0_err[i], source[i], ref_id[i] = est.value, est.stderr, "beverloo", "beverloo"
    flux = out["flux_kg_s"].to_numpy(float)
    std = out["flux_std_kg_s"].to_numpy(float)
    sem = point_sigma_kg_s(out)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = flux / phi0
        rel0 = phi0_err / phi0
        out["ratio"] = ratio
        out["ratio_err"] = np.abs(ratio) * np.sqrt((std / flux) ** 2 + np.nan_to_num(rel0) ** 2)
        out["ratio_sem"] = np.abs(ratio) * sem / flux
    out["phi0_kg_s"] = phi0
    out["phi0_stderr_kg_s"] = phi0_err
    out["phi0_rel_err"] = rel0
    out["phi0_source"] = source
    out["phi0_ref"] = ref_id
    return out


def require_references(norm: pd.DataFrame) -> None:
    """Refuse when no vibrated point has a Φ0 reference, naming the setups that lack one."""
    vib = norm[norm["vibrated"]]
    if vib.empty:
        raise UserError("Φ/Φ0 refused: the runs have no vibrated point")
    if vib["phi0_source"].notna().any():
        return
    missing = sorted({(round(D * 1e3, 3), round(d * 1e3, 3)) for D, d in zip(vib["hole_diameter_m"], vib["grain_diameter_m"])})
    names = ", ".join(f"D = {D:g} mm with d = {d:g} mm" for D, d in missing)
    raise UserError(
        f"Φ/Φ0 refused: no Φ0 reference for {names}; add an unvibrated point (vibrated = false) for that hole "
        f"and grains, or a run with unvibrated points at {MIN_BEVERLOO_HOLES}+ hole diameters for a Beverloo fit"
    )


# --------------------------------------------------------------------------------------------
# α


def _alpha_cut(norm: pd.DataFrame, gamma_min: float | None, vmax_max: float | None) -> pd.Series:
    keep = norm["vibrated"] & np.isfinite(norm["ratio"]) & (norm["ratio"] > 0) & (norm["vmax_m_s"] > 0)
    if gamma_min is not None:
        keep &= norm["gamma"] >= gamma_min - _TOL
    if vmax_max is not None:
        keep &= norm["vmax_m_s"] <= vmax_max + _TOL
    return keep


def _cut_text(gamma_min, vmax_max) -> str:
    parts = []
    if gamma_min is not None:
        parts.append(f"Γ ≥ {gamma_min:g}")
    if vmax_max is not None:
        parts.append(f"v_max ≤ {vmax_max:g} m/s")
    return " and ".join(parts) if parts else "no cut"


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
    return _weighted_fit(model, v, ratio, sigma, p0=[a0], bounds=([1e-3], [1e7]))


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
    if gamma_min is not None and not (vib["gamma"] >= gamma_min - _TOL).any():
        raise UserError(
            f"α fit refused: no vibrated point with Γ ≥ {gamma_min:g} (the dilation law holds for a fluidized bed); "
            f"the runs reach Γ = {vib['gamma'].max():g}"
        )
    require_references(norm)
    keep = _alpha_cut(norm, gamma_min, vmax_max)
    fits, refused = [], []
    for d_key, grp_all in vib.groupby(np.round(vib["grain_diameter_m"] * 1e7)):
        d = float(grp_all["grain_diameter_m"].iloc[0])
        grp = norm.loc[grp_all.index[keep.loc[grp_all.index].to_numpy()]]
        if len(grp) < MIN_ALPHA_POINTS:
            refused.append(
                f"α fit for d = {d * 1e3:g} mm refused: {len(grp)} point(s) with a Φ0 reference and "
                f"{_cut_text(gamma_min, vmax_max)}; it needs at least {MIN_ALPHA_POINTS}"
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
        popt, pcov, chi2_red, dof, _ = _weighted_fit(model, d, a, s, p0=p0)
    except UserError as exc:
        raise UserError(f"α-against-d slope refused: {exc}") from None
    return SlopeResult(Estimate(float(popt[0]), float(math.sqrt(pcov[0, 0]))), chi2_red, dof, len(alpha_fits))


# --------------------------------------------------------------------------------------------
# Collapse


COLLAPSE_VARIABLES = {"vmax": "vmax_m_s", "amplitude": "amplitude_m", "gamma": "gamma"}


def _loo_master_curve(logx: np.ndarray, y: np.ndarray, w: np.ndarray, span: float) -> np.ndarray:
    """Leave-one-out local-linear (tricube) prediction of y at each point from its neighbours."""
    n = logx.size
    k = min(n - 1, max(4, int(math.ceil(span * (n - 1)))))
    pred = np.empty(n)
    for i in range(n):
        dist = np.abs(logx - logx[i])
        dist[i] = np.inf
        nb = np.argsort(dist, kind="stable")[:k]
        h = dist[nb].max() * 1.000001 + 1e-12
        ww = w[nb] * (1.0 - (dist[nb] / h) ** 3) ** 3
        if ww.sum() <= 0:
            ww = w[nb]
        xm = np.sum(ww * logx[nb]) / ww.sum()
        ym = np.sum(ww * y[nb]) / ww.sum()
        sxx = np.sum(ww * (logx[nb] - xm) ** 2)
        slope = np.sum(ww * (logx[nb] - xm) * (y[nb] - ym)) / sxx if sxx > 1e-12 * ww.sum() else 0.0
        pred[i] = ym + slope * (logx[i] - xm)
    return pred


def collapse_measure(norm: pd.DataFrame, gamma_min: float | None = None, span: float = COLLAPSE_SPAN) -> CollapseResult:
    """How tightly Φ/Φ0 gathers on one curve against v_max, A and Γ.

    For each abscissa x and each grain size (α ∝ d, so grain sizes have their own curves), a
    smooth master curve through Φ/Φ0 against log x (local linear, tricube, ``span`` of the
    points in each local fit) predicts each point from the others (leave one out, so the curve
    cannot chase a point). The measure is the r.m.s. residual, pooled over grain sizes and
    weighted by 1/(error bar)², in units of Φ/Φ0, with a jackknife standard error. The same
    smoother and the same points serve all three abscissae. Smaller is tighter.
    """
    keep = norm["vibrated"] & np.isfinite(norm["ratio"]) & (norm["vmax_m_s"] > 0) & (norm["amplitude_m"] > 0)
    if gamma_min is not None:
        keep &= norm["gamma"] >= gamma_min - _TOL
    rows = norm[keep]
    groups = [g for _, g in rows.groupby(np.round(rows["grain_diameter_m"] * 1e7)) if len(g) >= MIN_COLLAPSE_POINTS]
    if not groups:
        cut = f" and Γ ≥ {gamma_min:g}" if gamma_min is not None else ""
        raise UserError(
            f"collapse measure refused: it needs {MIN_COLLAPSE_POINTS} or more vibrated points of one grain size "
            f"with a Φ0 reference{cut}; the runs have {len(rows)} in all"
        )
    used = pd.Index(np.concatenate([g.index.to_numpy() for g in groups]))
    rows = norm.loc[used]
    y = rows["ratio"].to_numpy(float)
    err = rows["ratio_err"].to_numpy(float)
    w = 1.0 / err**2 if np.all(np.isfinite(err) & (err > 0)) else np.ones_like(y)
    scatter, residuals, master = {}, {}, {}
    bounds = np.cumsum([0] + [len(g) for g in groups])
    for name, col in COLLAPSE_VARIABLES.items():
        logx = np.log10(rows[col].to_numpy(float))
        pred = np.concatenate(
            [_loo_master_curve(logx[a:b], y[a:b], w[a:b], span) for a, b in zip(bounds[:-1], bounds[1:])]
        )
        r = y - pred
        wr2 = w * r * r
        loo = np.sqrt((wr2.sum() - wr2) / (w.sum() - w))  # jackknife over points
        n = r.size
        se = float(math.sqrt((n - 1) / n * np.sum((loo - loo.mean()) ** 2)))
        scatter[name] = Estimate(float(math.sqrt(wr2.sum() / w.sum())), se)
        residuals[name] = r
        master[name] = pred
    note = None
    if rows["gamma"].round(6).nunique() < 2:
        note = (
            f"one Γ only (Γ = {rows['gamma'].iloc[0]:g}): v_max = √(A Γ g) orders the points as A does, so the measure "
            "cannot tell v_max from A; it takes several Γ (e.g. the fig3 protocol)"
        )
    return CollapseResult(scatter, len(rows), gamma_min, span, residuals, master, used, note)


# --------------------------------------------------------------------------------------------
# Everything the data allow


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
                "chi2_red": _num(self.slope.chi2_red),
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
        out["phi0_source"] = sorted(set(sources))
        out["cuts"] = {"gamma_min": _num(self.gamma_min), "vmax_max_m_s": _num(self.vmax_max)}
        out["refused"] = dict(self.refused)
        return out


def analyse(
    points: pd.DataFrame,
    gamma_min: float | None = DEFAULT_GAMMA_MIN,
    vmax_max: float | None = DEFAULT_VMAX_MAX_M_S,
    collapse_gamma_min: float | None = DEFAULT_GAMMA_MIN,
) -> Analysis:
    """Every fit the points support; each one they cannot support is in ``refused`` with why."""
    refused: dict[str, str] = {}
    bev = None
    try:
        bev = fit_beverloo(points)
    except UserError as exc:
        refused["beverloo"] = str(exc)
    norm = normalize(points, bev)
    result = Analysis(points=norm, beverloo=bev, refused=refused, gamma_min=gamma_min, vmax_max=vmax_max)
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

