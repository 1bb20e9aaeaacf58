"""The collapse measure: how tightly Φ/Φ0 gathers on one curve against v_max, A and Γ."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from labflux.analysis.fits.cuts import MIN_COLLAPSE_POINTS, gamma_at_least
from labflux.analysis.fits.lsq import Estimate, json_number
from labflux.errors import UserError

#: Share of the points in each local fit of the master curve (collapse measure).
COLLAPSE_SPAN = 0.25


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
        out: dict[str, object] = {name: est.as_json() for name, est in self.scatter.items()}
        out.update(
            n_points=self.n_points,
            gamma_min=json_number(self.gamma_min),
            span=self.span,
            measure="weighted r.m.s. of Φ/Φ0 about a leave-one-out local-linear master curve in log x",
        )
        if self.note:
            out["note"] = self.note
        return out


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
        keep &= gamma_at_least(norm["gamma"], gamma_min)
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
