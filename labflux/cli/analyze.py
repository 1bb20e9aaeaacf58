"""``labflux analyze RUN_DIR [RUN_DIR ...] [--out DIR]``: the paper's fits and figures."""

from __future__ import annotations

import argparse
import math
import sys

from labflux.analysis.report import write_analysis


def _cut(text: str) -> float | None:
    if text.strip().lower() in ("none", "off", "inf"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a number or 'none'") from None
    if not math.isfinite(value):
        return None
    return value


def configure(p) -> None:
    p.description = (
        "Read run folders, fit the paper's laws (Beverloo C and k on unvibrated points; α of "
        "Φ/Φ0 = (1 + v_max²/(α g d))^-3 per grain size; α against d) and measure how tightly Φ/Φ0 "
        "collapses against v_max, A and Γ. Writes fits.json, points.csv, PNG figures and report.md."
    )
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folder(s), e.g. a fig1 run and a fig3 run")
    p.add_argument("--out", metavar="DIR", help="output folder (default: analysis/ in the first run folder)")
    p.add_argument(
        "--gamma-min",
        type=_cut,
        default=2.0,
        metavar="G",
        help="α fit uses points with Γ ≥ G (default 2, the fluidization threshold; 'none': no cut)",
    )
    p.add_argument(
        "--vmax-max",
        type=_cut,
        default=0.3,
        metavar="V",
        help="α fit uses points with v_max ≤ V m/s (default 0.3; 'none': no cut)",
    )
    p.add_argument(
        "--collapse-gamma-min",
        type=_cut,
        default=argparse.SUPPRESS,
        metavar="G",
        help="collapse measure uses points with Γ ≥ G (default: the --gamma-min cut; 'none': all points)",
    )
    p.add_argument("--no-mt-figures", action="store_true", help="skip the per-point m(t) quality figures (faster)")
    p.set_defaults(func=_main)


def _main(args) -> int:
    collapse_gamma_min = getattr(args, "collapse_gamma_min", args.gamma_min)
    res = write_analysis(
        args.runs,
        args.out,
        gamma_min=args.gamma_min,
        vmax_max=args.vmax_max,
        collapse_gamma_min=collapse_gamma_min,
        mt_figures=not args.no_mt_figures,
    )
    an = res.analysis
    for run in res.runs:  # a run that is not whole is said first, never analysed as complete
        if run.status in ("incomplete", "stopped"):
            print(f"labflux: warning: {run.path}: {run.status_text}", file=sys.stderr)
    print(
        f"Fits of the {an.flux.words} Φ ({an.flux.value}; the run's table and summary.csv give the measured Φ, flux_kg_s):"
    )
    for ref in an.phi0_references():
        if ref["value_kg_s"] is None:
            continue
        error = f" ± {ref['stderr_kg_s'] * 1e3:.2g}" if ref["stderr_kg_s"] is not None else " (one repeat: no error)"
        print(
            f"Φ0 {an.flux.words} (D = {ref['hole_diameter_m'] * 1e3:g} mm, d = {ref['grain_diameter_m'] * 1e3:g} mm) = "
            f"{ref['value_kg_s'] * 1e3:.4g}{error} g/s ({ref['source']})"
        )
    ratios = [r for r in an.flux_ratios() if r["value"] is not None]
    if ratios:
        values = ", ".join(f"{r['value']:.3f}" for r in ratios[:8]) + (", ..." if len(ratios) > 8 else "")
        print(f"Φ/Φ0 at {len(ratios)} vibrated point(s): {values} (points.csv has each with its error)")
    if an.beverloo:
        b = an.beverloo
        print(
            f"Beverloo: C = {b.c.value:.4f} ± {b.c.stderr:.4f}, k = {b.k.value:.3f} ± {b.k.stderr:.3f} "
            f"(χ²/dof {b.chi2_red:.2f}, {b.n_points} points)"
        )
    for a in an.alpha:
        print(
            f"α (d = {a.grain_diameter_m * 1e3:g} mm) = {a.alpha.value:.2f} ± {a.alpha.stderr:.2f} "
            f"(χ²/dof {a.chi2_red:.2f}, {a.n_points} points)"
        )
    if an.slope:
        s = an.slope.slope_per_mm
        print(f"α/d slope = {s.value:.2f} ± {s.stderr:.2f} per mm (χ²/dof {an.slope.chi2_red:.2f})")
    if an.collapse:
        sc = an.collapse.scatter
        print(
            "collapse scatter of Φ/Φ0: "
            + ", ".join(
                f"{lbl} {sc[n].value:.4f} ± {sc[n].stderr:.4f}"
                for n, lbl in (("vmax", "v_max"), ("amplitude", "A"), ("gamma", "Γ"))
            )
        )
        if an.collapse.note:
            print(f"  note: {an.collapse.note}")
    for run in res.runs:
        if run.code_differences:
            print(
                f"labflux: note: {run.run_id} was acquired by other code than analyses it: "
                f"{'; '.join(run.code_differences)}",
                file=sys.stderr,
            )
    for msg in an.refused.values():
        print(f"refused: {msg}", file=sys.stderr)
    n_fig = sum(p is not None for k, p in res.figures.items() if k != "mt") + len(res.figures.get("mt") or {})
    print(f"wrote {res.report_path}, {res.fits_path.name}, {res.points_path.name} and {n_fig} figures in {res.out}")
    if not res.any_fit:
        # what the runs support is written; exit 0 keeps a `run && analyze` chain going
        print(
            f"labflux: no fit these runs support (each refusal above says what it would need); "
            f"report and figures written to {res.out}",
            file=sys.stderr,
        )
    return 0
