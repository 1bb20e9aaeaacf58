"""Drawing a frame: as text for the terminal (plotext's charts, composed side by side), or on a
matplotlib figure for ``--window``."""

from __future__ import annotations

import math
import threading

import numpy as np

from labflux.watch.frame import CurrentRepeat, Frame, PointFlux

#: plotext keeps one global figure: one frame is drawn at a time.
_PLOTEXT_LOCK = threading.Lock()
#: At most this many m(t) samples are drawn (every k-th one); the fit uses them all.
MAX_DRAWN_SAMPLES = 2000
HEADER_LINES = 3
#: A chart's title must be this much narrower than the chart (its y axis), or plotext drops it.
TITLE_MARGIN = 12


# -- words --------------------------------------------------------------------------------------
def hms(seconds: float | None) -> str:
    """``1:02:03`` (h:mm:ss), ``2:03`` (m:ss) under an hour; ``?`` when unknown."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    h, rem = divmod(int(round(seconds)), 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def _span(n: int) -> str:
    """How a count of things numbered from 0 reads: ``0–4``."""
    return f"0–{n - 1}" if n > 0 else "none"


def header_lines(frame: Frame) -> list[str]:
    """The run's state in three lines: what, where, how far."""
    f = frame
    if f.status_text and f.status_text != f.status:  # stopped (its process is gone ...), incomplete: ...
        status = f.status_text
    else:
        status = f.status + (f" ({f.reason})" if f.reason and not f.running else "")
    lines = [f"labflux watch · {f.run_id} · protocol {f.protocol} · {f.backend} backend · status {status}"]
    c = f.current
    if c is None:
        where = "no repeat started yet"
    else:
        doing = (
            f"acquiring {c.t_s[-1] if c.t_s.size else 0.0:.1f} of {c.acquisition_s:g} s"
            if c.in_progress and f.running
            else "partial, not finished"
            if c.in_progress
            else "finished"
        )
        where = f"point {c.point} of {_span(f.n_points)}, repeat {c.repeat} of {_span(f.n_repeats)} ({c.stem}, {doing})"
    idle = f" · last write {f.idle_s:.0f} s ago" if f.idle_s is not None and f.idle_s >= 30 else ""
    lines.append(f"{where} · repeats done {f.acquisitions_done}/{f.n_acquisitions}{idle}")
    pct = f" ({math.floor(100 * f.progress)} %)" if f.lab_estimate_s > 0 or f.status == "complete" else ""
    eta = (
        "done"
        if f.status == "complete"
        else f"rig time left {hms(f.rig_left_s)}, ETA {hms(f.eta_s)} at the pace so far"
        if f.running
        else "not running"
    )
    lines.append(
        f"lab time {hms(f.lab_done_s)} of the plan's {hms(f.lab_estimate_s)}{pct} · "
        f"wall time {hms(f.wall_elapsed_s)} · {eta}"
    )
    return lines


def point_lines(points: list[PointFlux], limit: int) -> list[str]:
    """One line a point: parameters and Φ ± std (std only with two repeats or more)."""
    lines = ["point  f (Hz)    Γ  v_max (m/s)  Φ meas.  ± std    n  (Φ measured, g/s)"]
    for p in points[-limit:] if limit > 0 else []:
        std = f"{p.flux_std_kg_s * 1e3:7.3f}" if math.isfinite(p.flux_std_kg_s) else "      –"
        drive = (
            f"{p.frequency_hz:6.4g} {p.gamma:4.3g} {p.vmax_m_s:12.3g}"
            if p.vibrated
            else f"{'–':>6} {'–':>4} {'unvibrated':>12}"
        )
        lines.append(f"{p.point:5d} {drive} {p.flux_kg_s * 1e3:8.3f} {std} {p.n_repeats:4d}")
    if len(points) > limit > 0:
        lines.insert(1, f"  ... {len(points) - limit} earlier point(s)")
    return lines


