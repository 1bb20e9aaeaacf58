"""A run's summary: one row per point from its finished repeats (the journal's ``RepeatRecord``s,
``labflux.store.records``), with the point statistics of ``labflux.analysis.repeats``, the
uncertainty budget of ``labflux.analysis.budget`` and the bed's mean depth.

The columns are the data contract's (``labflux.store.contract.SUMMARY_COLUMNS``), named there
only: a row takes each by its name from the point's parameters, its statistics, the protocol's
timing and the few values worked out here, and a contract column none of them gives is an error.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from labflux.analysis.budget import point_budget, relative_u_of_calibrations, uncertainty_spec, with_certificates
from labflux.analysis.quality import discontinuity_findings, outlier_finding, point_findings, quality_spec
from labflux.analysis.repeats import depth_referral, point_statistics
from labflux.store.contract import SUMMARY_COLUMNS
from labflux.store.records import RepeatRecord


def summary_rows(plan, repeats: Mapping[tuple[int, int], RepeatRecord], calibrations=None) -> list[dict]:
    """One row per point of ``plan`` (a ``Plan``: its points and protocol; not imported here,
    as the plan's adaptive design uses this) from the finished repeats by (point, repeat), the
    contract's columns in order, then the protocol's ``[metadata]`` as columns of every row;
    ``point_findings`` (not a column) are the point's findings, which the run's warnings count.
    ``calibrations``: the rig's certificates in force (``Rig.calibrations``), whose uncertainties
    take the place of the rig file's ``[uncertainty]`` in each point's budget."""
    rows = []
    budget_spec = with_certificates(
        uncertainty_spec(getattr(plan, "rig", None)), relative_u_of_calibrations(calibrations)
    )
    for p in plan.points:
        done = [repeats[key] for key in sorted(k for k in repeats if k[0] == p.index)]
        gammas = [d.gamma_measured for d in done if d.gamma_measured is not None]
        starts = sorted(d.start_utc for d in done if d.start_utc)
        beds_kg = [kg for d in done if (kg := d.bed_kg_mean) is not None]
        layers = [d.bed_layers_mean for d in done]
        beds_layers = [x for x in layers if math.isfinite(x)]
        # The repeats' own errors are tested about the bed-mass law: each repeat referred to
        # the point's mean depth (when every depth is known), as the analysis corrects Φ.
        to_mean = depth_referral(layers)
        stats = point_statistics([d.flux_kg_s for d in done], [d.flux_stderr_kg_s for d in done], to_mean)
        # the quality gates' findings: each repeat's (journaled with it), then the point's scatter
        notes = [f"r{d.repeat}: {note}" for d in done for note in d.quality_notes or []]
        spec = quality_spec(getattr(plan, "rig", None))
        point_found = point_findings(stats, spec) + discontinuity_findings(done, spec)
        outlier = outlier_finding(done, spec, float(p.predicted_flux_kg_s))
        if outlier is not None:  # a repeat the scatter gate would redo, kept (after_redos = "flag", or a DEM run)
            point_found.append(outlier.finding)
        notes += [f.text for f in point_found]
        worked_out = {
            "gamma_measured": float(np.mean(gammas)) if gammas else math.nan,
            "acquisition_s": plan.protocol.acquisition_s,
            "transient_s": plan.protocol.transient_s,
            "bed_kg_mean": float(np.mean(beds_kg)) if beds_kg else math.nan,
            "bed_layers_mean": float(np.mean(beds_layers)) if beds_layers else math.nan,
            "first_start_utc": starts[0] if starts else None,
            "last_start_utc": starts[-1] if starts else None,
            "quality": "flagged" if notes else "ok",
            "quality_notes": "; ".join(notes) or None,
        }
        point_values = p.parameters()
        budget = point_budget({**point_values, **dataclasses.asdict(stats)}, budget_spec)
        rows.append(
            {
                **contract_row(point_values, dataclasses.asdict(stats), budget.columns(), worked_out),
                "point_findings": point_found,
                **plan.protocol.metadata,
            }
        )
    return rows


def contract_row(*sources: Mapping) -> dict:
    """The contract's summary columns in order, each from the first of ``sources`` that has it
    (the point's parameters, its ``PointStatistics``, its ``PointBudget``, the values worked out above). A contract
    column no source has, or a value worked out (the last source) that is no contract column, is
    a ``LookupError``: the summary and the contract are kept in step by this, not by hand."""
    *given, worked_out = sources
    strays = [k for k in worked_out if k not in SUMMARY_COLUMNS]
    if strays:
        raise LookupError(
            f"summary value(s) {', '.join(strays)}: not columns of the data contract "
            f"(labflux.store.contract.SUMMARY_COLUMNS)"
        )
    row = {}
    for column in SUMMARY_COLUMNS:
        source = next((s for s in (*given, worked_out) if column in s), None)
        if source is None:
            raise LookupError(f"summary column {column!r} (labflux.store.contract): no value for it")
        row[column] = source[column]
    return row
