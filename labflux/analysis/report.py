"""``labflux analyze``: run folders → fits.json, points.csv, figures and report.md."""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import pathlib
from dataclasses import dataclass

import numpy as np

from labflux import provenance
from labflux.analysis import fits as _fits
from labflux.analysis.budget import BUDGET_COMPONENTS, uncertainty_spec_of_manifest
from labflux.analysis.columns import MEASURED, POINTS_COLUMNS, POINTS_SCHEMA_VERSION
from labflux.analysis.runs import Run, combined_points, load_runs
from labflux.errors import UserError
from labflux.version import __version__


@dataclass
class AnalysisOutput:
    out: pathlib.Path
    analysis: _fits.Analysis
    runs: list[Run]
    figures: dict
    fits_path: pathlib.Path
    report_path: pathlib.Path
    points_path: pathlib.Path

    @property
    def any_fit(self) -> bool:
        an = self.analysis
        return bool(an.beverloo or an.alpha or an.slope or an.collapse or an.flux_ratios())


def analyse_runs(
    run_dirs,
    gamma_min: float | None = _fits.DEFAULT_GAMMA_MIN,
    vmax_max: float | None = _fits.DEFAULT_VMAX_MAX_M_S,
    collapse_gamma_min: float | None = _fits.DEFAULT_GAMMA_MIN,
) -> tuple[list[Run], _fits.Analysis]:
    if gamma_min is not None and not gamma_min >= 0:
        raise UserError(f"--gamma-min {gamma_min:g}: must be 0 or more (or 'none')")
    if vmax_max is not None and not vmax_max > 0:
        raise UserError(f"--vmax-max {vmax_max:g}: must be above 0 m/s (or 'none')")
    runs = load_runs(run_dirs)
    points = combined_points(runs)
    if points.empty:
        raise UserError("the runs have no points in their summaries")
    return runs, _fits.analyse(points, gamma_min, vmax_max, collapse_gamma_min)


def write_analysis(
    run_dirs,
    out=None,
    gamma_min: float | None = _fits.DEFAULT_GAMMA_MIN,
    vmax_max: float | None = _fits.DEFAULT_VMAX_MAX_M_S,
    collapse_gamma_min: float | None = _fits.DEFAULT_GAMMA_MIN,
    mt_figures: bool = True,
) -> AnalysisOutput:
    from labflux.analysis.figures import all_figures  # matplotlib only when figures are made

    run_dirs = [pathlib.Path(p) for p in run_dirs]
    runs, an = analyse_runs(run_dirs, gamma_min, vmax_max, collapse_gamma_min)
    out = pathlib.Path(out) if out is not None else run_dirs[0] / "analysis"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    figs = all_figures(an, runs, out, mt=mt_figures)
    doc = an.fits_json()
    doc["runs"] = [_run_info(r) for r in runs]
    doc["labflux_version"] = __version__
    doc["analysed_by"] = provenance.current_code()
    doc["points_schema"] = POINTS_SCHEMA_VERSION  # points.csv's columns (labflux.analysis.columns)
    fits_path = out / "fits.json"
    fits_path.write_text(json.dumps(doc, indent=2, ensure_ascii=False) + "\n")
    points_path = out / "points.csv"
    _points_table(an).to_csv(points_path, index=False)
    report_path = out / "report.md"
    report_path.write_text(render_report(an, runs, figs, out))
    return AnalysisOutput(out, an, runs, figs, fits_path, report_path, points_path)


def _run_info(run: Run) -> dict:
    m = run.manifest
    return {
        "run_id": run.run_id,
        "path": str(run.path),
        "protocol": run.protocol_name,
        "protocol_path": m.get("protocol_path"),
        "backend": m.get("backend"),
        "flux_model": m.get("flux_model"),
        "seed": m.get("seed"),
        "status": run.status_text or m.get("status"),
        "labflux_version": m.get("labflux_version"),
        "started_utc": m.get("started_utc"),
        "finished_utc": m.get("finished_utc"),
        "n_points": int(len(run.summary)),
        "acquired_by": provenance.code_of(m),
        "code_differences": run.code_differences,
    }


