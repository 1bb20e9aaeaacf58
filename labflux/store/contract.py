"""The data contract of a run folder, declared once: the writers write it, the readers check it.

A run is one folder, ``<out>/<run-id>/``::

    manifest.json           resolved protocol, rig, backend, versions, times, status
    journal.jsonl           one JSON line per event; the source of truth for --resume
    data/pNNN_rRR.parquet   m(t) of one repeat (the point's parameters in its metadata) ...
    data/pNNN_rRR.csv       ... and the same as CSV, its metadata on a first comment line
    summary.parquet         one row per point ...
    summary.csv             ... and the same as CSV
    export/                 what ``labflux export`` wrote (NeXus, RO-Crate): derived, not checked by verify

Column names carry SI units as suffixes.
"""

from __future__ import annotations

import pathlib

MANIFEST_NAME = "manifest.json"
JOURNAL_NAME = "journal.jsonl"
DATA_DIR_NAME = "data"
SUMMARY_PARQUET_NAME = "summary.parquet"
SUMMARY_CSV_NAME = "summary.csv"
EXPORT_DIR_NAME = "export"  #: labflux export's default output: derived files, re-made at will
RUN_LOG_NAME = "run.log"  #: written by labflux.running.runlog, read by watch and serve

#: Where an m(t) file keeps its metadata (a JSON object): the Parquet schema metadata key, and
#: the first line of the CSV (``# labflux: {...}``).
MT_METADATA_KEY = "labflux"
MT_CSV_METADATA_PREFIX = f"# {MT_METADATA_KEY}:"

#: The m(t) columns of one repeat, in file order, with their Arrow types.
MT_COLUMN_TYPES: tuple[tuple[str, str], ...] = (
    ("t_s", "float64"),
    ("mass_kg", "float64"),
    ("stable", "bool_"),
    ("gamma_a", "float64"),
    ("gamma_b", "float64"),
    # Γ is read once a chunk (1 s on hardware, 10 s on the simulated rig) and held over the
    # chunk's samples: gamma_t_s is when that reading was taken (from the acquisition's
    # start); Γ and its time are NaN when the point is not vibrated (no reading is taken)
    ("gamma_t_s", "float64"),
)
MT_COLUMNS: tuple[str, ...] = tuple(name for name, _ in MT_COLUMN_TYPES)

#: The version of the m(t) files' shape this code writes (``mt_schema`` in their metadata):
#: 2 adds the run's identity (``run_id``, ``labflux_version``, ``labflux_commit``,
#: ``labflux_diff_sha256``), the columns' ``units`` to the metadata and each Parquet field's
#: ``unit``; 1 (no ``mt_schema``) is the files before it, read the same way (those keys absent).
MT_SCHEMA_VERSION = 2
#: The version of the summary files' shape (``summary_schema`` in summary.parquet's metadata):
#: 2 adds the run's identity as key-value metadata and each field's ``unit``; 1 has neither.
SUMMARY_SCHEMA_VERSION = 2

#: Each column's unit (UDUNITS strings; "1" dimensionless): the m(t) files' field metadata
#: and their ``units``; Γ is the peak acceleration over g, a flag has none (""). The summary's
#: columns are added below from their declarations (``SUMMARY_COLUMN_DEFS``), one source.
COLUMN_UNITS: dict[str, str] = {
    "t_s": "s",
    "mass_kg": "kg",
    "stable": "",
    "gamma_a": "1",
    "gamma_b": "1",
    "gamma_t_s": "s",
}


