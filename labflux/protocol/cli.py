"""``labflux run PROTOCOL``: plan, check, and run a protocol on the simulated rig or hardware."""

from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path

from labflux.errors import UserError


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run a protocol (simulated rig by default)",
        description="Plan a protocol, check it against the rig's envelope and inventory, and run it: "
        "m(t) for every repeat, a summary with Φ and its error bar per point.",
    )
    p.add_argument("protocol", metavar="PROTOCOL", help="protocol TOML file, or a shipped protocol by name (labflux protocols list), e.g. quickstart")
    p.add_argument("--backend", choices=["sim", "hardware"], default="sim", help="simulated rig (default) or instruments")
    p.add_argument("--rig", metavar="RIG.toml", help="rig file (required for hardware; optional sim parameters)")
    p.add_argument("--out", metavar="DIR", default="runs", help="where run folders are created (default: runs)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and its duration; drive nothing")
    p.add_argument("--resume", metavar="RUN_DIR", help="complete an interrupted run in RUN_DIR")
    p.add_argument("--speed", type=float, metavar="X", help="simulated rig: pace virtual time at X × real time")
    p.add_argument("--seed", type=int, metavar="N", help="override the protocol's seed")
    p.add_argument("--acquisition-s", type=float, metavar="T", help="override the acquisition time per repeat [s]")
    p.add_argument("--repeats", type=int, metavar="N", help="override the repeats per point")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=run_command)


def _check_args(args) -> None:
    if args.speed is not None and not (math.isfinite(args.speed) and args.speed > 0):
        raise UserError(f"--speed must be a positive number (got {args.speed:g})")
    if args.speed is not None and args.backend != "sim":
        raise UserError("--speed applies to the simulated rig only")
    if args.acquisition_s is not None and not (math.isfinite(args.acquisition_s) and 0 < args.acquisition_s <= 3600):
        raise UserError(f"--acquisition-s must be in (0, 3600] s (got {args.acquisition_s:g})")
    if args.repeats is not None and not 1 <= args.repeats <= 100:
        raise UserError(f"--repeats must be between 1 and 100 (got {args.repeats})")
    if args.seed is not None and args.seed < 0:
        raise UserError(f"--seed must be ≥ 0 (got {args.seed})")
    if args.backend == "hardware" and not args.rig:
        raise UserError("--backend hardware needs --rig RIG.toml (the ports and limits of your instruments)")
    if args.dry_run and args.resume:
        raise UserError("--dry-run and --resume cannot be combined")


def _load_rig_config(args):
    """The rig's spec for planning (no port is opened)."""
    if args.backend == "sim":
        from labflux.sim.rig import load_sim_config

        return load_sim_config(args.rig)
    try:
        from labflux.hardware import load_hardware_config
    except ImportError:
        raise UserError("the hardware backend is not installed in this version of labflux") from None
    return load_hardware_config(Path(args.rig))


def _build_rig(args, config):
    if args.backend == "sim":
        from labflux.sim.rig import build_sim_rig

        return build_sim_rig(config, speed=args.speed)
    from labflux.hardware import build_hardware_rig

    return build_hardware_rig(config)