def _points_table(an: _fits.Analysis):
    df = an.points.copy()
    used = set()
    for a in an.alpha:
        used |= set(a.used)
    df["in_alpha_fit"] = df.index.isin(list(used))
    if an.beverloo is not None:
        df["in_beverloo_fit"] = df.index.isin(list(an.beverloo.used))
    df = df.drop(columns=["setup_key", "run_index", "phi0_ref"])
    # the run's id, the summary's columns as the run wrote them, then the analysis's (columns.py)
    added = [c for c in POINTS_COLUMNS if c in df.columns]
    return df[[added[0], *(c for c in df.columns if c not in POINTS_COLUMNS), *added[1:]]]


# --------------------------------------------------------------------------------------------
# report.md


def _pm(est, digits: int = 3) -> str:
    """value ± stderr, both to the decimal of the stderr's second significant digit."""
    if est is None or not math.isfinite(est.value):
        return "—"
    if not (math.isfinite(est.stderr) and est.stderr > 0):
        return f"{est.value:.{digits}g} ± ?"
    dec = max(0, 1 - math.floor(math.log10(est.stderr)))
    return f"{est.value:.{dec}f} ± {est.stderr:.{dec}f}"


def _f(x, fmt="{:.3g}") -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "—"
    return fmt.format(x) if math.isfinite(x) else "—"


def _pm_std(std) -> str:
    """ " ± std", or nothing for a point of one repeat (no spread to state)."""
    return f" ± {_f(std, '{:.2g}')}" if math.isfinite(float(std)) else ""


def _rel(path: pathlib.Path | None, out: pathlib.Path) -> str | None:
    return None if path is None else os.path.relpath(path, out)


def _flagged_points(runs) -> list[tuple[str, int, str]]:
    """(run id, point, notes) of every point a run's quality gates flagged (summaries from before
    the gates have no ``quality`` column: nothing flagged)."""
    out = []
    for r in runs:
        summary = getattr(r, "summary", None)
        if summary is None or "quality" not in summary.columns:
            continue
        for _, row in summary[summary["quality"] == "flagged"].iterrows():
            notes = row.get("quality_notes")
            out.append((r.run_id, int(row["point"]), notes if isinstance(notes, str) and notes else "flagged"))
    return out


def budget_section(runs: list[Run]) -> list[str]:
    """The uncertainty budget of every point (``labflux.analysis.budget``) as each run's summary
    has it, of the measured Φ: its inputs per run, the formulas, and one row a point with each
    component, u_c and U."""
    runs = [r for r in runs if "flux_u_kg_s" in r.summary]
    if not runs:
        return []
    L = [
        "",
        "## Uncertainty budget",
        "",
        "Each point's measured Φ (the mean of its repeats, as in the summary) at its nominal Γ, D and d, in the "
        "manner of the GUM: components u_i = |c_i| u(x_i) "
        "with c_i = ∂Φ/∂x_i = Φ ∂ln Φ_model/∂x_i (the continuum model's slope at the point, by central "
        "differences), combined u_c = √(Σ u_i²) (the inputs uncorrelated within a point), U = k u_c. "
        "u(repeats) = s/√n (Type A; one repeat: its fit's stated error); u(balance) = u_rel,balance Φ; "
        "u(Γ) = |∂Φ/∂Γ| u_rel,Γ Γ (0 unvibrated); u(hole) = |∂Φ/∂D| a_D/√3; u(grains) = |∂Φ/∂d| a_d d/√3 "
        "(tolerances ±a as rectangular distributions). The hole's, the grains', the balance's and Γ's "
        "components are common to the points of one setup (they shift them together).",
        "",
        "| run | u_rel balance | u_rel Γ | hole ±a_D [mm] | grains ±a_d [of d] | k |",
        "|---|---|---|---|---|---|",
    ]
    for r in runs:
        spec = uncertainty_spec_of_manifest(r.manifest)
        L.append(
            f"| `{r.run_id}` | {spec.balance_scale_relative_u:g} | {spec.gamma_relative_u:g} | "
            f"{spec.hole_diameter_tolerance_mm:g} | {spec.grain_diameter_relative_tolerance:g} | {spec.coverage_factor:g} |"
        )
    names = list(BUDGET_COMPONENTS)
    L += [
        "",
        "| run | point | Φ [g/s] | "
        + " | ".join(f"{BUDGET_COMPONENTS[n]} [g/s]" for n in names)
        + " | u_c [g/s] | U [g/s] | largest share |",
        "|---|---|---|" + "---|" * len(names) + "---|---|---|",
    ]
    for run in runs:
        for _, r in run.summary.iterrows():
            parts = [float(r.get(n, math.nan)) for n in names]
            uc = float(r["flux_u_kg_s"])
            if math.isfinite(uc) and uc > 0:
                i = max(range(len(parts)), key=lambda j: parts[j] if math.isfinite(parts[j]) else -1.0)
                largest = f"{BUDGET_COMPONENTS[names[i]]} ({100 * parts[i] ** 2 / uc**2:.0f} %)"
            else:
                largest = "—"
            L.append(
                f"| `{run.run_id}` | {int(r['point'])} | {_f(r['flux_kg_s'] * 1e3, '{:.4g}')} | "
                + " | ".join(_f(x * 1e3, "{:.2g}") for x in parts)
                + f" | {_f(uc * 1e3, '{:.2g}')} | {_f(float(r['flux_expanded_u_kg_s']) * 1e3, '{:.2g}')} | {largest} |"
            )
    return L