def __getattr__(name: str):
    """``MT_SCHEMA``, the m(t) files' Arrow schema, built on first use: planning reads this
    module's names and must not load pyarrow (``labflux protocols list``, ``--dry-run``)."""
    if name == "MT_SCHEMA":
        import pyarrow as pa  # heavy: planning and a dry run read this module, never the schema

        schema = pa.schema(
            [pa.field(col, getattr(pa, kind)(), metadata={"unit": COLUMN_UNITS[col]}) for col, kind in MT_COLUMN_TYPES]
        )
        globals()["MT_SCHEMA"] = schema
        return schema
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: The uncertainty budget's summary columns (``labflux.analysis.budget``: the method, and
#: docs/user-guide.md ("Uncertainty budget and export")), (name, unit, meaning): the combined uncertainty first (the summary
#: has it beside the repeats' error), then the components, k and the sensitivities (after the
#: repeat statistics). They are the measured Φ's. A summary written before the budget has none
#: of them; the analysis works them out from its points and the defaults.
BUDGET_COLUMN_DEFS: tuple[tuple[str, str, str], ...] = (
    ("flux_u_kg_s", "kg/s", "combined standard uncertainty u_c of Φ: √(Σ u_i²) of the five components below"),
    ("flux_expanded_u_kg_s", "kg/s", "expanded uncertainty U = k u_c (k: `coverage_factor`)"),
    ("u_repeats_kg_s", "kg/s", "the repeats' scatter (Type A): s/√n; one repeat: its fit's stated error"),
    ("u_balance_kg_s", "kg/s", "the balance's mass scale: u_rel,balance Φ"),
    ("u_gamma_kg_s", "kg/s", "Γ's calibration: |∂Φ/∂Γ| u_rel,Γ Γ (0 unvibrated)"),
    ("u_hole_kg_s", "kg/s", "the hole's tolerance ±a_D: |∂Φ/∂D| a_D/√3"),
    ("u_grain_kg_s", "kg/s", "the grains' tolerance ±a_d d: |∂Φ/∂d| a_d d/√3"),
    ("coverage_factor", "1", "k of the expanded uncertainty"),
    ("sens_gamma_kg_s", "kg/s", "sensitivity ∂Φ/∂Γ at the point (the continuum model's slope × Φ)"),
    ("sens_hole_diameter_kg_s_m", "kg/s/m", "sensitivity ∂Φ/∂D"),
    ("sens_grain_diameter_kg_s_m", "kg/s/m", "sensitivity ∂Φ/∂d"),
)
BUDGET_COLUMNS: tuple[str, ...] = tuple(name for name, _, _ in BUDGET_COLUMN_DEFS)

