"""A run as one NeXus/HDF5 file (h5py), laid out as the NeXus base classes have it::

    /                     NXroot    default = "entry"; file_time, creator
    /entry                NXentry   the run: its id, times, status, labflux's version and commit
      points              NXdata    one row a point: every numeric summary column (units from the
                                    column's suffix), signal flux_kg_s, its u_c as flux_kg_s_errors
      pNNN_rRR            NXdata    one repeat: m(t) (t_s, mass_kg, Γ's readings), signal mass_kg
                                    against t_s; the repeat's fit and parameters as attributes
      instrument          NXinstrument   the rig as the run recorded it (JSON, an NXnote)
      budget              NXprocess the uncertainty budget's method and inputs
      manifest            NXnote    the run's manifest.json, whole

Every dataset carries a ``units`` attribute (UDUNITS strings: "s", "kg", "kg/s", "Hz"; "1" for
a pure number); the text of the run (ids, times, JSON) is in attributes.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import pathlib

import numpy as np

from labflux.analysis.budget import BUDGET_COMPONENTS, uncertainty_spec_of_manifest
from labflux.analysis.budget import __doc__ as _budget_doc
from labflux.analysis.runs import Run
from labflux.store import read_journal, read_mt
from labflux.store.contract import JOURNAL_NAME, repeat_stem
from labflux.store.records import RepeatRecord, steps_done
from labflux.version import __version__

#: Column-name suffixes and their UDUNITS strings, longest first (the house's names carry SI units).
_SUFFIX_UNITS: tuple[tuple[str, str], ...] = (
    ("_kg_s_m", "kg/s/m"),
    ("_kg2_s", "kg2/s"),
    ("_kg_m3", "kg/m3"),
    ("_kg_s", "kg/s"),
    ("_m_s", "m/s"),
    ("_hz", "Hz"),
    ("_kg", "kg"),
    ("_m", "m"),
    ("_s", "s"),
)
#: Columns that are pure numbers (counts, ratios, Γ in units of g, flags).
_DIMENSIONLESS = {
    "point",
    "setup",
    "repeat",
    "gamma",
    "gamma_measured",
    "gamma_a",
    "gamma_b",
    "n_repeats",
    "repeat_chi2_dof",
    "repeat_excess_p",
    "repeat_excess_fraction",
    "bed_layers_mean",
    "coverage_factor",
    "vibrated",
    "stable",
}


def unit_of(column: str) -> str | None:
    """The UDUNITS string of a column by its name; None for one with no unit in its name (text)."""
    if column in _DIMENSIONLESS:
        return "1"
    for suffix, unit in _SUFFIX_UNITS:
        if column.endswith(suffix):
            return unit
    return None


def _attr(value):
    """An HDF5 attribute's value: numbers and text as they are, anything else as JSON."""
    if isinstance(value, bool | int | float | str | np.number | np.bool_):
        return value
    if value is None:
        return "null"
    return json.dumps(value, ensure_ascii=False, default=str)


def _dataset(group, name: str, values, unit: str, compress: bool = False):
    data = np.asarray(values)
    if data.dtype == bool:
        data = data.astype(np.uint8)
    kw = {"compression": "gzip", "shuffle": True} if compress and data.size > 64 else {}
    ds = group.create_dataset(name, data=data, **kw)
    ds.attrs["units"] = unit
    return ds


def _numbers(values) -> np.ndarray | None:
    """A summary column as numbers (an empty cell: NaN), or None when it holds text."""
    if values.dtype == bool or np.issubdtype(values.dtype, np.number):
        return values.to_numpy()
    try:
        return np.array([np.nan if v is None else float(v) for v in values.tolist()], dtype=np.float64)
    except (TypeError, ValueError):
        return None


