"""The data contract of a run folder, declared once: the writers write it, the readers check it.

A run is one folder, ``<out>/<run-id>/``::

    manifest.json           resolved protocol, rig, backend, versions, times, status
    journal.jsonl           one JSON line per event; the source of truth for --resume
    data/pNNN_rRR.parquet   m(t) of one repeat (the point's parameters in its metadata) ...
    data/pNNN_rRR.csv       ... and the same as CSV, its metadata on a first comment line
    summary.parquet         one row per point ...
    summary.csv             ... and the same as CSV

Column names carry SI units as suffixes.
"""

from __future__ import annotations

import pathlib

MANIFEST_NAME = "manifest.json"
JOURNAL_NAME = "journal.jsonl"
DATA_DIR_NAME = "data"
SUMMARY_PARQUET_NAME = "summary.parquet"
SUMMARY_CSV_NAME = "summary.csv"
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


def __getattr__(name: str):
    """``MT_SCHEMA``, the m(t) files' Arrow schema, built on first use: planning reads this
    module's names and must not load pyarrow (``labflux protocols list``, ``--dry-run``)."""
    if name == "MT_SCHEMA":
        import pyarrow as pa  # heavy: planning and a dry run read this module, never the schema

        schema = pa.schema([(col, getattr(pa, kind)()) for col, kind in MT_COLUMN_TYPES])
        globals()["MT_SCHEMA"] = schema
        return schema
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