#: The summary columns, one row per point, in file order: (name, unit, meaning). A column keeps
#: its name and its meaning in every output that shows it (``analysis/points.csv``, the web's
#: JSON, ``labflux watch``); a quantity worked out from one (the depth-corrected Φ) has a name
#: of its own (``labflux.analysis.columns``).
SUMMARY_COLUMN_DEFS: tuple[tuple[str, str, str], ...] = (
    ("point", "1", "the point's number, from 0, as in the m(t) files' names (`p000_r00`)"),
    ("setup", "1", "the setup's index in the protocol's `[[setup]]` list, from 0"),
    ("label", "—", "the setup's label (`D6.4mm_d0.91mm` unless the protocol names it)"),
    ("hole_diameter_m", "m", "hole diameter D"),
    ("grain_diameter_m", "m", "grain diameter d"),
    ("bulk_density_kg_m3", "kg/m³", "bulk density ρ_B of the grains at rest"),
    ("vibrated", "bool", "the vessel is shaken (false: an unvibrated Φ0 reference point)"),
    ("frequency_hz", "Hz", "drive frequency f (0 when unvibrated)"),
    ("gamma", "1", "Γ = Aω²/g, the set-point"),
    ("gamma_measured", "1", "Γ measured: the two sensors' mean over the point's repeats (NaN when unvibrated)"),
    ("amplitude_m", "m", "peak amplitude A = Γ g / ω²"),
    ("vmax_m_s", "m/s", "peak velocity v_max = A ω"),
    ("flux_kg_s", "kg/s", "**Φ measured**: the mean of the repeats' fluxes, as acquired (no depth correction)"),
    (
        "flux_std_kg_s",
        "kg/s",
        "standard deviation of the repeats' measured fluxes, the paper's error bar (NaN: one repeat)",
    ),
    ("flux_sem_kg_s", "kg/s", "standard error of the mean measured Φ, std/√n"),
    # the combined standard uncertainty of the measured Φ and U = k u_c (labflux.analysis.budget),
    # beside the repeats' error
    *BUDGET_COLUMN_DEFS[:2],
    ("n_repeats", "1", "repeats that count"),
    ("acquisition_s", "s", "each repeat's acquisition"),
    ("transient_s", "s", "the start of each m(t) left out of its fit"),
    # the repeats' own errors (labflux.analysis.flux.point_statistics) and the bed's depth
    (
        "flux_weighted_kg_s",
        "kg/s",
        "inverse-variance weighted mean of the repeats' measured fluxes, each referred to the point's mean bed depth",
    ),
    ("flux_weighted_stderr_kg_s", "kg/s", "its standard error, from the repeats' stated errors alone"),
    ("repeat_chi2_dof", "1", "χ²/dof of the repeats about the weighted mean (1: their errors explain the scatter)"),
    ("repeat_excess_p", "1", "P(χ² ≥ observed): small when the repeats scatter more than their errors allow"),
    ("repeat_excess_fraction", "1", "the scatter beyond the repeats' errors, relative to the weighted mean"),
    # the budget's components, its k and its sensitivity coefficients
    *BUDGET_COLUMN_DEFS[2:],
    ("bed_kg_mean", "kg", "the bed's mass, mean over the point's repeats"),
    ("bed_layers_mean", "layers", "the bed's depth in grain layers, mean over the point's repeats (NaN: unknown)"),
    # when the point's first and last repeat started (UTC, ISO 8601)
    ("first_start_utc", "UTC", "when the point's first repeat started (ISO 8601)"),
    ("last_start_utc", "UTC", "when its last repeat started"),
    # the quality gates (labflux.analysis.quality): "ok" or "flagged", and what was found
    ("quality", "—", "the quality gates' verdict: `ok` or `flagged`"),
    ("quality_notes", "—", "what the gates found (empty when ok)"),
)
SUMMARY_COLUMNS: tuple[str, ...] = tuple(name for name, _, _ in SUMMARY_COLUMN_DEFS)
#: the declarations' units as the files' metadata spells them (UDUNITS); text and times have none
_AS_UDUNITS: dict[str, str | None] = {"kg/m³": "kg/m3", "layers": "1", "bool": "", "—": None, "UTC": None}
COLUMN_UNITS.update({n: u for n, unit, _ in SUMMARY_COLUMN_DEFS if (u := _AS_UDUNITS.get(unit, unit)) is not None})

#: Summary columns of wall-clock time (UTC, ISO 8601): the only ones two runs of the same
#: protocol and seed do not share.
SUMMARY_UTC_COLUMNS: tuple[str, ...] = ("first_start_utc", "last_start_utc")

#: Summary columns a reader requires (older summaries may lack the others, e.g. ``flux_sem_kg_s``).
REQUIRED_SUMMARY_COLUMNS: tuple[str, ...] = (
    "point",
    "setup",
    "hole_diameter_m",
    "grain_diameter_m",
    "bulk_density_kg_m3",
    "vibrated",
    "frequency_hz",
    "gamma",
    "amplitude_m",
    "vmax_m_s",
    "flux_kg_s",
    "flux_std_kg_s",
    "n_repeats",
)
assert set(REQUIRED_SUMMARY_COLUMNS) <= set(SUMMARY_COLUMNS)
assert set(BUDGET_COLUMNS) <= set(SUMMARY_COLUMNS)

#: The boolean summary column; every other required column is a number (``setup`` is an index).
SUMMARY_BOOL_COLUMNS: tuple[str, ...] = ("vibrated",)


def repeat_stem(point: int, repeat: int) -> str:
    """File stem of one repeat's m(t): ``p001_r00``."""
    return f"p{point:03d}_r{repeat:02d}"


def mt_path(run_dir: pathlib.Path, point: int, repeat: int) -> pathlib.Path | None:
    """The m(t) file of one repeat (Parquet preferred), or None when neither exists."""
    stem = pathlib.Path(run_dir) / DATA_DIR_NAME / repeat_stem(int(point), int(repeat))
    for suffix in (".parquet", ".csv"):
        p = stem.with_suffix(suffix)
        if p.is_file():
            return p
    return None
