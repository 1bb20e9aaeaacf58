"""``labflux bench dem alpha``: the paper's dilation parameter α from the DEM, nothing tuned.

One unvibrated scene (the reference Φ0) and vibrated scenes of the same grains through the same
hole (default: the paper's beads, ``paper_beads/calibration_d0.91_mu0.15_D6.4.toml`` and
``paper_beads/vibrated_d0.91_mu0.15_D6.4_v*.toml``) are computed on Dask
(``labflux.sim.dem.executor.run_sweep``: only the scenes missing from the result cache), and
Φ/Φ0 is fitted with the paper's law (1 + v_max²/(α g d))^-3 by the fit measured runs get
(``labflux.analysis.fits``: ``normalize`` and ``fit_alpha``, Φ0's error carried as a
systematic), on the paper's cut (Γ ≥ 2, v_max ≤ 0.3 m/s) and on every point. α is compared
with the paper's α(d) = (23.4 ± 1.0 per mm) × d, and the cost of the scenes is given in
core-hours (each scene's wall time × its threads, its settle included when it settled).
"""

from __future__ import annotations

import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from labflux import physics
from labflux.analysis.fits import DEFAULT_GAMMA_MIN, DEFAULT_VMAX_MAX_M_S, cut_text, fit_alpha
from labflux.analysis.fits.lsq import json_number
from labflux.analysis.fits.reference import normalize
from labflux.analysis.runs import setup_keys
from labflux.errors import UserError
from labflux.shipped import scenes_dir
from labflux.sim.dem.cache import load_cached_result, results_dir
from labflux.sim.dem.executor import PARTICLE_STEPS_PER_CORE_S, ExecutorOptions, Sweep, load_options, run_sweep
from labflux.sim.dem.scene import Scene, load_scene

#: The shipped set: the calibrated paper beads' unvibrated scene and its vibrated copies.
REFERENCE_SCENE = "paper_beads/calibration_d0.91_mu0.15_D6.4.toml"
VIBRATED_GLOB = "paper_beads/vibrated_d0.91_mu0.15_D6.4_v*.toml"


def default_scenes() -> list[Path]:
    """The shipped scenes: the reference first, then the vibrated ones by v_max."""
    vib = sorted(scenes_dir().glob(VIBRATED_GLOB), key=lambda p: float(re.sub(r".*_v", "", p.stem)))
    return [scenes_dir() / REFERENCE_SCENE, *vib]


@dataclass
class SceneRow:
    """One scene of the set: where it came from, and its result (None: missing or failed)."""

    label: str
    scene: Scene
    result: dict | None = None
    error: str | None = None
    cached: bool = False

    @property
    def vibrated(self) -> bool:
        return self.scene.vibration is not None


def check_set(rows: list[SceneRow]) -> SceneRow:
    """One unvibrated scene, the rest vibrated, all of one material through one hole in one box;
    returns the unvibrated one (every problem one line)."""
    ref = [r for r in rows if not r.vibrated]
    if len(ref) != 1:
        names = ", ".join(r.label for r in ref) or "none"
        raise UserError(
            f"bench dem alpha needs exactly one unvibrated scene (its Phi0 is the reference); got {len(ref)}: {names}"
        )
    if len(rows) < 2:
        raise UserError("bench dem alpha needs vibrated scenes beside the unvibrated one")
    first = ref[0]
    for r in rows:
        for part in ("grains", "container"):
            if getattr(r.scene, part).model_dump() != getattr(first.scene, part).model_dump():
                raise UserError(
                    f"{r.label}: its [{part}] differs from {first.label}'s; Phi/Phi0 needs the same grains "
                    f"through the same hole"
                )
    return first


