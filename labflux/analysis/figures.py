"""The paper's figures, as PNG files, from an ``Analysis`` (``labflux.analysis.fits``).

Matplotlib runs headless (Agg canvas on ``matplotlib.figure.Figure``; pyplot is never
imported, so no display and no global state). Each function returns the path it wrote, or
None when the data hold nothing to plot.
"""

from __future__ import annotations

import pathlib
import textwrap
from typing import Literal

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from labflux import physics
from labflux.analysis.columns import DEPTH_CORRECTED, MEASURED
from labflux.analysis.fits import Analysis
from labflux.analysis.flux import runner_line
from labflux.analysis.repeats import point_statistics
from labflux.analysis.runs import Run
from labflux.store import read_mt

DPI = 110
MARKERS = ["o", "s", "^", "D", "v", "P", "X", "<", ">", "h"]


def _new(figsize=(6.4, 4.8), layout: Literal["constrained", "compressed", "tight"] | None = "constrained") -> Figure:
    fig = Figure(figsize=figsize, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: pathlib.Path, dpi: int = DPI) -> pathlib.Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def _setup_label(D: float, d: float) -> str:
    return f"D = {D * 1e3:g} mm, d = {d * 1e3:g} mm"


def _gamma_colours(gammas) -> dict:
    vals = sorted({round(float(g), 6) for g in gammas})
    cmap = colormaps["viridis"]
    return {g: cmap(0.9 * i / max(len(vals) - 1, 1)) for i, g in enumerate(vals)}


def _setup_colours(keys) -> dict:
    cmap = colormaps["tab10"]
    return {k: cmap(i % 10) for i, k in enumerate(sorted(set(keys)))}


# --------------------------------------------------------------------------------------------


def figure_beverloo(an: Analysis, out: pathlib.Path) -> pathlib.Path | None:
    """Fig. 1: Φ0 (the analysis's Φ: depth-corrected) against D with the Beverloo fit."""
    flux = an.flux
    pts = an.points[~an.points["vibrated"] & np.isfinite(an.points[flux.value])]
    if pts.empty:
        return None
    fig = _new()
    ax = fig.add_subplot()
    drawn = []  # every value drawn [g/s], so that the axis holds each error bar whole
    colours = _setup_colours(np.round(pts["grain_diameter_m"] * 1e7))
    for i, (dk, g) in enumerate(pts.groupby(np.round(pts["grain_diameter_m"] * 1e7))):
        d = float(g["grain_diameter_m"].iloc[0])
        c = colours[dk]
        y, err = g[flux.value].to_numpy(float) * 1e3, g[flux.std].fillna(0).to_numpy(float) * 1e3
        drawn += [*(y - err), *(y + err)]
        ax.errorbar(
            g["hole_diameter_m"] * 1e3,
            y,
            yerr=err,
            fmt=MARKERS[i % len(MARKERS)],
            color=c,
            capsize=3,
            label=f"unvibrated, d = {d * 1e3:g} mm (error bar: std of repeats)",
        )
        if an.beverloo is not None:
            rho = float(g["bulk_density_kg_m3"].median())
            D = np.linspace(
                max(an.beverloo.k.value * d * 1.001, 0.9 * g["hole_diameter_m"].min()),
                1.05 * g["hole_diameter_m"].max(),
                200,
            )
            fit = physics.beverloo_flux_kg_s(D, d, rho, an.beverloo.c.value, an.beverloo.k.value)
            ax.plot(D * 1e3, fit * 1e3, "-", color=c, label=f"Beverloo fit, d = {d * 1e3:g} mm")
            drawn += [float(np.nanmin(fit)) * 1e3, float(np.nanmax(fit)) * 1e3]
    if an.beverloo is not None:
        b = an.beverloo
        ax.text(
            0.03,
            0.97,
            f"$\\Phi_0 = C\\rho_B g^{{1/2}}(D-kd)^{{5/2}}$\nC = {b.c.value:.3f} ± {b.c.stderr:.3f}\n"
            f"k = {b.k.value:.2f} ± {b.k.stderr:.2f}\nχ²/dof = {b.chi2_red:.2f}",
            transform=ax.transAxes,
            va="top",
            fontsize=9,
        )
    else:
        ax.text(
            0.03,
            0.97,
            "no Beverloo fit:\n" + _wrap(an.refused.get("beverloo", "")),
            transform=ax.transAxes,
            va="top",
            fontsize=8,
        )
    lo, hi = float(np.nanmin(drawn)), float(np.nanmax(drawn))
    pad = 0.12 * (hi - lo) if hi > lo else max(0.05 * abs(hi), 1e-3)
    ax.set_ylim(lo - pad, hi + 2.5 * pad)  # room above for the fit's words, below for the legend
    ax.set_xlabel("hole diameter D [mm]")
    ax.set_ylabel(f"unvibrated flux $\\Phi_0$, {flux.words} [g/s]")
    ax.set_title("Fig. 1: dc flux against hole diameter")
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, out / "fig1_phi0_vs_hole_diameter.png")


