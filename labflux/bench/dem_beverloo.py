"""``labflux bench dem beverloo`` and ``calibrate``: the DEM's unvibrated flux against Beverloo.

``beverloo SCENES``: one grain material through several holes; fits Φ0 = C ρ_B g^½ d^{5/2}
(D/d − k)^n with n free and with n = 5/2 (``labflux.analysis.fits.fit_beverloo``, the fit the
analysis uses on measured runs), prints the table and saves a PNG.

``calibrate SCENES``: one hole, grains that differ in friction only; prints Φ0 against
Beverloo's law with the paper's C and k at each scene's own bulk density, and the friction
where the two meet, interpolated (or the nearest scene, if none brackets it).

Both read a scene's result from the DEM result cache (by scene hash, as ``labflux simulate``
and the DEM flux model store it) and simulate only the scenes that are not there.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pandas as pd

from labflux import physics
from labflux.analysis.fits import fit_beverloo
from labflux.errors import UserError
from labflux.sim.dem.cache import load_cached_result, result_dict, store_result
from labflux.sim.dem.progress import SceneProgressLine
from labflux.sim.dem.runner import run_scene
from labflux.sim.dem.scene import load_scene


def _results(paths: list[str], threads: int | None, recompute: bool, quiet: bool):
    scenes = [load_scene(p) for p in paths]  # every file is checked before anything runs
    out = []
    for path, scene in zip(paths, scenes):
        res = None if recompute else load_cached_result(scene)
        if res is None:
            emit = (lambda s: None) if quiet else (lambda s: print(f"  {s}", file=sys.stderr))
            emit(f"{path}: not in the result cache, simulating")
            line = SceneProgressLine(scene, emit)
            r = run_scene(scene, threads=threads, progress=line, settle_progress=line.settle)
            res = result_dict(r)
            store_result(scene, res)
        out.append((path, scene, res))
    return out


def _points(rows) -> pd.DataFrame:
    recs = []
    for path, scene, res in rows:
        if res.get("clogged_at_s") is not None:
            raise UserError(
                f"{path}: the hole clogged at t = {res['clogged_at_s']:.3f} s in the DEM (no steady flow); "
                f"leave it out of the fit, or use a larger hole"
            )
        if res["grains_counted"] <= 0:
            raise UserError(f"{path}: no grains flowed (a clogged or closed hole); it cannot enter a Beverloo fit")
        recs.append(
            {
                "scene": scene.name,
                "hole_diameter_m": scene.container.hole_diameter_mm * 1e-3,
                "grain_diameter_m": scene.d_m,
                "bulk_density_kg_m3": res["packing_fraction_settled"] * scene.grains.density_kg_m3,
                "flux_kg_s": res["flux_kg_s"],
                "flux_sem_kg_s": res["flux_err_kg_s"],
                "flux_std_kg_s": math.nan,
                "n_repeats": 1,
                "vibrated": res.get("vibration") is not None,
                "grains_counted": res["grains_counted"],
                "wall_s": res["wall_s"],
                "friction": scene.grains.friction,
            }
        )
    return pd.DataFrame(recs).sort_values("hole_diameter_m").reset_index(drop=True)


def _same_grains(rows, but: set[str] | frozenset[str] = frozenset()) -> None:
    first = rows[0][1].grains.model_dump(exclude=set(but))
    for path, scene, _ in rows[1:]:
        if scene.grains.model_dump(exclude=set(but)) != first:
            raise UserError(
                f"{path}: its [grains] differ from {rows[0][0]}'s; "
                f"a Beverloo fit needs one material{' (friction may differ)' if but else ''}"
            )


def beverloo(args) -> int:
    rows = _results(args.scenes, args.threads, args.recompute, args.json)
    _same_grains(rows)
    pts = _points(rows)
    if pts["vibrated"].any():
        raise UserError("bench dem beverloo takes unvibrated scenes only ([vibration] absent)")
    free = fit_beverloo(pts, free_exponent=True)
    fixed = fit_beverloo(pts)
    d = float(pts["grain_diameter_m"].iloc[0])
    paper = physics.beverloo_flux_kg_s(pts["hole_diameter_m"], pts["grain_diameter_m"], pts["bulk_density_kg_m3"])
    pts["beverloo_paper_kg_s"] = np.asarray(paper)
    summary = {
        "grain_diameter_m": d,
        "holes": [
            {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in r.items()}
            for r in pts.to_dict("records")
        ],
        "free_exponent": {
            "C": free.c.as_json(),
            "k": free.k.as_json(),
            "n": free.n.as_json(),
            "chi2_red": free.chi2_red,
            "dof": free.dof,
        },
        "exponent_5_2": {"C": fixed.c.as_json(), "k": fixed.k.as_json(), "chi2_red": fixed.chi2_red, "dof": fixed.dof},
    }
    if args.out:
        _figure(pts, free, fixed, args.out)
        summary["figure"] = args.out
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"Beverloo on the DEM: d = {d * 1e3:g} mm, {len(pts)} holes, friction {pts['friction'].iloc[0]:g}")
    print(
        f"{'D mm':>6} {'D/d':>6} {'Phi0 g/s':>9} {'+-':>6} {'grains':>7} {'paper g/s':>10} {'ratio':>6} {'wall s':>7}"
    )
    for r in pts.itertuples():
        print(
            f"{r.hole_diameter_m * 1e3:6.2f} {r.hole_diameter_m / d:6.2f} {r.flux_kg_s * 1e3:9.3f} "
            f"{r.flux_sem_kg_s * 1e3:6.3f} {r.grains_counted:7d} {r.beverloo_paper_kg_s * 1e3:10.3f} "
            f"{r.flux_kg_s / r.beverloo_paper_kg_s:6.3f} {r.wall_s:7.0f}"
        )
    print("(paper: C = 0.54, k = 1.3, n = 5/2, at each scene's own settled bulk density)")
    print(
        f"exponent free: n = {free.n.value:.2f} +- {free.n.stderr:.2f}, C = {free.c.value:.3f} +- {free.c.stderr:.3f}, "
        f"k = {free.k.value:.2f} +- {free.k.stderr:.2f}, chi2/dof = {free.chi2_red:.2f} ({free.dof} dof)"
    )
    print(
        f"n = 5/2:       C = {fixed.c.value:.3f} +- {fixed.c.stderr:.3f}, k = {fixed.k.value:.2f} +- {fixed.k.stderr:.2f}, "
        f"chi2/dof = {fixed.chi2_red:.2f} ({fixed.dof} dof)"
    )
    if args.out:
        print(f"figure: {args.out}")
    return 0


def calibrate(args) -> int:
    rows = _results(args.scenes, args.threads, args.recompute, args.json)
    _same_grains(rows, but={"friction"})
    holes = {s.container.hole_diameter_mm for _, s, _ in rows}
    if len(holes) != 1:
        raise UserError(
            f"bench dem calibrate compares frictions through one hole; the scenes have holes {sorted(holes)} mm"
        )
    pts = _points(rows).sort_values("friction").reset_index(drop=True)
    paper = np.asarray(
        physics.beverloo_flux_kg_s(pts["hole_diameter_m"], pts["grain_diameter_m"], pts["bulk_density_kg_m3"])
    )
    ratio = pts["flux_kg_s"].to_numpy() / paper
    ratio_err = pts["flux_sem_kg_s"].to_numpy() / paper
    mu = pts["friction"].to_numpy()
    best, best_err, how = _meeting_friction(mu, ratio, ratio_err)
    out = {
        "hole_diameter_m": float(pts["hole_diameter_m"].iloc[0]),
        "grain_diameter_m": float(pts["grain_diameter_m"].iloc[0]),
        "friction": mu.tolist(),
        "flux_kg_s": pts["flux_kg_s"].tolist(),
        "flux_err_kg_s": pts["flux_sem_kg_s"].tolist(),
        "ratio_to_paper": ratio.tolist(),
        "ratio_err": ratio_err.tolist(),
        "calibrated_friction": best,
        "calibrated_friction_err": best_err,
        "how": how,
    }
    if args.json:
        print(json.dumps(out))
        return 0
    d = pts["grain_diameter_m"].iloc[0]
    print(f"Friction calibration on the unvibrated flux: d = {d * 1e3:g} mm, D = {out['hole_diameter_m'] * 1e3:g} mm")
    print(f"{'mu':>5} {'Phi0 g/s':>9} {'+-':>6} {'rho_B':>6} {'paper g/s':>10} {'Phi0/paper':>10}")
    for m, r, p, q, e in zip(mu, pts.itertuples(), paper, ratio, ratio_err):
        print(
            f"{m:5.2f} {r.flux_kg_s * 1e3:9.3f} {r.flux_sem_kg_s * 1e3:6.3f} {r.bulk_density_kg_m3:6.0f} "
            f"{p * 1e3:10.3f} {q:6.3f} +- {e:.3f}"
        )
    err = f" +- {best_err:.3f}" if math.isfinite(best_err) else ""
    print(f"calibrated friction: {best:.3f}{err} ({how})")
    return 0


def _meeting_friction(mu: np.ndarray, ratio: np.ndarray, ratio_err: np.ndarray) -> tuple[float, float, str]:
    """The friction where Φ0/paper crosses 1, linearly between the scenes that bracket it, with
    its error from the two ratios' errors (NaN for the nearest-scene fallback)."""
    for i in range(len(mu) - 1):
        a, b = ratio[i] - 1.0, ratio[i + 1] - 1.0
        if a == 0:
            return float(mu[i]), math.nan, "Phi0 equals the paper's law there"
        if a * b < 0:
            span = mu[i + 1] - mu[i]
            best = mu[i] + span * a / (a - b)
            # ∂μ*/∂a = −Δμ b/(a − b)², ∂μ*/∂b = Δμ a/(a − b)²
            err = abs(span) / (a - b) ** 2 * math.hypot(b * ratio_err[i], a * ratio_err[i + 1])
            return float(best), float(err), "interpolated between the scenes that bracket 1"
    i = int(np.argmin(np.abs(ratio - 1.0)))
    return float(mu[i]), math.nan, "no scene pair brackets the paper's law: the nearest scene"