def points_table(rows: list[SceneRow]) -> pd.DataFrame:
    """The scenes with a result, as the points table the analysis fits take (one point a scene,
    its σ the DEM's own error of the steady flux)."""
    recs = []
    for r in rows:
        res = r.result
        if res is None:
            continue
        if res.get("clogged_at_s") is not None:
            raise UserError(
                f"{r.label}: the hole clogged at t = {res['clogged_at_s']:.3f} s in the DEM (no steady flow)"
            )
        vib = res.get("vibration") or {}
        recs.append(
            {
                "run_id": "dem",
                "scene": r.scene.name,
                "label": r.label,
                "hole_diameter_m": r.scene.container.hole_diameter_mm * 1e-3,
                "grain_diameter_m": r.scene.d_m,
                "bulk_density_kg_m3": res["packing_fraction_settled"] * r.scene.grains.density_kg_m3,
                "vibrated": r.vibrated,
                "gamma": float(vib.get("gamma", 0.0)),
                "vmax_m_s": float(vib.get("vmax_m_s", 0.0)),
                "frequency_hz": float(vib.get("frequency_hz", 0.0)),
                "amplitude_m": float(vib.get("amplitude_m", 0.0)),
                "flux_kg_s": float(res["flux_kg_s"]),
                "flux_sem_kg_s": float(res["flux_err_kg_s"]),
                "flux_std_kg_s": math.nan,
                "n_repeats": 1,
                "grains_counted": int(res["grains_counted"]),
                "transient_s": float(res.get("transient_s", math.nan)),
                "flow_s": float(res.get("flow_s", math.nan)),
                "wall_s": float(res.get("wall_s", math.nan)),
                "core_h": float(res.get("wall_s", math.nan)) * int(res.get("threads", 1)) / 3600.0,
                "particle_steps": _particle_steps(r.scene, res),
                "cached": r.cached,
            }
        )
    cols = ["run_id", "scene", "label", "hole_diameter_m", "grain_diameter_m", "vibrated", "vmax_m_s"]
    pts = pd.DataFrame(recs, columns=cols if not recs else None)
    if pts.empty:
        return pts
    pts["setup_key"] = setup_keys(pts)
    return pts.sort_values(["vibrated", "vmax_m_s"]).reset_index(drop=True)


def _particle_steps(scene: Scene, res: dict) -> float:
    """The work a result did: its flow's steps × grains, and its settle's when it settled its
    own bed (a bed from the cache cost it nothing)."""
    n = float(res.get("n_grains", scene.fill.count or 0))
    steps = float(res.get("steps", 0))
    if float(res.get("settle_wall_s", 0.0)) > 0:
        steps += round(scene.run.settle_s / scene.base_dt())
    return steps * n


def paper_alpha(grain_diameter_m: float) -> tuple[float, float]:
    """The paper's α(d) and its error: the slope 23.4 ± 1.0 per mm times d."""
    alpha = float(physics.alpha_for_grain(grain_diameter_m))
    err = float(physics.alpha_for_grain(grain_diameter_m, physics.ALPHA_SLOPE_STDERR_PER_MM))
    return alpha, err


def fit_report(pts: pd.DataFrame, vmax_max: float | None = DEFAULT_VMAX_MAX_M_S) -> dict:
    """Φ/Φ0 of every vibrated point and α fitted on the cut (``vmax_max``; None: every point)
    and on every point, each against the paper's α(d). A fit the points cannot make is given
    by its reason (``refused``), not raised: the table stands without it."""
    if pts.empty or not (~pts["vibrated"]).any():
        raise UserError("bench dem alpha: the unvibrated scene (the reference Phi0) has no result yet")
    norm = normalize(pts)
    d = float(pts["grain_diameter_m"].iloc[0])
    a_paper, a_paper_err = paper_alpha(d)
    fits = {}
    cuts = {"cut": vmax_max, "all": None} if vmax_max is not None else {"all": None}
    for name, vcut in cuts.items():
        try:
            found, refused = fit_alpha(norm, gamma_min=DEFAULT_GAMMA_MIN, vmax_max=vcut)
        except UserError as exc:
            fits[name] = {"cut": cut_text(DEFAULT_GAMMA_MIN, vcut), "refused": str(exc)}
            continue
        f = found[0]
        diff = f.alpha.value - a_paper
        diff_err = math.hypot(f.alpha.stderr, a_paper_err)
        fits[name] = {
            "cut": cut_text(DEFAULT_GAMMA_MIN, vcut),
            **f.as_json(),
            "used_vmax_m_s": sorted(float(v) for v in norm.loc[f.used, "vmax_m_s"]),
            "minus_paper": diff,
            "minus_paper_err": diff_err,
            "minus_paper_sigma": diff / diff_err if diff_err > 0 else math.nan,
            "ratio_to_paper": f.alpha.value / a_paper,
        }
    vib = norm[norm["vibrated"]]
    best = fits.get("cut", fits["all"])
    alpha_dem = best.get("value")
    table = []
    for r in vib.itertuples():
        table.append(
            {
                "scene": r.scene,
                "vmax_m_s": r.vmax_m_s,
                "gamma": r.gamma,
                "frequency_hz": r.frequency_hz,
                "amplitude_m": r.amplitude_m,
                "flux_kg_s": r.flux_kg_s,
                "flux_err_kg_s": r.flux_sem_kg_s,
                "ratio": r.ratio,
                "ratio_err": float(np.hypot(r.ratio_sem, r.ratio * r.phi0_rel_err)),
                "law_fitted": float(physics.dilation_flux_ratio(r.vmax_m_s, alpha_dem, d)) if alpha_dem else None,
                "law_paper": float(physics.dilation_flux_ratio(r.vmax_m_s, a_paper, d)),
                "in_cut": vmax_max is None or r.vmax_m_s <= vmax_max + 1e-9,
                "grains_counted": r.grains_counted,
                "transient_s": r.transient_s,
                "flow_s": r.flow_s,
                "wall_s": r.wall_s,
            }
        )
    ref = pts[~pts["vibrated"]].iloc[0]
    return {
        "grain_diameter_m": d,
        "hole_diameter_m": float(ref["hole_diameter_m"]),
        "phi0": {
            "scene": ref["scene"],
            "flux_kg_s": float(ref["flux_kg_s"]),
            "flux_err_kg_s": float(ref["flux_sem_kg_s"]),
        },
        "alpha_paper": a_paper,
        "alpha_paper_err": a_paper_err,
        "points": table,
        "fits": fits,
        "cost": {
            "scenes": int(len(pts)),
            "core_h": float(pts["core_h"].sum()),
            "core_h_now": float(pts.loc[~pts["cached"], "core_h"].sum()),
            "wall_s_longest": float(pts["wall_s"].max()),
            "particle_steps": float(pts["particle_steps"].sum()),
            "core_h_quiet": float(pts["particle_steps"].sum()) / PARTICLE_STEPS_PER_CORE_S / 3600.0,
            "particle_steps_per_core_s": PARTICLE_STEPS_PER_CORE_S,
        },
    }


