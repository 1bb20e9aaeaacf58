"""The one-line headline fit of a run, for ``labflux run`` to print after its points table.

``safe_headline_text`` is what the end of a run calls: a run whose folder cannot be analysed
prints no headline rather than failing a run that has already recorded its data.
``headline_text`` is the same text, raising ``UserError`` for a folder that is not a run.
"""

from __future__ import annotations

import pathlib

from labflux.analysis.fits.cuts import fits_within_reach
from labflux.errors import UserError


def headline_text(run_dir: pathlib.Path) -> str | None:
    """The fit(s) this run's protocol supports on its own, one line each; None when none.

    e.g. "Beverloo: C = 0.541 ± 0.008, k = 1.31 ± 0.05 (χ²/dof 1.2)" or
    "α = 21.2 ± 0.4 at d = 0.91 mm (χ²/dof 1.1, Γ ≥ 2 and v_max ≤ 0.3 m/s)". Never raises
    for a run whose data support no fit; a folder that is not a run is a UserError.
    """
    from labflux.analysis.report import analyse_runs  # pandas and scipy.optimize: not for a run no fit is made of

    _, an = analyse_runs([pathlib.Path(run_dir)])
    parts = []
    if an.beverloo is not None:
        b = an.beverloo
        parts.append(
            f"Beverloo: C = {b.c.value:.3f} ± {b.c.stderr:.3f}, k = {b.k.value:.2f} ± {b.k.stderr:.2f}"
            + (f" (χ²/dof {b.chi2_red:.2f})" if b.chi2_red == b.chi2_red else "")
        )
    for a in an.alpha:
        parts.append(
            f"α = {a.alpha.value:.1f} ± {a.alpha.stderr:.1f} at d = {a.grain_diameter_m * 1e3:g} mm"
            + (f" (χ²/dof {a.chi2_red:.2f})" if a.chi2_red == a.chi2_red else "")
        )
    if an.slope is not None:
        s = an.slope.slope_per_mm
        parts.append(f"α/d slope = {s.value:.1f} ± {s.stderr:.1f} per mm")
    if an.collapse is not None and not an.collapse.note:  # one Γ: the measure cannot compare
        sc = an.collapse.scatter
        parts.append(
            "collapse scatter of Φ/Φ0: "
            f"v_max {sc['vmax'].value:.3f}, A {sc['amplitude'].value:.3f}, Γ {sc['gamma'].value:.3f}"
        )
    return "\n".join(parts) if parts else None


def safe_headline_text(run_dir: pathlib.Path, rows: list[dict] | None = None) -> str | None:
    """``headline_text`` that turns a UserError into None (for the end of a run). With the run's
    summary ``rows``, a run whose points are too few for any fit (``fits_within_reach``) gets
    None without loading the analysis (pandas, scipy.optimize: half a second of CPU)."""
    if rows is not None and not fits_within_reach(rows):
        return None
    try:
        return headline_text(run_dir)
    except UserError:
        return None
