"""``labflux bench design``: the adaptive v_max design (``protocols/alpha_adaptive.toml``)
against the fixed fig3 grid, over several seeds on the simulated rig: α(0.91 mm) as
``labflux analyze`` states it, its error, and the lab hours each took."""

from __future__ import annotations

import math
import statistics
import tempfile
import time

from labflux import physics
from labflux.analysis.fits.pipeline import analyse
from labflux.analysis.runs import combined_points, load_runs
from labflux.api import run
from labflux.errors import UserError
from labflux.protocol.spec import load_protocol


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise UserError(f"--seeds: {text!r} is not a comma-separated list of integers") from None
    if not seeds or any(s < 0 for s in seeds):
        raise UserError(f"--seeds: {text!r}: give one or more seeds ≥ 0")
    return seeds


def _alpha_of(run_dir, grain_diameter_m: float) -> tuple[float, float]:
    """α and its stated error for one grain size, from the run as ``labflux analyze`` fits it."""
    fits = analyse(combined_points(load_runs([run_dir]))).alpha
    fit = next((f for f in fits if abs(f.grain_diameter_m - grain_diameter_m) < 1e-7), None)
    return (fit.alpha.value, fit.alpha.stderr) if fit else (math.nan, math.nan)


def _run(protocol: str, seed: int, out) -> tuple[dict, float]:
    t0 = time.perf_counter()
    r = run(protocol, seed=seed, out=out, progress=False)
    wall = time.perf_counter() - t0
    return r.manifest | {"path": str(r.path)}, wall


def design_bench(args) -> int:
    seeds = _seeds(args.seeds)
    spec = load_protocol(args.protocol)
    d = spec.setups[0].grain_diameter_m
    model = float(physics.alpha_for_grain(d))
    print(
        f"α(d = {d * 1e3:g} mm): the model's {model:.2f}; {args.protocol} (adaptive) against {args.grid} (fixed grid), "
        f"seeds {', '.join(map(str, seeds))}; lab hours as the planner counts them (acquisitions, settles, tares, "
        f"operator steps)"
    )
    print(
        f"{'seed':>4s}  {'design':14s} {'α':>7s} {'± stated':>9s} {'rel err':>8s} {'α/model−1':>10s} "
        f"{'points':>6s} {'acq.':>5s} {'lab h':>6s} {'wall s':>7s}"
    )
    rows: dict[str, list] = {"adaptive": [], "grid": []}
    with tempfile.TemporaryDirectory(prefix="labflux-bench-design-") as tmp:
        for seed in seeds:
            for label, protocol in (("adaptive", args.protocol), ("grid", args.grid)):
                manifest, wall = _run(protocol, seed, f"{tmp}/{label}-{seed}")
                alpha, err = _alpha_of(manifest["path"], d)
                lab_h = manifest["estimated_lab_s"] / 3600
                rows[label].append((alpha, err, lab_h))
                print(
                    f"{seed:>4d}  {label + ' ' + manifest['protocol']['name'][:5]:14s} {alpha:7.3f} {err:9.3f} "
                    f"{err / alpha * 100:7.2f}% {(alpha / model - 1) * 100:+9.2f}% {manifest['n_points']:>6d} "
                    f"{manifest['n_acquisitions']:>5d} {lab_h:6.2f} {wall:7.1f}",
                    flush=True,
                )
    print()
    for label, got in rows.items():
        alpha = statistics.mean(a for a, _, _ in got)
        rel = statistics.mean(e / a for a, e, _ in got)
        hours = statistics.mean(h for _, _, h in got)
        print(
            f"{label:9s} mean over {len(got)} seeds: α = {alpha:.3f} ({(alpha / model - 1) * 100:+.2f} % from the model), "
            f"stated error {rel * 100:.2f} %, {hours:.2f} lab hours"
        )
    ha = statistics.mean(h for _, _, h in rows["adaptive"])
    hg = statistics.mean(h for _, _, h in rows["grid"])
    print(f"adaptive / grid lab hours: {ha / hg:.3f}")
    return 0