def format_report(rep: dict, friction: float, missing: list[str]) -> str:
    """The report for people (ASCII, as the other DEM benches print)."""
    d_mm = rep["grain_diameter_m"] * 1e3
    p0 = rep["phi0"]
    lines = [
        f"The paper's alpha from the DEM: d = {d_mm:g} mm, D = {rep['hole_diameter_m'] * 1e3:g} mm, "
        f"friction {friction:g} (nothing tuned)",
        f"Phi0 = {p0['flux_kg_s'] * 1e3:.3f} +- {p0['flux_err_kg_s'] * 1e3:.3f} g/s ({p0['scene']}, unvibrated)",
        f"{'vmax m/s':>8} {'Gamma':>5} {'f Hz':>6} {'A mm':>6} {'Phi g/s':>8} {'+-':>6} {'Phi/Phi0':>8} {'+-':>6} "
        f"{'fit':>6} {'paper':>6} {'grains':>6} {'flow s':>6} {'wall s':>6}",
    ]
    for p in rep["points"]:
        fitted = f"{p['law_fitted']:6.3f}" if p["law_fitted"] is not None else f"{'-':>6}"
        lines.append(
            f"{p['vmax_m_s']:8.2f} {p['gamma']:5.2f} {p['frequency_hz']:6.2f} {p['amplitude_m'] * 1e3:6.3f} "
            f"{p['flux_kg_s'] * 1e3:8.3f} {p['flux_err_kg_s'] * 1e3:6.3f} {p['ratio']:8.3f} {p['ratio_err']:6.3f} "
            f"{fitted} {p['law_paper']:6.3f} {p['grains_counted']:6d} {p['flow_s']:6.2f} {p['wall_s']:6.0f}"
            + ("" if p["in_cut"] else "  (outside the cut)")
        )
    lines.append(
        f"(fit: (1 + v^2/(alpha g d))^-3 at the alpha fitted on the cut; paper: the same law at alpha = "
        f"{rep['alpha_paper']:.2f}; +- of Phi/Phi0 includes Phi0's error)"
    )
    for name, title in (("cut", "paper's cut"), ("all", "every point")):
        f = rep["fits"].get(name)
        if f is None:
            continue
        if "refused" in f:
            lines.append(f"alpha, {title} ({f['cut']}): {f['refused']}")
            continue
        lines.append(
            f"alpha, {title} ({f['cut']}, {f['n_points']} points): {f['value']:.2f} +- {f['stderr']:.2f} "
            f"(statistical {f['stderr_stat']:.2f}, Phi0 {f['stderr_phi0']:.2f}), chi2/dof = {f['chi2_red']:.2f} "
            f"({f['dof']} dof)"
        )
        lines.append(
            f"  against the paper's {rep['alpha_paper']:.2f} +- {rep['alpha_paper_err']:.2f}: "
            f"{f['minus_paper']:+.2f} +- {f['minus_paper_err']:.2f} ({100 * (f['ratio_to_paper'] - 1):+.0f} %, "
            f"{f['minus_paper_sigma']:+.1f} sigma)"
        )
    lines.append(
        f"paper: alpha(d) = (23.4 +- 1.0 per mm) x {d_mm:g} mm = {rep['alpha_paper']:.2f} +- {rep['alpha_paper_err']:.2f}"
    )
    c = rep["cost"]
    lines.append(
        f"cost: {c['core_h']:.2f} core-hours for {c['scenes']} scenes (wall x threads where they ran, settles included "
        f"where a scene settled its bed), {c['core_h_now']:.2f} of them computed now; longest scene "
        f"{c['wall_s_longest']:.0f} s"
    )
    lines.append(
        f"      {c['particle_steps']:.3g} particle-steps: {c['core_h_quiet']:.2f} core-hours at "
        f"{c['particle_steps_per_core_s']:.1e} particle-steps/s a core (a quiet core, docs/dem.md)"
    )
    for m in missing:
        lines.append(f"not in this table: {m}")
    return "\n".join(lines)


