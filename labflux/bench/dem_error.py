"""Φ0's error against a converged reference, as a function of dt, domain width and time.

Scene: 3 mm grains through a 15 mm hole (D/d = 5), E = 5e7 Pa, μ = 0.5, e = 0.9. Each
(box, dt) pair is one run of the longest duration; shorter simulated times are prefixes of that
run (same transient rule), with the flow cost prorated. The reference is the widest box at the
smallest dt and the longest time; its own statistical error is quoted beside it.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from labflux import physics
from labflux.sim.dem.runner import run_scene, settled_engine
from labflux.sim.dem.scene import parse_scene
from labflux.sim.dem.steady_flux import steady_flux


def _scene(box_mm: float, dt_s: float, duration: float, hole_mm: float = 15.0, d_mm: float = 3.0):
    h = 60.0
    return parse_scene(
        {
            "name": f"error-box{box_mm:g}-dt{dt_s:.2g}",
            "grains": {"diameter_mm": d_mm, "youngs_modulus_pa": 5e7, "restitution": 0.9, "friction": 0.5},
            "container": {
                "box_x_mm": box_mm,
                "box_y_mm": box_mm,
                "hole_diameter_mm": hole_mm,
                "sink_depth_mm": 3 * d_mm,
                "insert_low_mm": h + 2 * d_mm,
                "insert_high_mm": h + 6 * d_mm,
            },
            "fill": {
                "method": "random",
                "z_low_mm": 1.0,
                "z_high_mm": 2 * h,
                "count": int(0.6 * box_mm * box_mm * h / (math.pi / 6 * d_mm**3)),
            },
            "run": {"dt_s": dt_s, "settle_s": 0.2, "duration_s": duration},
        }
    )


def run(args) -> int:
    if args.quick:
        boxes, dts, times = [30.0, 45.0], [1.0e-5, 0.5e-5], [0.25, 0.5, 1.0]
    else:
        boxes, dts, times = [30.0, 45.0, 60.0], [1.0e-5, 0.5e-5], [0.25, 0.5, 1.0, 2.0]

    beds = Path(tempfile.mkdtemp(prefix="labflux-dem-error-"))  # a fresh bed cache: the settles are timed
    say = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    m = physics.grain_mass_kg(3e-3)
    rows = []
    for box in boxes:
        for dt in dts:
            sc = _scene(box, dt, max(times))
            t0 = time.perf_counter()
            settled_engine(sc, args.threads, dt, use_cache=True, cache_dir=beds)
            t1 = time.perf_counter()
            res = run_scene(sc, threads=args.threads, use_cache=True, dt_s=dt, keep_engine=True, cache_dir=beds)
            flow_wall = res.wall_s
            eng = res.engine  # type: ignore[attr-defined]  # run_scene(keep_engine=True)
            times_s, _ = eng.counted()
            counts = np.asarray(eng.counter.counts, float)
            bin_s = 0.01
            for T in times:
                est = steady_flux(times_s, counts, 0.0, T, bin_s)
                rows.append(
                    dict(
                        box_mm=box,
                        dt_s=dt,
                        sim_s=T,
                        n_grains=res.n_grains,
                        flux_g_s=est.rate_per_s * m * 1e3,
                        err_g_s=est.stderr_per_s * m * 1e3,
                        run_s=(t1 - t0) + flow_wall * T / max(times),
                    )
                )
            say(
                f"  box {box:g} mm, dt {dt:.2g} s: {res.n_grains} grains, Phi({max(times)} s) = "
                f"{rows[-1]['flux_g_s']:.2f} +- {rows[-1]['err_g_s']:.2f} g/s, {t1 - t0 + flow_wall:.0f} s wall"
            )
    ref = [r for r in rows if r["box_mm"] == max(boxes) and r["dt_s"] == min(dts) and r["sim_s"] == max(times)][0]
    for r in rows:
        r["error_vs_ref"] = (r["flux_g_s"] - ref["flux_g_s"]) / ref["flux_g_s"]
        r["stat_rel"] = r["err_g_s"] / r["flux_g_s"] if r["flux_g_s"] > 0 else math.inf
    if args.json:
        print(json.dumps(dict(reference=ref, rows=rows)))
    else:
        print(
            f"\nreference: box {ref['box_mm']:g} mm, dt {ref['dt_s']:.2g} s, {ref['sim_s']} s: "
            f"{ref['flux_g_s']:.2f} +- {ref['err_g_s']:.2f} g/s"
        )
        print(
            f"{'box mm':>6} {'dt s':>8} {'sim s':>6} {'grains':>7} {'Phi g/s':>8} {'+-':>6} {'err vs ref':>10} {'stat':>6} {'run s':>7}"
        )
        for r in rows:
            print(
                f"{r['box_mm']:>6g} {r['dt_s']:>8.2g} {r['sim_s']:>6g} {r['n_grains']:>7d} {r['flux_g_s']:>8.2f} "
                f"{r['err_g_s']:>6.2f} {100 * r['error_vs_ref']:>9.1f}% {100 * r['stat_rel']:>5.1f}% {r['run_s']:>7.0f}"
            )
    _plot(rows, ref, args.out)
    say(f"saved {args.out}")
    return 0


def _plot(rows, ref, out):
    import matplotlib  # heavy, and set to Agg here: only when the figure is asked for

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"), as above

    fig, ax = plt.subplots(figsize=(6, 4.2))
    keys = sorted({(r["box_mm"], r["dt_s"]) for r in rows})
    for box, dt in keys:
        rr = [r for r in rows if r["box_mm"] == box and r["dt_s"] == dt]
        ax.errorbar(
            [r["run_s"] for r in rr],
            [100 * abs(r["error_vs_ref"]) for r in rr],
            yerr=[100 * r["stat_rel"] for r in rr],
            marker="o",
            capsize=3,
            label=f"box {box:g} mm, dt {dt:.2g} s",
        )
    ax.set_xscale("log")
    ax.set_xlabel("run time [s wall]")
    ax.set_ylabel("|Φ0 − Φ0,ref| / Φ0,ref [%]  (bars: statistical)")
    ax.set_title(f"DEM Φ0 error, d = 3 mm, D = 15 mm (ref {ref['flux_g_s']:.1f} g/s)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
