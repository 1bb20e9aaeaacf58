"""``labflux simulate SCENE.toml``: run one DEM scene and print Φ ± error, grains, cost."""

from __future__ import annotations

import json
from pathlib import Path

from labflux.errors import UserError


def register(sub) -> None:
    p = sub.add_parser("simulate", help="run a DEM scene file and print the flux with its error and cost")
    p.add_argument("scene", help="scene file (TOML), e.g. protocols/scenes/liggghts_discharge.toml")
    p.add_argument("--threads", type=int, default=None, help="numba threads (default: all cores)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--no-cache", action="store_true", help="do not reuse a cached settled bed")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="also write result.json here, and the snapshots the scene asks for "
                        "([observe] snapshots_every_s) as snapshot_NNNNN.parquet, each as it is taken")
    p.set_defaults(func=_main)


def _main(args) -> int:
    import sys

    from labflux.sim.dem.cache import result_dict, store_result
    from labflux.sim.dem.runner import run_scene
    from labflux.sim.dem.scene import load_scene

    scene = load_scene(args.scene)

    def progress(eng, est):
        if not args.quiet and not args.json:
            print(f"  t = {eng.t:6.3f} s  counted {est.counted:6d}  rate {est.rate_per_s:8.1f} /s  "
                  f"rel. error {100 * est.relative_error:6.2f} %  transient {est.transient_s:.2f} s", file=sys.stderr)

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
        print(f"note: {args.scene} asks for snapshots; only their count is kept unless --out DIR is given",
              file=sys.stderr)
    res = run_scene(scene, threads=args.threads, progress=progress, use_cache=not args.no_cache, snapshot_dir=out,
                    settle_progress=settle)
    d = result_dict(res)
    stored = store_result(scene, d)  # `bench dem beverloo` and the DEM flux model reuse it
    if out is not None:
        (out / "result.json").write_text(json.dumps(d, indent=1))
    if args.json:
        print(json.dumps(d))
        return 0
    print(f"scene {res.scene} [{res.scene_hash}]: {res.n_grains} grains, dt = {res.dt_s:.3g} s, threads = {res.threads}")
    if res.vibration:
        v = res.vibration
        print(f"  drive: f = {v['frequency_hz']:.2f} Hz, A = {v['amplitude_m'] * 1e3:.3f} mm, Gamma = {v['gamma']:.2f}, "
              f"v_max = {v['vmax_m_s']:.3f} m/s ({v['frame']} frame)")
    print(f"  settled packing fraction {res.packing_fraction_settled:.3f}")
    if res.grains_counted > 0:
        rel = res.flux_err_kg_s / res.flux_kg_s
        print(f"  Phi = {res.flux_kg_s * 1e3:.2f} +- {res.flux_err_kg_s * 1e3:.2f} g/s ({100 * rel:.1f} %), "
              f"{res.grains_counted} grains counted in {res.window_s:.2f} s after a {res.transient_s:.2f} s transient")
        if res.beverloo_kg_s > 0:
            print(f"  Beverloo (C = 0.54, k = 1.3, rho_B from the settled bed): {res.beverloo_kg_s * 1e3:.2f} g/s, "
                  f"ratio {res.flux_kg_s / res.beverloo_kg_s:.3f}")
    else:
        print("  no grains counted (closed floor or no flow)")
    if res.clogged_at_s is not None:
        print(f"  the hole clogged: no grain left after t = {res.clogged_at_s:.3f} s (an arch; run stopped at "
              f"{res.flow_s:.3f} s); Phi above is the flow before it")
    settle = f"settle {res.settle_wall_s:.1f} s" if res.settle_wall_s > 0 else "settled bed from the cache"
    print(f"  cost: {res.wall_s:.1f} s wall on {res.threads} threads ({settle}; flow {res.flow_wall_s:.1f} s for "
          f"{res.steps} steps, {res.steps * res.n_grains / max(res.flow_wall_s, 1e-9):.3g} particle-steps/s)")
    print(f"  result: {stored}" + (f" and {out / 'result.json'}" if out else ""))
    if out is not None and res.observables.get("snapshots"):
        print(f"  snapshots: {res.observables['snapshots']} in {out} (snapshot_NNNNN.parquet)")
    return 0