# -- the terminal -------------------------------------------------------------------------------
def render_text(frame: Frame, width: int = 100, height: int = 32, color: bool = False) -> str:
    """The whole frame as text, ``width`` × ``height`` characters at most."""
    import plotext as plt  # 0.2 s to import: only where text is drawn, not for the web's views of a frame

    width = max(60, int(width))
    height = max(HEADER_LINES + 16, int(height))
    left_w = width // 2
    right_w = width - left_w - 1
    top_h = (height - HEADER_LINES) * 11 // 20
    bottom_h = height - HEADER_LINES - top_h
    with _PLOTEXT_LOCK:
        mt = _chart(plt, _draw_mt, frame.current, left_w, top_h, color)
        flux = _chart(plt, _draw_flux, frame.points, right_w, top_h, color)
        gamma = _chart(plt, _draw_gamma, frame.current, left_w, bottom_h, color)
    table = point_lines(frame.points, bottom_h - 2)
    lines = [line[:width] for line in header_lines(frame)]
    lines += _beside(mt, flux, left_w)
    lines += _beside(gamma, ["", *table], left_w)
    return "\n".join(lines)


def _chart(plt, draw, data, width: int, height: int, color: bool) -> list[str]:
    plt.clf()
    plt.theme("clear")
    plt.plot_size(width, height)
    title = draw(plt, data)
    room = width - TITLE_MARGIN
    plt.title(title if len(title) <= room else title[: room - 3] + "...")  # plotext hides a longer one
    text = plt.build()
    if not color:
        text = plt.uncolorize(text)
    return text.rstrip("\n").split("\n")


def _beside(left: list[str], right: list[str], left_width: int) -> list[str]:
    """Two blocks of lines side by side (the left one padded to its width, colours aside)."""
    import plotext as plt  # as in render_text

    rows = []
    for i in range(max(len(left), len(right))):
        a = left[i] if i < len(left) else ""
        b = right[i] if i < len(right) else ""
        pad = left_width - len(plt.uncolorize(a))
        rows.append(a + " " * max(pad, 0) + " " + b)
    return rows


def _every(n: int) -> int:
    return max(1, math.ceil(n / MAX_DRAWN_SAMPLES))


def _draw_mt(plt, c: CurrentRepeat | None) -> str:
    if c is None or not c.t_s.size:
        return "m(t): waiting for the first samples"
    k = _every(c.t_s.size)
    plt.plot(c.t_s[::k].tolist(), (c.mass_kg[::k] * 1e3).tolist(), marker="braille", label="m")
    if c.fit is not None:
        f = c.fit
        ts = [f.t_start_s, f.t_end_s]
        plt.plot(ts, [(f.intercept_kg + f.flux_kg_s * t) * 1e3 for t in ts], marker="dot", label="fit")
        what = f"fit t>{c.transient_s:g} s: Φ {f.flux_kg_s * 1e3:.3f}±{f.stderr_kg_s * 1e3:.1g} g/s"
    else:
        what = c.fit_note
    if c.transient_s > 0 and c.t_s[-1] > c.transient_s:
        plt.vline(c.transient_s)
    plt.xlabel("t (s)")
    plt.ylabel("m (g)")
    return f"{c.stem} {what}"


def _draw_flux(plt, points: list[PointFlux]) -> str:
    if not points:
        return "Φ(v_max): no point finished yet"
    vib = [p for p in points if p.vibrated]
    ref = [p for p in points if not p.vibrated]
    lows, highs = [], []
    for group, marker, label in ((vib, "●", "vibrated"), (ref, "x", "unvibrated (v_max 0)")):
        if not group:
            continue
        x = [p.vmax_m_s if p.vibrated else 0.0 for p in group]
        y = [p.flux_kg_s * 1e3 for p in group]
        err = [p.flux_std_kg_s * 1e3 if math.isfinite(p.flux_std_kg_s) else 0.0 for p in group]
        plt.error(x, y, yerr=err)
        plt.scatter(x, y, marker=marker, label=label)
        lows += [a - e for a, e in zip(y, err)]
        highs += [a + e for a, e in zip(y, err)]
    lo, hi = min(lows), max(highs)
    margin = 0.1 * (hi - lo) if hi > lo else max(0.05 * abs(hi), 1e-3)
    plt.ylim(lo - margin, hi + margin)
    plt.xlabel("v_max (m/s)")
    plt.ylabel("Φ measured (g/s)")
    return "Φ measured of each point ± std of its repeats"


