"""Φ corrected for the bed's depth with the bed-mass law (``physics.bed_mass_factor``, the law
the simulated rig uses): every point referred to the law's reference depth before Φ/Φ0, so a
reference read right after a fill (a deep bed) and a point read late (a shallow one) compare.

The measured Φ keeps its name (``flux_kg_s``, as in the summary); the corrected one has its
own (``labflux.analysis.columns.DEPTH_CORRECTED``)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from labflux import physics
from labflux.analysis.columns import DEPTH_CORRECTED, MEASURED
from labflux.analysis.fits.lsq import json_number


def correct_for_depth(points: pd.DataFrame) -> pd.DataFrame:
    """Adds ``bed_factor`` (the law's factor at the point's mean depth; 1 where the summary
    has no depth) and the depth-corrected Φ, its std and its SEM (the measured ones divided by
    the factor); the measured columns stay as they are."""
    out = points.copy()
    layers = out["bed_layers_mean"].to_numpy(float) if "bed_layers_mean" in out else np.full(len(out), np.nan)
    factor = np.array([physics.bed_mass_factor(x) if np.isfinite(x) else 1.0 for x in layers])
    out["bed_factor"] = factor
    for measured, corrected in (
        (MEASURED.value, DEPTH_CORRECTED.value),
        (MEASURED.std, DEPTH_CORRECTED.std),
        (MEASURED.sem, DEPTH_CORRECTED.sem),
    ):
        given = out[measured].to_numpy(float) if measured in out else np.full(len(out), np.nan)
        out[corrected] = given / factor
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
        "measured_column": MEASURED.value,
        "corrected_column": DEPTH_CORRECTED.value,
        "n_points": int(has.sum()),
        "min": json_number(float(size.min())) if size.size else None,
        "max": json_number(float(size.max())) if size.size else None,
    }
