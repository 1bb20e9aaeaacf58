"""Throughput on the LIGGGHTS settled-bed scene, side by side with LIGGGHTS when installed."""

from __future__ import annotations

import json
import os
import statistics
import sys
import time

import numba

from labflux.bench.children import busy_processes, check_busy
from labflux.errors import UserError
from labflux.sim.dem import liggghts
from labflux.sim.dem.cache import cache_dir
from labflux.sim.dem.runner import restart, settled_engine
from labflux.sim.dem.scene import load_scene
from labflux.sim.dem.threads import choose_threads, usable_cores


def _ours(settled, threads: int | None, nsteps: int) -> dict:
    """``nsteps`` timed steps of a restart of ``settled`` on ``threads`` (None: the default
    the engine chooses now, from the cores and their load)."""
    choice = choose_threads(threads, limit=numba.config.NUMBA_NUM_THREADS)
    eng = restart(settled, choice.threads)
    eng.run(20)  # lists, first forces, any compilation
    r0 = eng.rebuilds
    c0 = time.process_time()
    t0 = time.perf_counter()
    eng.run(nsteps)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0  # every thread's
    n = len(eng.x)
    return dict(
        loop_s=wall,
        cpu_s_per_step=cpu / nsteps,
        n_particles=n,
        steps=nsteps,
        particle_steps_per_s=n * nsteps / wall,
        rebuilds=eng.rebuilds - r0,
        neighbours_per_grain=float(eng.nn.mean()),
        threads=eng.threads,
        load=choice.load,
    )


def run(args) -> int:
    scene = load_scene(args.scene)
    if scene.fill.method != "lattice":
        raise UserError(f"{args.scene}: the throughput bench needs a lattice-filled bed scene")
    threads_list = [args.threads] if args.threads else [1, 2]
    if args.steps < 100 or args.repeats < 1:
        raise UserError("--steps must be >= 100 and --repeats >= 1")
    check_busy(args.busy)
    if args.busy:
        return _busy(args, scene)
    say = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    say(f"settling {scene.name} ({scene.run.settle_s} s; cached after the first time) ...")
    settled, wall, _ = settled_engine(scene, threads=max(threads_list))
    if wall:
        say(f"  labflux settle: {wall:.1f} s")
    lig = liggghts.available() and not args.no_liggghts
    if lig:
        wd = cache_dir() / "liggghts"
        t0 = time.perf_counter()
        rst = liggghts.settled_restart(scene, wd, ranks=max(threads_list))
        if time.perf_counter() - t0 > 1:
            say(f"  LIGGGHTS settle: {time.perf_counter() - t0:.1f} s")
    elif not args.no_liggghts:
        say("LIGGGHTS not installed (apt-get install liggghts): labflux only")
    runs = []
    for th in threads_list:
        ours, theirs = [], []
        for k in range(args.repeats):
            o = _ours(settled, th, args.steps)
            ours.append(o)
            line = f"  [{th} thread{'s' if th > 1 else ''}] run {k + 1}: labflux {o['particle_steps_per_s']:.3e} /s"
            if lig:
                their = liggghts.time_bed(scene, rst, wd, th, args.steps)
                theirs.append(their)
                line += f"   LIGGGHTS ({th} rank{'s' if th > 1 else ''}) {their['particle_steps_per_s']:.3e} /s   ratio {o['particle_steps_per_s'] / their['particle_steps_per_s']:.2f}"
            say(line)
        med = statistics.median(o["particle_steps_per_s"] for o in ours)
        res = dict(
            threads=th,
            n_particles=ours[0]["n_particles"],
            steps=args.steps,
            particle_steps_per_s=med,
            runs=[o["particle_steps_per_s"] for o in ours],
            neighbours_per_grain=ours[0]["neighbours_per_grain"],
            rebuilds_per_run=statistics.median(o["rebuilds"] for o in ours),
        )
        if theirs:
            res["liggghts_particle_steps_per_s"] = statistics.median(their["particle_steps_per_s"] for their in theirs)
            res["liggghts_runs"] = [their["particle_steps_per_s"] for their in theirs]
            res["ratio_median"] = statistics.median(
                o["particle_steps_per_s"] / their["particle_steps_per_s"] for o, their in zip(ours, theirs)
            )
        runs.append(res)
    if args.json:
        top = dict(runs[-1])
        top["by_threads"] = runs
        print(json.dumps(top))
        return 0
    print(f"\n{scene.name}: {runs[0]['n_particles']} grains, {args.steps} steps, median of {args.repeats}")
    print(f"{'threads':>7} {'labflux /s':>12} {'LIGGGHTS /s':>12} {'ratio':>6}")
    for r in runs:
        lg = r.get("liggghts_particle_steps_per_s")
        print(
            f"{r['threads']:>7} {r['particle_steps_per_s']:>12.3e} {'-' if lg is None else format(lg, '12.3e'):>12} "
            f"{'' if lg is None else format(r['ratio_median'], '6.2f'):>6}"
        )
    if any(r.get("liggghts_particle_steps_per_s") for r in runs):
        print(
            "ratio: the median of the per-run ratios, labflux against LIGGGHTS at the same core count (target >= 2.0)"
        )
    if len(runs) == 2 and runs[1].get("liggghts_particle_steps_per_s"):
        l1 = runs[0]["liggghts_particle_steps_per_s"]
        print(f"labflux on 2 threads / LIGGGHTS on 1 rank: {runs[1]['particle_steps_per_s'] / l1:.2f} (target >= 1.7)")
    return 0