def _gather(rows: list[SceneRow], options: ExecutorOptions | None, cache: Path | None, quiet: bool) -> None:
    """Fill each row's result: from the result cache, or computed on ``options`` (None: only
    the cache is read)."""
    where = cache or results_dir()
    if options is None:
        for r in rows:
            r.result = load_cached_result(r.scene, where)
            r.cached = r.result is not None
        return
    by_hash = {r.scene.hash(): r for r in rows}

    def status(line: str) -> None:
        if not quiet:
            print(f"  {line}", file=sys.stderr, flush=True)

    for o in run_sweep(Sweep.of((r.scene, r.label) for r in rows), options, cache, on_status=status):
        row = by_hash[o.scene_hash]
        row.result, row.error, row.cached = o.result, o.error, o.cached


def _label(path: Path) -> str:
    """A scene for people: a shipped one as ``paper_beads/NAME.toml``, another as given."""
    try:
        return str(path.resolve().relative_to(scenes_dir().resolve()))
    except ValueError:
        return str(path)


def _json_ready(x):
    """NaN and ±inf as null, numpy scalars as numbers, all the way down."""
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_ready(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return json_number(x)
    return x


def run(args) -> int:
    paths = [Path(p) for p in args.scenes] if args.scenes else default_scenes()
    rows = [SceneRow(_label(p), load_scene(p)) for p in paths]  # every file checked before anything runs
    ref = check_set(rows)
    if args.from_cache and (args.workers or args.scheduler or args.cluster):
        raise UserError("--from-cache computes nothing; leave out --workers, --scheduler and --cluster")
    options = (
        None if args.from_cache else (load_options(args.workers, args.scheduler, args.cluster) or ExecutorOptions())
    )
    vmax_max = DEFAULT_VMAX_MAX_M_S if args.vmax_max is None else args.vmax_max
    if not 0 < vmax_max <= 10:
        raise UserError(f"--vmax-max must be in (0, 10] m/s (got {vmax_max:g})")
    _gather(rows, options, Path(args.cache) if args.cache else None, args.quiet or args.json)
    missing = [
        f"{r.label}: FAILED: {r.error}" if r.error else f"{r.label}: not in the result cache (--from-cache)"
        for r in rows
        if r.result is None
    ]
    if ref.result is None:
        have = sum(r.result is not None for r in rows)
        if ref.error:  # a scene that failed is not the user's doing: exit 3, as a sweep's failed scene
            print(f"labflux: the unvibrated scene {ref.label} failed ({ref.error}); no Phi/Phi0", file=sys.stderr)
            return 3
        raise UserError(
            f"bench dem alpha: the unvibrated scene {ref.label} has no result in the result cache yet; "
            f"{have} of {len(rows)} scenes have one"
            + (" (run without --from-cache to compute the rest)" if args.from_cache else "")
        )
    rep = fit_report(points_table(rows), vmax_max)
    rep["missing"] = missing
    if args.json:
        print(json.dumps(_json_ready(rep)))
    else:
        print(format_report(rep, ref.scene.grains.friction, missing))
    failed = [r for r in rows if r.error]
    if failed:
        print(f"labflux: {len(failed)} scene(s) failed; the table has the others", file=sys.stderr)
        return 3
    return 0
