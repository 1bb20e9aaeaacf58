"""A run's summary: one row per point from its finished repeats (the journal's ``repeat_done``
records), with the point statistics of ``labflux.analysis.repeats`` and the bed's mean depth."""

from __future__ import annotations

import math

import numpy as np

from labflux import physics
from labflux.analysis.quality import discontinuity_findings, point_findings, quality_spec
from labflux.analysis.repeats import point_statistics


def summary_rows(plan, repeats: dict[tuple[int, int], dict]) -> list[dict]:
    """One row per point of ``plan`` (a ``Plan``: its points and protocol; not imported here,
    as the plan's adaptive design uses this) from the finished repeats (the journal's
    ``repeat_done`` records), then the protocol's ``[metadata]`` as columns of every row."""
    rows = []
    for p in plan.points:
        done = [repeats[key] for key in sorted(k for k in repeats if k[0] == p.index)]
        gammas = [d.gamma_measured for d in done if d.gamma_measured is not None]
        starts = sorted(d.start_utc for d in done if d.start_utc)
        beds_kg = [d.bed_kg_mean for d in done if d.bed_kg_mean is not None]
        layers = [d.bed_layers_mean for d in done]
        beds_layers = [x for x in layers if math.isfinite(x)]
        # The repeats' own errors are tested about the bed-mass law: each repeat referred to
        # the point's mean depth (when every depth is known), as the analysis corrects Φ.
        to_mean = np.ones(len(done))
        if beds_layers and len(beds_layers) == len(done):
            mean_factor = physics.bed_mass_factor(float(np.mean(beds_layers)))
            to_mean = np.array([mean_factor / physics.bed_mass_factor(x) for x in layers])
        stats = point_statistics([d.flux_kg_s for d in done], [d.flux_stderr_kg_s for d in done], to_mean)
        # the quality gates' findings: each repeat's (journaled with it), then the point's scatter
        notes = [f"r{d.repeat}: {note}" for d in done for note in d.quality_notes or []]
        spec = quality_spec(getattr(plan, "rig", None))
        point_found = point_findings(stats, spec) + discontinuity_findings(done, spec)
        notes += [f.text for f in point_found]
        rows.append({
            **p.parameters(),
            "gamma_measured": float(np.mean(gammas)) if gammas else math.nan,
            "flux_kg_s": stats.flux_kg_s,
            "flux_std_kg_s": stats.flux_std_kg_s,
            "flux_sem_kg_s": stats.flux_sem_kg_s,
            "n_repeats": stats.n_repeats,
            "acquisition_s": plan.protocol.acquisition_s,
            "transient_s": plan.protocol.transient_s,
            "flux_weighted_kg_s": stats.flux_weighted_kg_s,
            "flux_weighted_stderr_kg_s": stats.flux_weighted_stderr_kg_s,
            "repeat_chi2_dof": stats.repeat_chi2_dof,
            "repeat_excess_p": stats.repeat_excess_p,
            "repeat_excess_fraction": stats.repeat_excess_fraction,
            "bed_kg_mean": float(np.mean(beds_kg)) if beds_kg else math.nan,
            "bed_layers_mean": float(np.mean(beds_layers)) if beds_layers else math.nan,
            "first_start_utc": starts[0] if starts else None,
            "last_start_utc": starts[-1] if starts else None,
            "quality": "flagged" if notes else "ok",
            "quality_notes": "; ".join(notes) or None,
            "point_findings": point_found,  #: not a column: the run's warnings count them
            **plan.protocol.metadata,
        })
    return rows