# -- --busy N: the default threads against one thread with N CPU-bound processes beside them ------


def _busy(args, scene) -> int:
    """The default thread count (chosen at each run from the cores and their load), one thread
    and all cores, alternately, with ``args.busy`` CPU-bound processes running beside them; and
    in each round one thread without them first, so that the CPU time a step takes on one
    thread is compared with and without the busy processes (the host's own load is there in
    both)."""
    say = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    cores = usable_cores()
    say(f"settling {scene.name} ({scene.run.settle_s} s; cached after the first time) ...")
    settled, wall, _ = settled_engine(scene, threads=1)
    if wall:
        say(f"  labflux settle: {wall:.1f} s")
    variants = [("default", args.threads), ("1 thread", 1), (f"all {cores} cores", cores)]
    load0 = os.getloadavg()
    runs: dict[str, list[dict]] = {name: [] for name, _ in variants}
    quiet: list[dict] = []  # 1 thread, without the busy processes
    say(f"{args.busy} CPU-bound process(es) beside the bench on {cores} core(s); load average before {load0[0]:.2f}")
    for k in range(args.repeats):
        quiet.append(_ours(settled, 1, args.steps))
        with busy_processes(args.busy):
            time.sleep(1.0)  # the spinners running
            parts = []
            for name, th in variants:
                o = _ours(settled, th, args.steps)
                runs[name].append(o)
                parts.append(
                    f"{name}" + (f" ({o['threads']})" if th is None else "") + f" {o['particle_steps_per_s']:.3e} /s"
                )
            d, one = runs["default"][-1], runs["1 thread"][-1]
            say(
                f"  run {k + 1}: "
                + "   ".join(parts)
                + f"   default/1 {d['particle_steps_per_s'] / one['particle_steps_per_s']:.2f}"
                f"   CPU a step on 1 thread: {quiet[-1]['cpu_s_per_step'] * 1e3:.3f} ms without them, "
                f"{one['cpu_s_per_step'] * 1e3:.3f} ms beside them"
                f"   (load {os.getloadavg()[0]:.2f})"
            )
    load1 = os.getloadavg()

    def ratio(name: str) -> float:
        return statistics.median(
            a["particle_steps_per_s"] / b["particle_steps_per_s"] for a, b in zip(runs[name], runs["1 thread"])
        )

    out = dict(
        busy=args.busy,
        cores=cores,
        steps=args.steps,
        repeats=args.repeats,
        n_particles=len(settled.x),
        load_before=load0[0],
        load_after=load1[0],
        default_threads=[o["threads"] for o in runs["default"]],
        default_load=[round(o["load"], 2) for o in runs["default"]],
        by_variant={
            name: dict(
                particle_steps_per_s=statistics.median(o["particle_steps_per_s"] for o in rs),
                runs=[o["particle_steps_per_s"] for o in rs],
            )
            for name, rs in runs.items()
        },
        default_over_one=ratio("default"),
        all_cores_over_one=ratio(f"all {cores} cores"),
        cpu_s_per_step_quiet=statistics.median(o["cpu_s_per_step"] for o in quiet),
        cpu_s_per_step_busy=statistics.median(o["cpu_s_per_step"] for o in runs["1 thread"]),
        # the median of the per-round ratios: CPU time a step beside the busy processes over without
        cpu_busy_over_quiet=statistics.median(
            b["cpu_s_per_step"] / q["cpu_s_per_step"] for b, q in zip(runs["1 thread"], quiet)
        ),
    )
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"\n{scene.name}: {out['n_particles']} grains, {args.steps} steps, {args.busy} busy process(es), "
        f"median of {args.repeats}; load average {load0[0]:.2f} before, {load1[0]:.2f} after"
    )
    for name, v in out["by_variant"].items():
        print(f"  {name:>14}: {v['particle_steps_per_s']:.3e} particle-steps/s")
    print(f"  default chose {sorted(set(out['default_threads']))} thread(s)")
    print(f"  default / 1 thread: {out['default_over_one']:.2f} (median of the per-run ratios; target >= 1)")
    print(f"  all {cores} cores / 1 thread: {out['all_cores_over_one']:.2f}")
    print(
        f"  CPU time a step on 1 thread: {out['cpu_s_per_step_quiet'] * 1e3:.3f} ms without the busy processes, "
        f"{out['cpu_s_per_step_busy'] * 1e3:.3f} ms beside them: {out['cpu_busy_over_quiet']:.2f} "
        "(median of the per-round ratios; target <= 1.3)"
    )
    return 0