def _points(entry, run: Run) -> None:
    summary = run.summary
    nx = entry.create_group("points")
    nx.attrs["NX_class"] = "NXdata"
    nx.attrs["signal"] = "flux_kg_s"
    nx.attrs["axes"] = "point"
    text = {}
    for column in summary.columns:
        unit = unit_of(column)
        numbers = _numbers(summary[column]) if unit is not None else None
        if unit is None or numbers is None:
            text[column] = [None if isinstance(v, float) and math.isnan(v) else v for v in summary[column].tolist()]
            continue
        _dataset(nx, column, numbers, unit)
    if "flux_u_kg_s" in summary:
        errors = _dataset(nx, "flux_kg_s_errors", summary["flux_u_kg_s"].to_numpy(float), "kg/s")
        errors.attrs["long_name"] = "combined standard uncertainty u_c (labflux.analysis.budget)"
    for column, values in text.items():  # text columns (labels, quality notes, UTC times): one JSON list each
        nx.attrs[column] = json.dumps(values, ensure_ascii=False, default=str)


def _repeats(entry, run: Run) -> int:
    records: dict[tuple[int, int], RepeatRecord] = {}
    for rec in steps_done(read_journal(run.path / JOURNAL_NAME)):
        if isinstance(rec, RepeatRecord):
            records[(rec.point, rec.repeat)] = rec  # a step done again: the last time counts
    n = 0
    for point, repeat in sorted(records):
        path = run.mt_path(point, repeat)
        if path is None:
            continue
        frame, metadata = read_mt(path)
        nx = entry.create_group(repeat_stem(point, repeat))
        nx.attrs["NX_class"] = "NXdata"
        nx.attrs["signal"] = "mass_kg"
        nx.attrs["axes"] = "t_s"
        nx.attrs["source_file"] = str(path.relative_to(run.path))
        for column in frame.columns:
            unit = unit_of(str(column))
            if unit is not None:
                _dataset(nx, str(column), frame[column].to_numpy(), unit, compress=True)
        for key, value in sorted(metadata.items()):  # the repeat's parameters and its fit (SI names)
            nx.attrs[key] = _attr(value)
        n += 1
    return n


def write_nexus(run: Run, target: pathlib.Path) -> None:
    """Write the NeXus file of ``run`` at ``target`` (a new file: the caller replaces atomically)."""
    import h5py  # the optional extra ``export``

    m = run.manifest
    with h5py.File(target, "w") as f:
        f.attrs["NX_class"] = "NXroot"
        f.attrs["default"] = "entry"
        f.attrs["file_name"] = target.name
        f.attrs["file_time"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        f.attrs["creator"] = f"labflux export {__version__}"
        f.attrs["h5py_version"] = h5py.__version__
        f.attrs["HDF5_Version"] = h5py.version.hdf5_version
        entry = f.create_group("entry")
        entry.attrs["NX_class"] = "NXentry"
        entry.attrs["default"] = "points"
        for key in ("run_id", "status", "backend", "flux_model", "labflux_version", "commit", "seed", "protocol_path"):
            entry.attrs[key] = _attr(m.get(key))
        entry.attrs["title"] = f"{run.protocol_name}: run {run.run_id}"
        entry.attrs["start_time"] = _attr(m.get("started_utc"))
        entry.attrs["end_time"] = _attr(m.get("finished_utc"))
        _points(entry, run)
        entry.attrs["n_repeats_exported"] = _repeats(entry, run)
        instrument = entry.create_group("instrument")
        instrument.attrs["NX_class"] = "NXinstrument"
        instrument.attrs["name"] = f"labflux {m.get('backend', '?')} rig"
        rig = instrument.create_group("rig")
        rig.attrs["NX_class"] = "NXnote"
        rig.attrs["type"] = "application/json"
        rig.attrs["data"] = json.dumps(m.get("rig") or {}, ensure_ascii=False, default=str)
        budget = entry.create_group("budget")
        budget.attrs["NX_class"] = "NXprocess"
        budget.attrs["program"] = "labflux.analysis.budget"
        budget.attrs["version"] = __version__
        budget.attrs["description"] = (_budget_doc or "").strip()
        budget.attrs["components"] = json.dumps(BUDGET_COMPONENTS, ensure_ascii=False)
        budget.attrs["inputs"] = uncertainty_spec_of_manifest(m).model_dump_json()
        note = entry.create_group("manifest")
        note.attrs["NX_class"] = "NXnote"
        note.attrs["type"] = "application/json"
        note.attrs["data"] = json.dumps(m, ensure_ascii=False, default=str)
