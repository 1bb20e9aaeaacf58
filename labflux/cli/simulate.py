"""``labflux simulate SCENE...``: run DEM scenes and print Φ ± error, grains, cost.

One scene runs in this process on the free cores (``--threads``; ``threads.choose_threads``),
with progress, its first line saying how many and why; several scenes, or
``--workers``/``--scheduler``/``--cluster``, run on Dask (``executor``), a scene a worker.
Either way a scene whose result is in the result cache (by scene hash and engine version:
``cache.load_cached_result``, in ``--cache`` or ``~/.cache/labflux/dem/results``) is not
computed again; ``--no-cache`` computes it again from a fresh bed, and snapshots asked for with
``--out`` are computed too (a cached result has none).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from labflux.cli import options
from labflux.errors import UserError
from labflux.sim.dem.cache import load_cached_result, result_dict, result_path, store_result
from labflux.sim.dem.executor import ExecutorOptions, Sweep, load_options, run_sweep
from labflux.sim.dem.scene import load_scene
from labflux.sim.dem.threads import choose_threads


def configure(p) -> None:
    p.add_argument(
        "scenes",
        nargs="+",
        metavar="SCENE",
        help="scene file(s) (TOML) or shipped scene name(s), e.g. liggghts_discharge",
    )
    options.scene_executor(p, what="the scenes")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="numba threads (default: the cores this process may use less the load on them, at least 1)",
    )
    options.json_output(p)
    p.add_argument(
        "--no-cache",
        action="store_true",
        help="compute the scene again: reuse neither its cached result nor a cached settled bed",
    )
    options.quiet(p)
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="also write result.json here, and the snapshots the scene asks for "
        "([observe] snapshots_every_s) as snapshot_NNNNN.parquet, each as it is taken",
    )
    p.set_defaults(func=_main)


def _main(args) -> int:
    options = load_options(args.workers, args.scheduler, args.cluster)
    if options is None and len(args.scenes) == 1:
        return _one_scene(args, args.scenes[0])
    for flag, given in (("--out", args.out), ("--threads", args.threads), ("--no-cache", args.no_cache)):
        if given:
            raise UserError(f"{flag} applies to one scene run here, not to a sweep on workers")
    return _sweep(args, options or ExecutorOptions())


def _sweep(args, options) -> int:
    sweep = Sweep.of((load_scene(p), str(p)) for p in args.scenes)
    cache = Path(args.cache) if args.cache else None

    def show(o) -> None:
        if args.json:
            print(json.dumps(o.as_json()), flush=True)
        elif o.error:
            print(f"{o.label}: FAILED: {o.error}", flush=True)
        else:
            r = o.result
            how = "cached" if o.cached else f"{o.wall_s:.1f} s on {o.worker}"
            print(
                f"{o.label} [{o.scene_hash}]: Phi = {r['flux_kg_s'] * 1e3:.3f} +- {r['flux_err_kg_s'] * 1e3:.3f} g/s "
                f"({how})",
                flush=True,
            )

    def status(line: str) -> None:
        if not args.quiet and not args.json:
            print(f"  {line}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    outcomes = run_sweep(sweep, options, cache, on_outcome=show, on_status=status)
    failed = [o for o in outcomes if o.error]
    totals = {
        "scenes": len(outcomes),
        "computed": sum(not o.cached and not o.error for o in outcomes),
        "cached": sum(o.cached for o in outcomes),
        "failed": len(failed),
        "wall_s": round(time.perf_counter() - t0, 3),
        "executor": options.describe(),
    }
    if args.json:
        print(json.dumps({"totals": totals}), flush=True)
    else:
        print(
            f"{totals['scenes']} scene(s): {totals['computed']} computed, {totals['cached']} from the cache, "
            f"{totals['failed']} failed, in {totals['wall_s']:.1f} s on {totals['executor']}"
        )
    if failed:
        print(
            f"labflux: {len(failed)} scene(s) failed: " + "; ".join(f"{o.label}: {o.error}" for o in failed),
            file=sys.stderr,
        )
        return 3
    return 0


def _one_scene(args, scene_path) -> int:
    scene = load_scene(scene_path)

    def progress(eng, est):
        if not args.quiet and not args.json:
            print(
                f"  t = {eng.t:6.3f} s  counted {est.counted:6d}  rate {est.rate_per_s:8.1f} /s  "
                f"rel. error {100 * est.relative_error:6.2f} %  transient {est.transient_s:.2f} s",
                file=sys.stderr,
            )

    def settle(t_s, settle_s):
        if not args.quiet and not args.json:
            print(f"  settling the bed (hole closed): {t_s:.3f} of {settle_s:.3f} s", file=sys.stderr)

    out = Path(args.out) if args.out else None
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"--out {out}: cannot create it ({exc.strerror})") from None
    elif scene.observe.snapshots_every_s > 0:
        print(
            f"note: {scene_path} asks for snapshots; only their count is kept unless --out DIR is given",
            file=sys.stderr,
        )
    cache = Path(args.cache) if args.cache else None
    wants_snapshots = out is not None and scene.observe.snapshots_every_s > 0
    cached = None if args.no_cache or wants_snapshots else load_cached_result(scene, cache)
    res: Any  # the runner's SceneResult, or a stored one's fields (``_result_of``)
    if cached is not None:  # the same scene, the same engine: its result, not a second computation
        res = _result_of(cached)
        d = cached
        stored = result_path(scene, cache)
    else:
        from labflux.sim.dem.runner import run_scene  # the engine (numba): only for a scene to compute

        choice = _thread_choice(args.threads or scene.run.threads)
        print(f"scene {scene.name}: {choice.describe()}", file=sys.stderr if args.json else sys.stdout, flush=True)
        res = run_scene(
            scene,
            threads=choice.threads,
            progress=progress,
            use_cache=not args.no_cache,
            snapshot_dir=out,
            settle_progress=settle,
        )
        d = result_dict(res)
        stored = store_result(scene, d, cache)  # reused by benches and the DEM model
    if out is not None:
        (out / "result.json").write_text(json.dumps(d, indent=1))
    if args.json:
        print(json.dumps(d))
        return 0
    if cached is not None:
        print(
            f"scene {res.scene} [{res.scene_hash}]: from the result cache ({stored}): not computed again "
            "(--no-cache computes it again)"
        )
        _print_result(res)
        print(f"  cost when it was computed: {res.wall_s:.1f} s wall on {res.threads} threads; now none")
        if out is not None:
            print(f"  result: {out / 'result.json'}")
        return 0
    print(
        f"scene {res.scene} [{res.scene_hash}]: {res.n_grains} grains, dt = {res.dt_s:.3g} s, threads = {res.threads}"
    )
    _print_result(res)
    settled = f"settle {res.settle_wall_s:.1f} s" if res.settle_wall_s > 0 else "settled bed from the cache"
    print(
        f"  cost: {res.wall_s:.1f} s wall on {res.threads} threads ({settled}; flow {res.flow_wall_s:.1f} s for "
        f"{res.steps} steps, {res.steps * res.n_grains / max(res.flow_wall_s, 1e-9):.3g} particle-steps/s)"
    )
    print(f"  result: {stored}" + (f" and {out / 'result.json'}" if out else ""))
    if out is not None and res.observables.get("snapshots"):
        print(f"  snapshots: {res.observables['snapshots']} in {out} (snapshot_NNNNN.parquet)")
    return 0


def _result_of(stored: dict) -> SimpleNamespace:
    """A stored result (``result_dict``: the runner's ``SceneResult`` as a dict) with its fields as
    attributes, for the same lines; the engine is not loaded to answer from the cache."""
    return SimpleNamespace(**{"vibration": None, "clogged_at_s": None, "observables": {}, **stored})


def _print_result(res) -> None:
    """What the scene gave: drive, packing, Φ with its error and Beverloo's, a clog."""
    if res.vibration:
        v = res.vibration
        print(
            f"  drive: f = {v['frequency_hz']:.2f} Hz, A = {v['amplitude_m'] * 1e3:.3f} mm, Gamma = {v['gamma']:.2f}, "
            f"v_max = {v['vmax_m_s']:.3f} m/s ({v['frame']} frame)"
        )
    print(f"  settled packing fraction {res.packing_fraction_settled:.3f}")
    if res.grains_counted > 0:
        rel = res.flux_err_kg_s / res.flux_kg_s
        print(
            f"  Phi = {res.flux_kg_s * 1e3:.2f} +- {res.flux_err_kg_s * 1e3:.2f} g/s ({100 * rel:.1f} %), "
            f"{res.grains_counted} grains counted in {res.window_s:.2f} s after a {res.transient_s:.2f} s transient"
        )
        if res.beverloo_kg_s > 0:
            print(
                f"  Beverloo (C = 0.54, k = 1.3, rho_B from the settled bed): {res.beverloo_kg_s * 1e3:.2f} g/s, "
                f"ratio {res.flux_kg_s / res.beverloo_kg_s:.3f}"
            )
    else:
        print("  no grains counted (closed floor or no flow)")
    if res.clogged_at_s is not None:
        print(
            f"  the hole clogged: no grain left after t = {res.clogged_at_s:.3f} s (an arch; run stopped at "
            f"{res.flow_s:.3f} s); Phi above is the flow before it"
        )


def _thread_choice(asked: int | None):
    """The threads a scene runs on (``threads.choose_threads``: asked, or the free cores)."""
    import numba

    return choose_threads(asked, limit=numba.config.NUMBA_NUM_THREADS)
