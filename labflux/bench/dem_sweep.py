"""``labflux bench dem sweep``: N fresh DEM scenes on 1, 2, ... worker processes (Dask), the
wall time of each sweep, its speed-up over one worker and its efficiency.

Every sweep computes its own fresh scenes (a seed of the fill no other sweep uses, in a
result cache of its own), so no sweep reads another's results; the settle is not cached
either. The scenes are the executor's test scenes grown to about a second of flow each.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

from labflux.errors import UserError
from labflux.sim.dem.executor import ExecutorOptions, Sweep, run_sweep
from labflux.sim.dem.scene import parse_scene


def bench_scene(seed: int, grains: int, flow_s: float):
    return parse_scene(
        {
            "name": f"sweep-bench-{seed}",
            "grains": {"diameter_mm": 2.0, "youngs_modulus_pa": 5e7, "friction": 0.3},
            "container": {"box_x_mm": 20, "box_y_mm": 20, "hole_diameter_mm": 9.0},
            "fill": {"method": "random", "z_high_mm": 12 + grains / 8, "count": grains, "seed": seed},
            "run": {"dt_s": 1e-5, "settle_s": 0.02, "duration_s": flow_s},
        }
    )


def run(args) -> int:
    try:
        counts = [int(x) for x in str(args.workers).split(",")]
    except ValueError:
        raise UserError(f"--workers {args.workers}: a comma-separated list of worker counts, e.g. 1,2") from None
    if not counts or min(counts) < 1 or args.scenes < 1:
        raise UserError("--workers and --scenes must be at least 1")
    rows = []
    seed = int(time.time()) % 100_000 * 100  # fresh scenes: never in anyone's cache
    with tempfile.TemporaryDirectory() as tmp:  # results and settled beds of this bench only
        for n in counts:
            scenes = [bench_scene(seed + i, args.grains, args.flow_s) for i in range(args.scenes)]
            seed += args.scenes
            t0 = time.perf_counter()
            outcomes = run_sweep(
                Sweep.of((s, s.name) for s in scenes),
                ExecutorOptions(workers=n),
                Path(tmp) / f"results-{n}",
                settle_cache=Path(tmp) / "beds",
            )
            wall = time.perf_counter() - t0
            failed = [o.error for o in outcomes if o.error]
            if failed:
                raise UserError(f"a bench scene failed: {failed[0]}")
            per_scene = statistics.median(o.wall_s for o in outcomes)
            rows.append({"workers": n, "scenes": len(outcomes), "wall_s": wall, "scene_wall_s_median": per_scene})
    base = next((r["wall_s"] for r in rows if r["workers"] == 1), rows[0]["wall_s"] * rows[0]["workers"])
    for r in rows:
        r["speedup"] = base / r["wall_s"]
        r["efficiency"] = r["speedup"] / r["workers"]
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{args.scenes} fresh scenes of {args.grains} grains, {args.flow_s:g} s of flow each, per sweep:")
    print(f"{'workers':>8} {'wall (s)':>10} {'scene (s)':>10} {'speed-up':>9} {'efficiency':>11}")
    for r in rows:
        print(
            f"{r['workers']:>8} {r['wall_s']:>10.1f} {r['scene_wall_s_median']:>10.1f} {r['speedup']:>9.2f} "
            f"{r['efficiency']:>11.2f}"
        )
    print("(wall: the whole sweep, the cluster's start included; scene: one scene's own wall time, median)")
    return 0