def protocol_digest(protocol) -> str:
    return hashlib.sha256(json.dumps(protocol.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()


def _fmt_duration(s: float) -> str:
    h, rem = divmod(int(round(s)), 3600)
    m, sec = divmod(rem, 60)
    return f"{h} h {m:02d} min" if h else f"{m} min {sec:02d} s"


def print_plan(plan, console) -> None:
    from rich.table import Table

    from labflux.protocol.plan import AcquireStep, OperatorStep

    proto = plan.protocol
    table = Table(title=f"{proto.name}: {len(plan.points)} points × {proto.repeats} repeats × {proto.acquisition_s:g} s")
    for col in ("#", "setup", "f (Hz)", "Γ", "A (mm)", "v_max (m/s)", "Φ model (g/s)"):
        table.add_column(col, justify="right" if col != "setup" else "left")
    for p in plan.points:
        table.add_row(
            str(p.index), p.setup.name,
            f"{p.frequency_hz:.4g}" if p.vibrated else "–", f"{p.gamma:g}" if p.vibrated else "–",
            f"{p.amplitude_m * 1e3:.3g}" if p.vibrated else "–", f"{p.vmax_m_s:.3g}" if p.vibrated else "–",
            f"{p.predicted_flux_kg_s * 1e3:.3f}",
        )
    console.print(table)
    console.print(f"Operator steps ({len(plan.operator_steps)}):")
    for i, step in enumerate(plan.steps):
        if isinstance(step, OperatorStep):
            nxt = next((s for s in plan.steps[i:] if isinstance(s, AcquireStep)), None)
            where = f"before point {nxt.point} repeat {nxt.repeat + 1}" if nxt else "at the end"
            console.print(f"  - {where}: {step.message}")
    console.print(
        f"Estimated lab time: {_fmt_duration(plan.duration_s)} "
        f"({plan.n_acquisitions} acquisitions, {_fmt_duration(plan.acquisition_total_s)} acquiring, "
        f"{_fmt_duration(plan.operator_total_s)} of operator steps)"
    )


def print_points(rows, console) -> None:
    from rich.table import Table

    table = Table(title="Points")
    for col in ("#", "setup", "f (Hz)", "Γ", "v_max (m/s)", "Φ (g/s)", "± std (g/s)", "n"):
        table.add_column(col, justify="right" if col != "setup" else "left")
    for r in rows:
        table.add_row(
            str(r["point"]), r["label"],
            f"{r['frequency_hz']:.4g}" if r["vibrated"] else "–", f"{r['gamma']:g}" if r["vibrated"] else "–",
            f"{r['vmax_m_s']:.3g}" if r["vibrated"] else "–",
            f"{r['flux_kg_s'] * 1e3:.3f}", f"{r['flux_std_kg_s'] * 1e3:.3f}", str(r["n_repeats"]),
        )
    console.print(table)


def _headline(run_dir: Path) -> str | None:
    try:
        from labflux.analysis.headline import headline_text
    except ImportError:
        return None
    try:
        return headline_text(run_dir)
    except UserError:
        return None


def _record_dem_scenes(store, model) -> None:
    """The DEM scenes a run used, in its manifest and its folder (merged over resumes)."""
    try:
        used = model.record_in(store.run_dir)
        if not used:
            return
        before = store.read_manifest().get("dem_scenes", [])
        merged = {d["scene_hash"]: d for d in before + used}
        store.update_manifest(dem_scenes=sorted(merged.values(), key=lambda d: d["scene"]))
    except (OSError, UserError) as exc:  # never hide how the run itself ended
        print(f"warning: could not record the DEM scenes in {store.run_dir}: {exc}", file=sys.stderr)


def run_command(args) -> int:
    from rich.console import Console

    from labflux.protocol.plan import make_plan
    from labflux.protocol.spec import load_protocol
    from labflux.flux_model import ContinuumFluxModel

    console = Console(stderr=False)
    _check_args(args)
    store = None
    if args.resume:
        from labflux.store import RunStore

        store = RunStore.open_existing(Path(args.resume))
        manifest = store.read_manifest()
        if manifest.get("status") == "complete":
            raise UserError(f"--resume {args.resume}: this run is already complete")
        if manifest.get("backend") != args.backend:
            raise UserError(f"--resume {args.resume}: the run used the {manifest.get('backend')} backend, not {args.backend}")
        saved = manifest["protocol"]
        protocol = load_protocol(args.protocol).with_overrides(
            seed=saved["seed"] if args.seed is None else args.seed,
            acquisition_s=saved["acquisition_s"] if args.acquisition_s is None else args.acquisition_s,
            repeats=saved["repeats"] if args.repeats is None else args.repeats,
        )
        if protocol_digest(protocol) != manifest.get("protocol_sha256"):
            raise UserError(
                f"--resume {args.resume}: {args.protocol} (with these options) is not the protocol this run started with"
            )
    else:
        protocol = load_protocol(args.protocol).with_overrides(
            seed=args.seed, acquisition_s=args.acquisition_s, repeats=args.repeats
        )
    config = _load_rig_config(args)
    continuum = getattr(config, "continuum", None)
    plan = make_plan(protocol, config, ContinuumFluxModel(continuum) if continuum else None)

    if args.dry_run:
        print_plan(plan, console)
        console.print("Dry run: nothing was driven and no files were written.")
        return 0

    from labflux.protocol.progress import NullProgress, RichProgress
    from labflux.protocol.runner import Runner, new_manifest
    from labflux.store import RunStore

    rig = _build_rig(args, config)
    flux_model = getattr(config, "flux_model", "hardware")
    if store is None:
        store = RunStore.create(Path(args.out), protocol.name,
                                new_manifest(plan, str(args.protocol), protocol_digest(protocol), rig, flux_model))
    console.print(f"Run folder: {store.run_dir}")
    progress = NullProgress() if args.quiet else RichProgress()
    model = getattr(rig.state, "flux_model", None)
    if hasattr(model, "on_progress"):  # the DEM: minutes of wall time per new scene
        model.on_progress = progress.status
    runner = Runner(plan, rig, store, progress)
    try:
        rows = runner.run(resume=bool(args.resume))
    except KeyboardInterrupt:
        print(
            f"Run interrupted: shaker ramped down and off, files closed. Resume with:\n"
            f"  labflux run {args.protocol} --resume {store.run_dir}",
            file=sys.stderr,
        )
        raise
    except Exception as exc:
        from labflux.errors import LabfluxError

        if isinstance(exc, LabfluxError):
            print(f"Run stopped: shaker ramped down and off, files closed ({store.run_dir}).", file=sys.stderr)
        raise
    finally:
        if hasattr(model, "record_in"):
            _record_dem_scenes(store, model)
    print_points(rows, console)
    headline = _headline(store.run_dir)
    if headline:
        console.print(headline)
    console.print(f"Data: {store.run_dir}")
    return 0
