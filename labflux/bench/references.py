"""``labflux bench references``: fig4's α-against-d slope over several seeds, analysed with both
of its Φ0 references (read after the fill and after the sweep) and with only the first, each
point's flux corrected for the bed's depth as ``labflux analyze`` does."""

from __future__ import annotations

import math
import statistics
import tempfile

from labflux import physics
from labflux.analysis.fits.pipeline import analyse
from labflux.analysis.runs import combined_points, load_runs
from labflux.api import run
from labflux.bench.design import _seeds
from labflux.errors import UserError


def first_reference_only(points):
    """The points without each setup's later unvibrated points (the first reference kept)."""
    unvibrated = points[~points["vibrated"]]
    first = unvibrated.groupby(["run_id", "setup"])["point"].transform("min")
    later = unvibrated.index[unvibrated["point"] != first]
    return points.drop(index=later)


def references_bench(args) -> int:
    seeds = _seeds(args.seeds)
    print(f"{args.protocol}: α/d slope [1/mm] (model {physics.ALPHA_SLOPE_PER_MM:g}), depth-corrected")
    print(f"{'seed':>4s} {'two references':>15s} {'first only':>11s}")
    got: dict[str, list] = {"two": [], "one": []}
    with tempfile.TemporaryDirectory(prefix="labflux-bench-references-") as tmp:
        for seed in seeds:
            points = combined_points(
                load_runs([run(args.protocol, seed=seed, out=f"{tmp}/{seed}", progress=False).path])
            )
            if (~points["vibrated"]).groupby(points["setup"]).sum().min() < 2:
                raise UserError(f"{args.protocol}: every setup needs two unvibrated points for this comparison")
            for key, pts in (("two", points), ("one", first_reference_only(points))):
                slope = analyse(pts).slope
                got[key].append(slope.slope_per_mm.value if slope else math.nan)
            print(f"{seed:>4d} {got['two'][-1]:15.2f} {got['one'][-1]:11.2f}", flush=True)
    for key, label in (("two", "two references"), ("one", "first only")):
        v = got[key]
        sem = statistics.stdev(v) / math.sqrt(len(v)) if len(v) > 1 else math.nan
        print(f"{label:15s} mean over {len(v)} seeds: {statistics.mean(v):.2f} ± {sem:.2f} per mm")
    return 0
