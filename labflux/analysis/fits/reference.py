"""Φ/Φ0: the reference Φ0 of each hole and grains (unvibrated points, else the Beverloo fit),
and every point normalised by it."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from labflux.analysis.columns import MEASURED, FluxColumns
from labflux.analysis.fits.beverloo import MIN_BEVERLOO_HOLES, BeverlooFit
from labflux.analysis.fits.lsq import point_sigma_kg_s
from labflux.errors import UserError


def _pooled_reference(y: np.ndarray, sem: np.ndarray) -> tuple[float, float]:
    if np.all(np.isfinite(sem) & (sem > 0)):
        w = 1.0 / sem**2
        return float(np.sum(w * y) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w)))
    return float(np.mean(y)), (float(np.std(y, ddof=1) / math.sqrt(y.size)) if y.size > 1 else math.nan)


def phi0_references(points: pd.DataFrame, flux: FluxColumns = MEASURED) -> tuple[dict, dict]:
    """Φ0 of each hole-and-grains pair from its unvibrated points (inverse-variance mean):
    per run, keyed (run_id, setup_key), and over all runs, keyed setup_key."""
    rows = points[(~points["vibrated"]) & np.isfinite(points[flux.value]) & (points[flux.value] > 0)]
    sem_all = point_sigma_kg_s(rows, flux)
    per_run: dict = {}
    pooled: dict = {}
    for keys, table in ((["run_id", "setup_key"], per_run), (["setup_key"], pooled)):
        for key, grp in rows.groupby(keys if len(keys) > 1 else keys[0]):
            sem = sem_all[rows.index.get_indexer(grp.index)]
            value, stderr = _pooled_reference(grp[flux.value].to_numpy(float), sem)
            table[key] = {"value": value, "stderr": stderr, "n_points": int(len(grp))}
    return per_run, pooled


def normalize(points: pd.DataFrame, beverloo: BeverlooFit | None = None, flux: FluxColumns = MEASURED) -> pd.DataFrame:
    """Φ/Φ0 for every point, with Φ0 from the unvibrated points of the same hole and grains
    (of the same run when it has them, else of the other runs), or else from the Beverloo fit
    (only for grain sizes the fit saw), all of the one Φ ``flux`` names (``labflux analyze``: the
    depth-corrected one; the fit, if given, must be of the same).

    Adds Φ0 and its standard error (``flux.phi0``, ``flux.phi0_stderr``), ``phi0_source`` ("unvibrated", "unvibrated,
    other runs", "beverloo" or None), ``phi0_ref`` (which reference: points sharing it share
    its error), ``ratio``, ``ratio_err`` (the error bar: the point's std and Φ0's stderr
    propagated), ``ratio_sem`` (the point's own σ of the mean, for weighting) and
    ``phi0_rel_err``.
    """
    out = points.copy()
    per_run, pooled = phi0_references(points, flux)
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
            phi0[i], phi0_err[i], source[i], ref_id[i] = (
                ref["value"],
                ref["stderr"],
                "unvibrated, other runs",
                f"*:{key}",
            )
        elif beverloo is not None and key[1] in fitted_d:
            est = beverloo.phi0(D, d, rho)
            if est.value > 0:
                phi0[i], phi0_err[i], source[i], ref_id[i] = est.value, est.stderr, "beverloo", "beverloo"
    value = out[flux.value].to_numpy(float)
    std = out[flux.std].to_numpy(float)
    sem = point_sigma_kg_s(out, flux)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = value / phi0
        rel0 = phi0_err / phi0
        out["ratio"] = ratio
        out["ratio_err"] = np.abs(ratio) * np.sqrt((std / value) ** 2 + np.nan_to_num(rel0) ** 2)
        out["ratio_sem"] = np.abs(ratio) * sem / value
    out[flux.phi0] = phi0
    out[flux.phi0_stderr] = phi0_err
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
    missing = sorted(
        {(round(D * 1e3, 3), round(d * 1e3, 3)) for D, d in zip(vib["hole_diameter_m"], vib["grain_diameter_m"])}
    )
    names = ", ".join(f"D = {D:g} mm with d = {d:g} mm" for D, d in missing)
    raise UserError(
        f"Φ/Φ0 refused: no Φ0 reference for {names}; add an unvibrated point (vibrated = false) for that hole "
        f"and grains, or a run with unvibrated points at {MIN_BEVERLOO_HOLES}+ hole diameters for a Beverloo fit"
    )
