"""What the pages and ``/api`` show of a run, as JSON: the same ``Frame`` that ``labflux watch``
draws (``labflux.watch.frame``), its lab time, ETA and points as they are there, plus the
run.log tail and the run's files. Times are seconds; masses g and fluxes g/s are left to the
page: the JSON keeps the frame's SI names and units (``mass_kg``, ``flux_kg_s``)."""

from __future__ import annotations

import math
import os
import re

import numpy as np

from labflux.errors import UserError
from labflux.store.records import Event
from labflux.watch.frame import Frame, read_frame, read_log_tail
from labflux.watch.render import MAX_DRAWN_SAMPLES
from labflux.web.catalog import RunRef, run_files

#: Lines of run.log a run's page shows.
LOG_TAIL_LINES = 40
#: What the list says of a folder with a manifest whose name is no run id (``Catalog.strays``).
STRAY_STATUS = "not a labflux run folder"
#: An absolute path left in a message once the served folders are taken out: its last part is kept.
_ABSOLUTE_PATH = re.compile(r"(?<![\w.~-])/(?:[^\s/:'\"()\[\]]+/)+(?=[^\s/:'\"()\[\]]+)")


def public(payload, roots):
    """``payload`` (JSON: dicts, lists, strings, numbers) with no path of the server in it:
    a served folder's path is taken out (a run is named by its id, a file by its path in the
    run), any other absolute path cut to its last part (``…/name``). A new object; ``payload``
    is not changed."""
    prefixes = sorted({str(r) for r in roots} | {os.path.realpath(r) for r in roots}, key=len, reverse=True)

    def text(s: str) -> str:
        if "/" not in s:
            return s
        for prefix in prefixes:
            s = s.replace(prefix + os.sep, "").replace(prefix, ".")
        return _ABSOLUTE_PATH.sub("…/", s)

    def walk(x):
        if isinstance(x, str):
            return text(x)
        if isinstance(x, dict):
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    return walk(payload)


def stray_row(name: str) -> dict:
    """The list's row of a folder that holds a manifest but whose name is no run id: named
    (printable, at most 120 characters), not linked, and what to do about it."""
    shown = "".join(c if c.isprintable() else "?" for c in name)[:120]
    return {
        "id": shown,
        "status": STRAY_STATUS,
        "reason": "its name is not one labflux gives a run (letters, digits and . _ + -, starting with a letter "
        "or digit): rename the folder to see it here",
        "stray": True,
        "flagged": [],
    }


def _num(x) -> float | None:
    """A finite float, else None (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _series(values: np.ndarray, every: int) -> list:
    return [None if not math.isfinite(v) else round(float(v), 9) for v in values[::every]]


def row_json(ref: RunRef, frame: Frame) -> dict:
    """One run in the list: what it is, where it stands, and how far."""
    f = frame
    return {
        "id": ref.run_id,
        "protocol": f.protocol,
        "backend": f.backend,
        "status": f.status,
        "reason": f.reason or None,
        #: the status in one line: "incomplete: 2 files missing (...)", "stopped (its process is gone; ...)"
        "status_text": f.status_text or f.status,
        "missing": f.missing[:50],
        "resume_command": f.resume_command,
        "acquisitions_done": f.acquisitions_done,
        "n_acquisitions": f.n_acquisitions,
        "n_points": f.n_points,
        "n_repeats": f.n_repeats,
        "lab_done_s": _num(f.lab_done_s),
        "lab_estimate_s": _num(f.lab_estimate_s),
        "wall_elapsed_s": _num(f.wall_elapsed_s),
        "eta_s": _num(f.eta_s),  #: wall time left (labtime.eta, as the progress bar and watch)
        "rig_left_s": _num(f.rig_left_s),  #: the rig time the backend will still spend
        "progress": _num(f.progress),  #: 0 to 1; 1 once complete
        "idle_s": _num(f.idle_s),
        "started_utc": f.started_utc or None,
        "flagged": [{"point": g.point, "repeat": g.repeat, "why": g.why, "detail": g.detail} for g in f.flagged],
        Event.OPERATOR_WAITING: f.operator_wait is not None,  #: the run's last operator_waiting is open
    }


def current_json(frame: Frame) -> dict | None:
    c = frame.current
    if c is None:
        return None
    every = max(1, math.ceil(c.t_s.size / MAX_DRAWN_SAMPLES))
    fit = None
    if c.fit is not None:
        fit = {
            "flux_kg_s": _num(c.fit.flux_kg_s),
            "stderr_kg_s": _num(c.fit.stderr_kg_s),
            "intercept_kg": _num(c.fit.intercept_kg),
            "t_start_s": _num(c.fit.t_start_s),
            "t_end_s": _num(c.fit.t_end_s),
            "n_samples": int(c.fit.n_samples),
        }
    return {
        "point": c.point,
        "repeat": c.repeat,
        "stem": c.stem,
        "in_progress": c.in_progress,
        "vibrated": c.vibrated,
        "frequency_hz": _num(c.frequency_hz),
        "gamma": _num(c.gamma),
        "transient_s": _num(c.transient_s),
        "acquisition_s": _num(c.acquisition_s),
        "acquired_s": _num(c.t_s[-1]) if c.t_s.size else 0.0,
        "n_samples": int(c.t_s.size),
        "every": every,
        "t_s": _series(c.t_s, every),
        "mass_kg": _series(c.mass_kg, every),
        "gamma_a": _series(c.gamma_a, every) if c.vibrated else [],
        "gamma_b": _series(c.gamma_b, every) if c.vibrated else [],
        "fit": fit,
        "fit_note": c.fit_note or None,
    }


def detail_json(ref: RunRef, frame: Frame, allow_operator: bool) -> dict:
    """One run's page: the list's row, the current repeat, every point, the operator step
    waiting, the run.log tail and the run's files (the analysis's report and figures named)."""
    w = frame.operator_wait
    files = run_files(ref)
    return {
        **row_json(ref, frame),
        "current": current_json(frame),
        "points": [
            {
                "point": p.point,
                "vibrated": p.vibrated,
                "frequency_hz": _num(p.frequency_hz),
                "gamma": _num(p.gamma),
                "vmax_m_s": _num(p.vmax_m_s),
                "flux_kg_s": _num(p.flux_kg_s),
                "flux_std_kg_s": _num(p.flux_std_kg_s),
                "n_repeats": p.n_repeats,
            }
            for p in frame.points
        ],
        "operator": None
        if w is None
        else {
            "step": w.step,
            "wait": w.wait,
            "kind": w.kind,
            "message": w.message,
            "since_utc": w.since_utc,
            "confirmed": w.confirmed,
        },
        "operator_allowed": allow_operator,
        "log_tail": read_log_tail(ref.path, LOG_TAIL_LINES),
        "files": files,
        "analysis": {
            "report": "analysis/report.md" if "analysis/report.md" in files else None,
            "figures": [f for f in files if f.startswith("analysis/") and f.count("/") == 1 and f.endswith(".png")],
        },
    }


def read_row(ref: RunRef) -> dict:
    """The list's row of one run; a folder that cannot be read now says why in ``error``."""
    try:
        return row_json(ref, read_frame(ref.path, detail=False))
    except (UserError, OSError, ValueError, KeyError) as exc:
        return {"id": ref.run_id, "status": "unreadable", "error": str(exc)}


def read_detail(ref: RunRef, allow_operator: bool) -> dict:
    return detail_json(ref, read_frame(ref.path), allow_operator)