def _draw_gamma(plt, c: CurrentRepeat | None) -> str:
    if c is None or not c.t_s.size:
        return "Γ: waiting for the first samples"
    if not c.vibrated:
        return f"Γ: {c.stem} is unvibrated (shaker off)"
    k = _every(c.t_s.size)
    t = c.t_s[::k].tolist()
    plt.plot(t, c.gamma_a[::k].tolist(), marker="braille", label="Γ sensor a")
    plt.plot(t, c.gamma_b[::k].tolist(), marker="braille", label="Γ sensor b")
    plt.hline(c.gamma)
    plt.xlabel("t (s)")
    return f"Γ set {c.gamma:g} at {c.frequency_hz:.4g} Hz · now a {c.gamma_a[-1]:.3f}, b {c.gamma_b[-1]:.3f}"


# -- a matplotlib window ------------------------------------------------------------------------
def draw_figure(frame: Frame, fig) -> None:
    """The frame on a matplotlib figure (cleared first): m(t) with its fit, Φ(v_max), Γ(t)."""
    fig.clf()
    ax_mt, ax_flux, ax_gamma = fig.add_subplot(2, 2, 1), fig.add_subplot(2, 2, 2), fig.add_subplot(2, 1, 2)
    fig.suptitle("\n".join(header_lines(frame)), fontsize=8, ha="left", x=0.02)
    c = frame.current
    if c is not None and c.t_s.size:
        ax_mt.plot(c.t_s, c.mass_kg * 1e3, lw=0.8, label="m")
        if c.fit is not None:
            ts = np.array([c.fit.t_start_s, c.fit.t_end_s])
            ax_mt.plot(
                ts,
                (c.fit.intercept_kg + c.fit.flux_kg_s * ts) * 1e3,
                "--",
                label=f"fit Φ = {c.fit.flux_kg_s * 1e3:.3f} g/s",
            )
        ax_mt.axvline(c.transient_s, color="0.6", lw=0.6)
        ax_mt.legend(loc="upper left", fontsize=7)
        if c.vibrated:
            ax_gamma.plot(c.t_s, c.gamma_a, label="sensor a")
            ax_gamma.plot(c.t_s, c.gamma_b, label="sensor b")
            ax_gamma.axhline(c.gamma, color="0.6", lw=0.6)
            ax_gamma.legend(loc="lower right", fontsize=7)
        ax_mt.set_title(c.stem, fontsize=8)
    for group, fmt, label in (
        ([p for p in frame.points if p.vibrated], "o", "vibrated"),
        ([p for p in frame.points if not p.vibrated], "x", "unvibrated"),
    ):
        if group:
            ax_flux.errorbar(
                [p.vmax_m_s if p.vibrated else 0.0 for p in group],
                [p.flux_kg_s * 1e3 for p in group],
                yerr=[p.flux_std_kg_s * 1e3 if math.isfinite(p.flux_std_kg_s) else 0.0 for p in group],
                fmt=fmt,
                capsize=3,
                label=label,
            )
    if frame.points:
        ax_flux.legend(fontsize=7)
    ax_mt.set(xlabel="t (s)", ylabel="m (g)")
    ax_flux.set(xlabel="v_max (m/s)", ylabel="Φ measured (g/s)")
    ax_gamma.set(xlabel="t (s)", ylabel="Γ")
    fig.tight_layout(rect=(0, 0, 1, 0.88))
