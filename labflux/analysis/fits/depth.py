"""Φ corrected for the bed's depth with the bed-mass law (``physics.bed_mass_factor``, the law
the simulated rig uses): every point referred to the law's reference depth before Φ/Φ0, so a
reference read right after a fill (a deep bed) and a point read late (a shallow one) compare."""

from __future__ import annotations

import numpy as np
import pandas as pd

from labflux import physics
from labflux.analysis.fits.lsq import json_number

#: The columns scaled by the correction (the measured flux stays in ``flux_measured_kg_s``).
_FLUX_COLUMNS = ("flux_kg_s", "flux_std_kg_s", "flux_sem_kg_s", "flux_weighted_kg_s", "flux_weighted_stderr_kg_s")


def correct_for_depth(points: pd.DataFrame) -> pd.DataFrame:
    """Adds ``bed_factor`` (the law's factor at the point's mean depth; 1 where the summary
    has no depth) and ``flux_measured_kg_s``, and divides the flux columns by the factor."""
    out = points.copy()
    layers = out["bed_layers_mean"].to_numpy(float) if "bed_layers_mean" in out else np.full(len(out), np.nan)
    factor = np.array([physics.bed_mass_factor(x) if np.isfinite(x) else 1.0 for x in layers])
    out["flux_measured_kg_s"] = out["flux_kg_s"]
    for col in _FLUX_COLUMNS:
        if col in out:
            out[col] = out[col].to_numpy(float) / factor
    out["bed_factor"] = factor
    return out


def correction_json(points: pd.DataFrame) -> dict:
    """The correction's size: how many points it touched and the range of Φ_measured/Φ_corrected − 1."""
    has = (
        np.isfinite(points["bed_layers_mean"].to_numpy(float))
        if "bed_layers_mean" in points
        else np.zeros(len(points), bool)
    )
    size = points["bed_factor"].to_numpy(float)[has] - 1.0
    return {
        "law": "phi ∝ 1 + c ln(layers / reference_layers)",
        "reference_layers": physics.ContinuumParameters().reference_layers,
        "n_points": int(has.sum()),
        "min": json_number(float(size.min())) if size.size else None,
        "max": json_number(float(size.max())) if size.size else None,
    }