def render_report(an: _fits.Analysis, runs: list[Run], figs: dict, out: pathlib.Path) -> str:
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    L = ["# labflux analysis", "", f"labflux {__version__}, {now}, from {len(runs)} run(s).", ""]
    L += [
        "## Runs",
        "",
        "| run | protocol | backend | flux model | seed | status | points | started (UTC) | finished (UTC) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        i = _run_info(r)
        L.append(
            f"| `{i['run_id']}` | {i['protocol']} (`{i['protocol_path']}`) | {i['backend']} | {i['flux_model']} | {i['seed']} "
            f"| {i['status']} | {i['n_points']} | {i['started_utc']} | {i['finished_utc']} |"
        )
    for r in runs:
        for note in r.notes:
            L.append(f"\n> note: {note}")
    L += [
        "",
        "## Fits",
        "",
        f"Values with standard errors (`fits.json` has every number), of the {an.flux.words} Φ "
        f"(`{an.flux.value}`: the measured Φ referred to the bed-mass law's reference depth).",
        "",
    ]
    rows = _fit_rows(an)
    if rows:
        L += ["| quantity | value | χ²/dof | points | notes |", "|---|---|---|---|---|", *rows]
    else:
        L.append(
            "No fit: these runs support none of the paper's fits (each is listed under *Not fitted* with what it "
            "needs); the Φ0 references and every point's Φ/Φ0 are below."
        )
    L += _collapse_words(an)
    if an.refused:
        L += ["", "### Not fitted", ""]
        L += [f"- {msg}" for msg in an.refused.values()]
    flagged = _flagged_points(runs)
    if flagged:
        L += [
            "",
            "### Flagged points",
            "",
            "The run's quality gates flagged these points (their repeats count, with the "
            'finding; the user guide\'s "Quality gates"):',
            "",
        ]
        L += [f"- `{run_id}` point {point}: {notes}" for run_id, point, notes in flagged]
    L += _references_and_figures(an, figs, out)
    L += _points_section(an, figs, out)
    L += budget_section(runs)
    return "\n".join(L) + "\n"


def _fit_rows(an: _fits.Analysis) -> list[str]:
    """The fits table's rows, one a fitted quantity (none when nothing could be fitted)."""
    L: list[str] = []
    if an.beverloo:
        b = an.beverloo
        note = f"Φ0 = C ρ_B g^½ (D − k d)^{{5/2}} on the unvibrated points; {b.n_holes} holes; weights {b.weighting}"
        L.append(f"| Beverloo C | {_pm(b.c)} | {_f(b.chi2_red, '{:.2f}')} | {b.n_points} | {note} |")
        L.append(f"| Beverloo k | {_pm(b.k)} | | | paper: C = 0.54 ± 0.03, k = 1.3 ± 0.2 |")
    for a in an.alpha:
        cuts = _fits.cut_text(a.gamma_min, a.vmax_max_m_s)
        L.append(
            f"| α, d = {a.grain_diameter_m * 1e3:g} mm | {_pm(a.alpha)} | {_f(a.chi2_red, '{:.2f}')} | {a.n_points} | "
            f"eq. 5 on {cuts}; stderr = statistical {_f(a.stderr_stat, '{:.2g}')} ⊕ Φ0 reference {_f(a.stderr_phi0, '{:.2g}')}; "
            f"paper: 23.4 per mm × d = {a.grain_diameter_m * 1e3 * 23.4:.1f} |"
        )
    if an.slope:
        s = an.slope
        L.append(
            f"| α/d slope [1/mm] | {_pm(s.slope_per_mm)} | {_f(s.chi2_red, '{:.2f}')} | {s.n_grain_sizes} | α = slope × d[mm]; "
            f"paper 23.4 ± 1.0 |"
        )
    if an.collapse:
        c = an.collapse
        cut = f"Γ ≥ {c.gamma_min:g}" if c.gamma_min is not None else "all Γ"
        for name, label in (("vmax", "v_max"), ("amplitude", "A"), ("gamma", "Γ")):
            L.append(
                f"| collapse scatter against {label} | {_pm(c.scatter[name], 2)} | | {c.n_points} | weighted r.m.s. of Φ/Φ0 about a "
                f"master curve in log {label} ({cut}); smaller is tighter |"
            )
        if an.collapse_all is not None and an.collapse_all.gamma_min != c.gamma_min:
            ca = an.collapse_all
            vals = ", ".join(
                f"{lbl} {_pm(ca.scatter[n], 2)}" for n, lbl in (("vmax", "v_max"), ("amplitude", "A"), ("gamma", "Γ"))
            )
            L.append(
                f"| collapse scatter, all Γ | {vals} | | {ca.n_points} | the same measure with the Γ < {c.gamma_min:g} points |"
            )
    return L


def _collapse_words(an: _fits.Analysis) -> list[str]:
    """Which abscissa Φ/Φ0 collapses against most tightly, in words."""
    L: list[str] = []
    if an.collapse:
        sc = an.collapse.scatter
        best = min(sc, key=lambda n: sc[n].value)
        names = {"vmax": "v_max", "amplitude": "A", "gamma": "Γ"}
        L += [
            "",
            f"Φ/Φ0 collapses most tightly against **{names[best]}**: scatter "
            + ", ".join(f"{names[n]} {sc[n].value:.3g}" for n in ("vmax", "amplitude", "gamma"))
            + ".",
        ]
        if an.collapse.note:
            L += ["", f"> note: {an.collapse.note}."]
    return L


def _references_and_figures(an: _fits.Analysis, figs: dict, out: pathlib.Path) -> list[str]:
    L: list[str] = []
    # Φ0 references
    vib = an.points[an.points["vibrated"]]
    if not vib.empty:
        L += [
            "",
            "### Φ0 references",
            "",
            "Φ/Φ0 divides each point by the Φ0 of its hole and grains: from the unvibrated points of "
            "that setup in the same run (inverse-variance mean), else in the other runs given, else from the Beverloo fit "
            "(for grain sizes it saw only). Φ0 is of the depth-corrected Φ, as Φ is.",
            "",
            f"| run | D [mm] | d [mm] | Φ0 {an.flux.words} ± standard error [g/s] | source | vibrated points |",
            "|---|---|---|---|---|---|",
        ]
        for (run_id, key), g in vib.groupby(["run_id", "setup_key"], sort=False):
            L.append(
                f"| `{run_id}` | {key[0] * 1e-4:g} | {key[1] * 1e-4:g} | {_f(g[an.flux.phi0].iloc[0] * 1e3, '{:.4g}')} ± "
                f"{_f(g[an.flux.phi0_stderr].iloc[0] * 1e3, '{:.2g}')} | {g['phi0_source'].iloc[0] or 'none (no Φ/Φ0)'} | {len(g)} |"
            )
    # figures
    L += ["", "## Figures", ""]
    captions = {
        "fig1": "Fig. 1: unvibrated flux Φ0 (depth-corrected) against hole diameter D, with the Beverloo fit (error bars: std of repeats).",
        "fig2": "Fig. 2: Φ/Φ0 against amplitude A, one colour per hole, one marker per Γ (open: Γ below the fit cut).",
        "fig3": "Fig. 3: Φ (depth-corrected) against A (a), v_max (b) and Γ (c); one colour per Γ.",
        "fig4": "Fig. 4: Φ/Φ0 against v_max with the fitted eq. 5 (solid in the fit range, dashed beyond); inset α against d.",
    }
    for key, cap in captions.items():
        p = figs.get(key)
        if p is None:
            L.append(f"- {cap.split(':')[0]}: not drawn (no data for it in these runs).")
        else:
            L += [f"![{cap}]({_rel(p, out)})", "", f"*{cap}*", ""]
    mt = figs.get("mt") or {}
    if mt:
        L += [
            "m(t) quality figures, one per point (repeats with their fitted lines, residuals, repeat fluxes; Φ measured, "
            "as acquired): `mt/<run>/pNNN.png`, "
            "linked from the table below.",
            "",
        ]
    return L


def _points_section(an: _fits.Analysis, figs: dict, out: pathlib.Path) -> list[str]:
    L: list[str] = []
    mt = figs.get("mt") or {}
    # points
    L += [
        "## Points",
        "",
        "Φ measured (as acquired: the run's summary, `flux_kg_s`) and Φ depth-corrected (`flux_depth_corrected_kg_s`, "
        "what the fits use) ± the standard deviation of its repeats (the paper's error bar; — with one repeat); "
        "u_c the measured Φ's combined standard uncertainty (the budget below); "
        "Φ/Φ0 ± its propagated standard error. Points and repeats are numbered from 0, as in the file names.",
        "",
        "| run | point | D [mm] | d [mm] | f [Hz] | Γ | A [mm] | v_max [m/s] | Φ measured ± std [g/s] | u_c [g/s] "
        "| Φ depth-corrected ± std [g/s] | Φ/Φ0 ± stderr | Φ0 from | in α fit | m(t) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    used = set()
    for a in an.alpha:
        used |= set(a.used)
    for idx, r in an.points.iterrows():
        link = mt.get((r["run_id"], int(r["point"])))
        link = f"[png]({_rel(link, out)})" if link else "—"
        vib_ = bool(r["vibrated"])
        L.append(
            f"| `{r['run_id']}` | {int(r['point'])} | {r['hole_diameter_m'] * 1e3:g} | {r['grain_diameter_m'] * 1e3:g} | "
            f"{_f(r['frequency_hz'], '{:.4g}') if vib_ else '0'} | {_f(r['gamma'], '{:g}') if vib_ else '0'} | "
            f"{_f(r['amplitude_m'] * 1e3) if vib_ else '0'} | {_f(r['vmax_m_s']) if vib_ else '0'} | "
            f"{_f(r[MEASURED.value] * 1e3, '{:.4g}')}{_pm_std(r[MEASURED.std] * 1e3)} | "
            f"{_f(r.get('flux_u_kg_s', math.nan) * 1e3, '{:.2g}')} | "
            f"{_f(r[an.flux.value] * 1e3, '{:.4g}')}{_pm_std(r[an.flux.std] * 1e3)} | "
            f"{(_f(r['ratio'], '{:.3f}') + ' ± ' + _f(r['ratio_err'], '{:.2g}')) if vib_ and np.isfinite(r['ratio']) else '—'} | "
            f"{(r['phi0_source'] or '—') if vib_ else '(reference)'} | {'yes' if idx in used else ''} | {link} |"
        )
    L += [
        "",
        "## Method",
        "",
        _fits.__doc__.split("Weights and errors, one policy for every fit:", 1)[-1].strip(),
        "",
        _fits.collapse_measure.__doc__.strip().replace("\n    ", "\n"),
        "",
    ]
    return L