def _figure(pts, free, fixed, path: str) -> None:
    import matplotlib  # heavy, and set to Agg here: only when the figure is asked for

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"), as above

    d = float(pts["grain_diameter_m"].iloc[0])
    rho = float(pts["bulk_density_kg_m3"].mean())
    D = pts["hole_diameter_m"].to_numpy()
    grid = np.linspace(max(D.min() * 0.85, 1.4 * d), D.max() * 1.1, 200)
    fig, (ax, axr) = plt.subplots(1, 2, figsize=(10, 4.2))
    ax.errorbar(
        D * 1e3, pts["flux_kg_s"] * 1e3, yerr=pts["flux_sem_kg_s"] * 1e3, fmt="o", color="k", capsize=3, label="DEM"
    )
    ax.plot(
        grid * 1e3,
        np.array([free.phi0(x, d, rho).value for x in grid]) * 1e3,
        "-",
        color="C0",
        label=f"fit, n free: n = {free.n.value:.2f} ± {free.n.stderr:.2f}, k = {free.k.value:.2f}",
    )
    ax.plot(
        grid * 1e3,
        np.array([fixed.phi0(x, d, rho).value for x in grid]) * 1e3,
        "--",
        color="C1",
        label=f"fit, n = 5/2: C = {fixed.c.value:.3f}, k = {fixed.k.value:.2f}",
    )
    ax.plot(
        grid * 1e3, physics.beverloo_flux_kg_s(grid, d, rho) * 1e3, ":", color="C2", label="paper: C = 0.54, k = 1.3"
    )
    ax.set_xlabel("hole diameter D (mm)")
    ax.set_ylabel("Φ0 (g/s)")
    ax.set_title(f"DEM, d = {d * 1e3:g} mm: unvibrated flux")
    ax.legend(fontsize=8)
    fit = np.array([fixed.phi0(x, d, rho).value for x in D])
    axr.errorbar(D / d, pts["flux_kg_s"] / fit - 1.0, yerr=pts["flux_sem_kg_s"] / fit, fmt="o", color="C1", capsize=3)
    axr.axhline(0.0, color="0.5", lw=0.8)
    axr.set_xlabel("D / d")
    axr.set_ylabel("Φ0 / fit(n = 5/2) − 1")
    axr.set_title("residuals of the 5/2 law")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