def _wrap(text: str, width: int = 60) -> str:
    return "\n".join(textwrap.wrap(text, width))


def figure_ratio_vs_amplitude(an: Analysis, out: pathlib.Path) -> pathlib.Path | None:
    """Fig. 2: Φ/Φ0 against A, one colour per hole, one marker per Γ."""
    pts = an.points[an.points["vibrated"] & np.isfinite(an.points["ratio"]) & (an.points["amplitude_m"] > 0)]
    if pts.empty:
        return None
    fig = _new((7.0, 5.0))
    ax = fig.add_subplot()
    scol = _setup_colours(pts["setup_key"])
    gammas = sorted({round(float(g), 6) for g in pts["gamma"]})
    gmark = {g: MARKERS[i % len(MARKERS)] for i, g in enumerate(gammas)}
    for (key, gam), g in pts.groupby(["setup_key", pts["gamma"].round(6)]):
        g = g.sort_values("amplitude_m")
        ax.errorbar(
            g["amplitude_m"] * 1e3,
            g["ratio"],
            yerr=g["ratio_err"].fillna(0),
            fmt=gmark[gam] + "-",
            lw=0.6,
            ms=5,
            color=scol[key],
            mfc="none" if gam < (an.gamma_min or 0) else scol[key],
            capsize=2,
        )
    ax.axhline(1.0, color="0.6", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("vibration amplitude A [mm]")
    ax.set_ylabel("normalized flux $\\Phi/\\Phi_0$ [1]")
    sources = sorted(set(pts["phi0_source"].dropna()))
    ax.set_title(f"Fig. 2: normalized flux against amplitude ($\\Phi_0$ from {', '.join(sources)})", fontsize=10)
    handles = [
        Line2D([], [], color=scol[k], marker="o", ls="-", label=_setup_label(k[0] * 1e-7, k[1] * 1e-7))
        for k in sorted(scol)
    ]
    handles += [
        Line2D(
            [],
            [],
            color="0.3",
            marker=gmark[g],
            ls="none",
            mfc="none" if g < (an.gamma_min or 0) else "0.3",
            label=f"Γ = {g:g}",
        )
        for g in gammas
    ]
    ax.legend(handles=handles, fontsize=8, loc="lower left")
    return _save(fig, out / "fig2_ratio_vs_amplitude.png")


def figure_flux_three_panels(an: Analysis, out: pathlib.Path) -> pathlib.Path | None:
    """Fig. 3: Φ against A, v_max and Γ (one colour per Γ, one marker per hole)."""
    flux = an.flux
    pts = an.points[an.points["vibrated"] & np.isfinite(an.points[flux.value]) & (an.points["amplitude_m"] > 0)]
    if pts.empty:
        return None
    fig = _new((13.0, 4.4))
    axes = fig.subplots(1, 3, sharey=True)
    gcol = _gamma_colours(pts["gamma"])
    keys = sorted(set(pts["setup_key"]))
    smark = {k: MARKERS[i % len(MARKERS)] for i, k in enumerate(keys)}
    ref = an.points[~an.points["vibrated"] & np.isfinite(an.points[flux.value])]
    for ax, col, scale, xlabel, log in (
        (axes[0], "amplitude_m", 1e3, "vibration amplitude A [mm]", True),
        (axes[1], "vmax_m_s", 1.0, "peak velocity $v_{max}$ [m/s]", True),
        (axes[2], "gamma", 1.0, "peak acceleration Γ = Aω²/g [1]", False),
    ):
        for (key, gam), g in pts.groupby(["setup_key", pts["gamma"].round(6)]):
            g = g.sort_values(col)
            ax.errorbar(
                g[col] * scale,
                g[flux.value] * 1e3,
                yerr=g[flux.std].fillna(0) * 1e3,
                fmt=smark[key],
                ms=4.5,
                color=gcol[gam],
                capsize=2,
                ls="none",
            )
        for key in keys:
            r = ref[ref["setup_key"] == key]
            if not r.empty:
                ax.axhline(float(r[flux.value].mean()) * 1e3, color="0.5", lw=0.8, ls="--")
        if log:
            ax.set_xscale("log")
            lo, hi = float((pts[col] * scale).min()), float((pts[col] * scale).max())
            if hi / lo < 100:  # under two decades: label 1-2-5, or one tick would carry a label
                ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
                ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(xlabel)
    axes[0].set_ylabel(f"flux Φ, {flux.words} [g/s]")
    for ax, tag in zip(axes, "abc"):
        ax.set_title(f"Fig. 3{tag}", fontsize=10, loc="left")
    handles = [Line2D([], [], color=gcol[g], marker="o", ls="none", label=f"Γ = {g:g}") for g in sorted(gcol)]
    if len(keys) > 1:
        handles += [
            Line2D([], [], color="0.3", marker=smark[k], ls="none", label=_setup_label(k[0] * 1e-7, k[1] * 1e-7))
            for k in keys
        ]
    else:
        k = keys[0]
        handles.append(Line2D([], [], color="none", label=_setup_label(k[0] * 1e-7, k[1] * 1e-7)))
    if not ref.empty:
        handles.append(Line2D([], [], color="0.5", ls="--", label=f"$\\Phi_0$ (unvibrated, {flux.words})"))
    fig.legend(handles=handles, fontsize=8, loc="outside right center")
    fig.suptitle(
        f"Flux under vibration ({flux.words}) against amplitude, peak velocity and acceleration "
        "(error bar: std of repeats)",
        fontsize=10,
    )
    return _save(fig, out / "fig3_flux_vs_A_vmax_gamma.png")


def figure_dilation_law(an: Analysis, out: pathlib.Path) -> pathlib.Path | None:
    """Fig. 4: Φ/Φ0 against v_max with the fitted law; inset α against d."""
    pts = an.points[an.points["vibrated"] & np.isfinite(an.points["ratio"]) & (an.points["vmax_m_s"] > 0)]
    if pts.empty:
        return None
    fig = _new((9.6, 6.2))
    if an.alpha:  # the paper's inset, as a side panel so that it hides no point
        ax, ins = fig.subplots(1, 2, width_ratios=[3, 1])
    else:
        ax, ins = fig.add_subplot(), None
    dkeys = sorted(set(np.round(pts["grain_diameter_m"] * 1e7)))
    dcol = _setup_colours(dkeys)
    used = set()
    for a in an.alpha:
        used |= set(a.used)
    fit_by_d = {round(a.grain_diameter_m * 1e7): a for a in an.alpha}
    gmin = an.gamma_min if an.gamma_min is not None else -np.inf
    vcut = an.vmax_max
    handles = []
    for i, dk in enumerate(dkeys):
        g = pts[np.round(pts["grain_diameter_m"] * 1e7) == dk]
        d = float(g["grain_diameter_m"].iloc[0])
        c = dcol[dk]
        m = MARKERS[i % len(MARKERS)]
        inf = g.index.isin(list(used))
        low = (g["gamma"] < gmin - 1e-9).to_numpy()
        beyond = ~inf & ~low & ((g["vmax_m_s"] > vcut + 1e-12).to_numpy() if vcut is not None else False)
        unfitted = ~inf & ~low & ~beyond  # within the cuts, yet no α for them (the report says why)
        for sel, kw in (
            (inf, dict(mfc=c)),
            (beyond, dict(mfc="white")),
            (unfitted, dict(mfc=c, alpha=0.35)),
            (low, dict(mfc="none", mec="0.55", ecolor="0.55", color="0.55")),
        ):
            if sel.any():
                s = g[sel]
                ax.errorbar(
                    s["vmax_m_s"],
                    s["ratio"],
                    yerr=s["ratio_err"].fillna(0),
                    fmt=m,
                    ms=5,
                    capsize=2,
                    **({"color": c} | kw),
                )
        # one legend entry for each kind of point there is: none for a kind not drawn
        words = f"d = {d * 1e3:g} mm"
        if inf.any():
            handles.append(Line2D([], [], color=c, marker=m, ls="none", label=f"{words}, in the fit"))
        if beyond.any():
            handles.append(
                Line2D([], [], color=c, marker=m, mfc="white", ls="none", label=f"{words}, outside the v_max cut")
            )
        if unfitted.any():
            why = "not fitted (the report says why)" if dk not in fit_by_d else "not in the fit"
            handles.append(Line2D([], [], color=c, marker=m, alpha=0.35, ls="none", label=f"{words}, {why}"))
        if low.any():
            handles.append(
                Line2D(
                    [],
                    [],
                    color="0.55",
                    marker=m,
                    mfc="none",
                    ls="none",
                    label=f"{words}, Γ < {gmin:g} (not fitted)",
                )
            )
        if dk in fit_by_d:
            a = fit_by_d[dk]
            vmax_hi = float(pts["vmax_m_s"].max()) * 1.05
            v_in = np.linspace(0, vcut if vcut is not None else vmax_hi, 200)
            ax.plot(v_in, physics.dilation_flux_ratio(v_in, a.alpha.value, d), "-", color=c)
            if vcut is not None and vmax_hi > vcut:
                v_out = np.linspace(vcut, vmax_hi, 200)
                ax.plot(v_out, physics.dilation_flux_ratio(v_out, a.alpha.value, d), "--", color=c, lw=0.9)
            handles.append(
                Line2D(
                    [],
                    [],
                    color=c,
                    ls="-",
                    label=f"eq. 5, α = {a.alpha.value:.1f} ± {a.alpha.stderr:.1f} (χ²/dof {a.chi2_red:.2f})",
                )
            )
    if not an.alpha:
        ax.text(
            0.03,
            0.04,
            "no α fit:\n" + _wrap(an.refused.get("alpha", "")),
            transform=ax.transAxes,
            va="bottom",
            fontsize=8,
        )
    if vcut is not None:
        ax.axvline(vcut, color="0.7", ls=":", lw=1)
        handles.append(Line2D([], [], color="0.7", ls=":", label=f"fit range v_max ≤ {vcut:g} m/s"))
    ax.set_xlabel("peak velocity $v_{max}$ [m/s]")
    ax.set_ylabel("normalized flux $\\Phi/\\Phi_0$ [1]")
    ax.set_ylim(0, max(1.15, float(np.nanmax(pts["ratio"] + pts["ratio_err"].fillna(0))) * 1.05))
    ax.set_xlim(0, None)
    ax.set_title("Fig. 4: the dilation law $\\Phi/\\Phi_0 = (1+v_{max}^2/\\alpha g d)^{-3}$", fontsize=10)
    # Below the axes: inside, it would cover the points between 0.2 and 0.3 m/s.
    fig.legend(handles=handles, fontsize=7.5, loc="outside lower center", ncol=3 if len(handles) > 4 else len(handles))
    if ins is not None:
        d = np.array([a.grain_diameter_m for a in an.alpha]) * 1e3
        av = np.array([a.alpha.value for a in an.alpha])
        ae = np.array([a.alpha.stderr for a in an.alpha])
        ins.errorbar(d, av, yerr=ae, fmt="o", color="k", ms=4, capsize=2, label="fitted α")
        if an.slope is not None:
            dd = np.linspace(0, d.max() * 1.1, 50)
            ins.plot(
                dd,
                physics.alpha_for_grain(dd * 1e-3, an.slope.slope_per_mm.value),
                "-",
                color="C3",
                label=f"slope {an.slope.slope_per_mm.value:.1f} ± {an.slope.slope_per_mm.stderr:.1f} /mm",
            )
        ins.set_xlim(0, d.max() * 1.15)
        ins.set_ylim(0, (av + ae).max() * 1.2)
        ins.set_xlabel("grain diameter d [mm]")
        ins.set_ylabel("dilation parameter α [1]")
        ins.set_title("inset: α against d", fontsize=10)
        ins.legend(fontsize=7.5, loc="upper left")
    return _save(fig, out / "fig4_ratio_vs_vmax.png")


# --------------------------------------------------------------------------------------------


MAX_PLOT_SAMPLES = 300


def figure_mt_point(run: Run, row: pd.Series, out: pathlib.Path) -> pathlib.Path | None:
    """The m(t) quality figure of one point (``mt_point_figure``) as a PNG, or None."""
    point = int(row["point"])
    fig = mt_point_figure(run, row)
    return None if fig is None else _save(fig, out / "mt" / run.run_id / f"p{point:03d}.png", dpi=80)


def mt_point_figure(run: Run, row: pd.Series) -> Figure | None:
    """m(t) quality of one point: each repeat with its fitted line, the residuals, and the
    repeats' fluxes with their mean ± std (the error bar). Every Φ here is the measured one,
    as the run fitted each repeat (``runner_line``): the title's Φ and the mean line are one
    number, the mean of the slopes drawn (the summary's ``flux_kg_s``)."""
    point = int(row["point"])
    n_rep = int(row["n_repeats"]) if np.isfinite(row["n_repeats"]) else 0
    transient = float(row.get("transient_s", np.nan))
    if not np.isfinite(transient):
        transient = run.transient_s
    series = []
    for r in range(max(n_rep, 1) + 5):  # a few beyond n_repeats, in case a repeat was dropped
        p = run.mt_path(point, r)
        if p is None:
            if r >= n_rep:
                break
            continue
        df, meta = read_mt(p)
        try:
            fit = runner_line(df["t_s"].to_numpy(), df["mass_kg"].to_numpy(), transient, meta)
        except Exception:
            fit = None
        series.append((r, df, fit))
    if not series:
        return None
    fig = _new((9.0, 6.4), layout=None)  # fixed margins: constrained layout doubles the cost
    gs = fig.add_gridspec(
        3,
        2,
        width_ratios=[3, 1.2],
        height_ratios=[2.2, 1, 1],
        left=0.09,
        right=0.98,
        bottom=0.08,
        top=0.82,
        wspace=0.28,
        hspace=0.08,
    )
    ax, axr, axg = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[2, 0])
    axf = fig.add_subplot(gs[:, 1])
    axr.sharex(ax)
    axg.sharex(ax)
    ax.tick_params(labelbottom=False)
    axr.tick_params(labelbottom=False)
    fluxes: list[float] = []
    errs: list[float] = []
    reps: list[int] = []
    for i, (r, df, fit) in enumerate(series):
        t = df["t_s"].to_numpy(float)
        m = df["mass_kg"].to_numpy(float)
        step = max(1, t.size // MAX_PLOT_SAMPLES)
        c = f"C{i % 10}"
        ax.plot(t[::step], m[::step] * 1e3, ".", ms=2, color=c, label=f"repeat {r}")
        if "gamma_a" in df and bool(row.get("vibrated", False)):
            # Γ is read once a chunk and held over its samples (gamma_t_s: when): drawn as steps
            axg.step(t[::step], df["gamma_a"].to_numpy(float)[::step], where="post", color=c, lw=0.8)
            axg.step(t[::step], df["gamma_b"].to_numpy(float)[::step], where="post", color=c, lw=0.8, ls="--")
        if fit is not None:
            ax.plot(
                [fit.t_start_s, fit.t_end_s],
                (fit.intercept_kg + fit.flux_kg_s * np.array([fit.t_start_s, fit.t_end_s])) * 1e3,
                "-",
                color="k",
                lw=0.8,
            )
            res = m - (fit.intercept_kg + fit.flux_kg_s * t)
            axr.plot(t[::step], res[::step] * 1e3, ".", ms=2, color=c)
            fluxes.append(fit.flux_kg_s)
            errs.append(fit.stderr_kg_s)
            reps.append(r)
    ax.plot([], [], "-", color="k", lw=0.8, label="fitted line")
    if transient > 0:
        for a in (ax, axr):
            a.axvspan(0, transient, color="0.9", zorder=0)
        ax.plot([], [], "s", color="0.9", label=f"transient {transient:g} s (not fitted)")
    axr.axhline(0, color="0.5", lw=0.6)
    ax.set_ylabel("collected mass m [g]")
    axr.set_ylabel("residual [g]")
    if bool(row.get("vibrated", False)):
        axg.set_ylabel("Γ (— a, -- b)")
        axg.axhline(float(row["gamma"]), color="0.5", lw=0.6)
    else:
        axg.text(0.5, 0.5, "unvibrated", transform=axg.transAxes, ha="center", va="center", color="0.5")
        axg.set_yticks([])
    axg.set_xlabel("time since acquisition start t [s]")
    # the legend sits above the data, never on it
    ax.legend(fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.01), ncol=4, markerscale=3, frameon=False)
    st = point_statistics(fluxes) if fluxes else None  # the mean line, its band and the title
    if st is not None:
        axf.errorbar(
            reps,
            np.array(fluxes) * 1e3,
            yerr=np.array(errs) * 1e3,
            fmt="o",
            color="k",
            capsize=3,
            label="repeat slope ± stderr",
        )
        axf.axhline(st.flux_kg_s * 1e3, color="C3", lw=1, label="mean")
        if np.isfinite(st.flux_std_kg_s):
            axf.axhspan(
                (st.flux_kg_s - st.flux_std_kg_s) * 1e3,
                (st.flux_kg_s + st.flux_std_kg_s) * 1e3,
                color="C3",
                alpha=0.15,
                label="± std (error bar)",
            )
        axf.set_xticks(reps)
        axf.legend(fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.01), frameon=False)
    axf.set_xlabel("repeat")
    axf.set_ylabel("flux Φ, measured [g/s]")
    if row.get("vibrated", False):
        drive = f"f = {row['frequency_hz']:.4g} Hz, Γ = {row['gamma']:g}, A = {row['amplitude_m'] * 1e3:.3g} mm, v_max = {row['vmax_m_s']:.3g} m/s"
    else:
        drive = "unvibrated"
    # the title states the numbers the right-hand panel draws: the mean and std of these slopes
    if st is None:
        phi = "Φ measured: no repeat could be fitted"
    else:
        spread = (
            f"± {st.flux_std_kg_s * 1e3:.2g} g/s (std of {st.n_repeats} repeats)"
            if np.isfinite(st.flux_std_kg_s)
            else f"({st.n_repeats} repeat: no std)"
        )
        phi = f"Φ measured = {st.flux_kg_s * 1e3:.4g} g/s {spread}"
        corrected = row.get(DEPTH_CORRECTED.value, np.nan)
        if np.isfinite(corrected) and corrected != row.get(MEASURED.value):
            phi += f"; depth-corrected {corrected * 1e3:.4g} g/s"
    fig.suptitle(
        f"{run.run_id} point {point}: {_setup_label(row['hole_diameter_m'], row['grain_diameter_m'])}, {drive}\n{phi}",
        fontsize=9,
        y=0.985,
    )
    return fig


def all_figures(an: Analysis, runs: list[Run], out: pathlib.Path, mt: bool = True) -> dict:
    """Every figure; returns {"fig1": path|None, ..., "mt": {(run_id, point): path}}."""
    out = pathlib.Path(out)
    mt_paths: dict[tuple[str, int], pathlib.Path] = {}
    paths = {
        "fig1": figure_beverloo(an, out),
        "fig2": figure_ratio_vs_amplitude(an, out),
        "fig3": figure_flux_three_panels(an, out),
        "fig4": figure_dilation_law(an, out),
        "mt": mt_paths,
    }
    if mt:
        by_id = {r.run_id: r for r in runs}
        for _, row in an.points.iterrows():
            p = figure_mt_point(by_id[row["run_id"]], row, out)
            if p is not None:
                mt_paths[(row["run_id"], int(row["point"]))] = p
    return paths
