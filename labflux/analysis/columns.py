"""The analysis's columns, named once: which Φ a fit reads (``FluxColumns``: the measured Φ
or the depth-corrected Φ, never one name for both) and every column ``labflux analyze`` adds
to a run's summary in ``analysis/points.csv``, with its unit and meaning.

A column of the summary keeps its name, its value and its meaning in ``points.csv``
(``labflux.store.contract.SUMMARY_COLUMN_DEFS``); a quantity worked out by the analysis gets
a name of its own here. Light on purpose (no pandas): the planner's adaptive design and the
docs' test read it. A column another part of the analysis adds (an uncertainty budget, say)
is declared in ``POINTS_COLUMN_DEFS`` below, and ``points_columns_markdown`` documents it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FluxColumns:
    """The names of one Φ's value, spread and error of the mean, and of the Φ0 reference
    worked out from it, in a points table."""

    value: str
    std: str
    sem: str
    phi0: str
    phi0_stderr: str
    words: str  #: what every output calls it


#: Φ as acquired: the mean of the repeats' fluxes, no correction (the summary's ``flux_kg_s``).
MEASURED = FluxColumns("flux_kg_s", "flux_std_kg_s", "flux_sem_kg_s", "phi0_kg_s", "phi0_stderr_kg_s", "measured")
#: Φ referred to the bed-mass law's reference depth (``labflux.analysis.fits.depth``): what the
#: paper's fits, the figures and the report of ``labflux analyze`` use.
DEPTH_CORRECTED = FluxColumns(
    "flux_depth_corrected_kg_s",
    "flux_depth_corrected_std_kg_s",
    "flux_depth_corrected_sem_kg_s",
    "phi0_depth_corrected_kg_s",
    "phi0_depth_corrected_stderr_kg_s",
    "depth-corrected",
)

#: The shape of ``analysis/points.csv``, stated in ``fits.json`` (``points_schema``): 2 since the
#: measured Φ kept its summary name there and the depth-corrected one got its own (1: before,
#: ``flux_kg_s`` depth-corrected and ``flux_measured_kg_s`` measured; labflux reads neither back).
POINTS_SCHEMA_VERSION = 2

#: The columns ``analysis/points.csv`` has besides the summary's: (name, unit, meaning), in file order.
POINTS_COLUMN_DEFS: tuple[tuple[str, str, str], ...] = (
    ("run_id", "—", "the run folder's id (several runs are analysed together)"),
    # the summary's columns come here, unchanged
    (
        "bed_factor",
        "1",
        "the bed-mass law's factor at the point's mean depth (`bed_layers_mean`); 1 where the depth is unknown",
    ),
    (DEPTH_CORRECTED.value, "kg/s", "**Φ depth-corrected**: `flux_kg_s` / `bed_factor` (the fits use it)"),
    (DEPTH_CORRECTED.std, "kg/s", "`flux_std_kg_s` / `bed_factor`: the error bar of the figures"),
    (DEPTH_CORRECTED.sem, "kg/s", "`flux_sem_kg_s` / `bed_factor`: the σ the fits weight by"),
    ("ratio", "1", "Φ/Φ0, both depth-corrected (NaN: no Φ0 reference)"),
    ("ratio_err", "1", "Φ/Φ0's error bar: the point's std and Φ0's standard error propagated"),
    ("ratio_sem", "1", "Φ/Φ0's σ from the point's own standard error of the mean (the α fit's weight)"),
    (DEPTH_CORRECTED.phi0, "kg/s", "the depth-corrected Φ0 this point is divided by"),
    (DEPTH_CORRECTED.phi0_stderr, "kg/s", "its standard error"),
    ("phi0_rel_err", "1", "Φ0's relative standard error"),
    (
        "phi0_source",
        "—",
        "where Φ0 came from: `unvibrated` (this run), `unvibrated, other runs`, `beverloo` (the fit), or empty",
    ),
    ("in_alpha_fit", "bool", "the point is in the α fit (its Γ and v_max cuts)"),
    ("in_beverloo_fit", "bool", "the point is in the Beverloo fit (only when there is one)"),
)
POINTS_COLUMNS: tuple[str, ...] = tuple(name for name, _, _ in POINTS_COLUMN_DEFS)


def columns_markdown(defs) -> str:
    """A markdown table of (name, unit, meaning) rows: the data contract in the docs."""
    lines = ["| column | unit | meaning |", "|---|---|---|"]
    lines += [f"| `{name}` | {unit} | {meaning} |" for name, unit, meaning in defs]
    return "\n".join(lines)
