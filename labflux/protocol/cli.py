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
    p.add_argument("--live", action="store_true", help="show the live view (labflux watch) in this terminal instead of the progress bar")
    p.set_defaults(func=run_command)


#: How ``labflux run`` names the protocol fields it can override (for messages).
OVERRIDE_OPTIONS = {"seed": "--seed", "acquisition_s": "--acquisition-s", "repeats": "--repeats"}


def _check_args(args) -> None:
    """What no backend or protocol can check: combinations of options."""
    if args.dry_run and args.resume:
        raise UserError("--dry-run and --resume cannot be combined")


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
        from labflux.analysis.headline import safe_headline_text
    except ImportError:
        return None
    return safe_headline_text(run_dir)


def _start_live_view(run_dir: Path):
    """``--live``: the live view of ``labflux watch`` in this terminal, in a background thread."""
    from labflux.watch import start_live_view

    return start_live_view(run_dir)


def _resume_protocol(args, store):
    """The protocol of the run in ``--resume``, with the options it was started with."""
    from labflux.protocol.spec import load_protocol

    manifest = store.read_manifest()
    if manifest.get("status") == "complete":
        raise UserError(f"--resume {args.resume}: this run is already complete")
    if manifest.get("backend") != args.backend:
        raise UserError(f"--resume {args.resume}: the run used the {manifest.get('backend')} backend, not {args.backend}")
    saved = manifest["protocol"]
    protocol = load_protocol(args.protocol).with_overrides(
        OVERRIDE_OPTIONS,
        seed=saved["seed"] if args.seed is None else args.seed,
        acquisition_s=saved["acquisition_s"] if args.acquisition_s is None else args.acquisition_s,
        repeats=saved["repeats"] if args.repeats is None else args.repeats,
    )
    if protocol_digest(protocol) != manifest.get("protocol_sha256"):
        raise UserError(
            f"--resume {args.resume}: {args.protocol} (with these options) is not the protocol this run started with"
        )
    return protocol


def run_command(args) -> int:
    from rich.console import Console

    from labflux.backends import open_backend
    from labflux.protocol.plan import make_plan
    from labflux.protocol.spec import load_protocol
    from labflux.store import RunStore

    console = Console(stderr=False)
    _check_args(args)
    store = None
    if args.resume:
        store = RunStore.open_existing(Path(args.resume))
        protocol = _resume_protocol(args, store)
    else:
        protocol = load_protocol(args.protocol).with_overrides(
            OVERRIDE_OPTIONS, seed=args.seed, acquisition_s=args.acquisition_s, repeats=args.repeats
        )
    backend = open_backend(args.backend, rig_path=args.rig, speed=args.speed)
    plan = make_plan(protocol, backend.spec, backend.planning_flux_model())

    if args.dry_run:
        print_plan(plan, console)
        console.print("Dry run: nothing was driven and no files were written.")
        return 0

    from labflux.protocol.progress import NullProgress, RichProgress
    from labflux.protocol.runner import Runner, new_manifest

    progress = NullProgress() if args.quiet or args.live else RichProgress()
    rig = backend.build_rig(status=progress.status)
    if store is None:
        store = RunStore.create(Path(args.out), protocol.name,
                                new_manifest(plan, str(args.protocol), protocol_digest(protocol), rig,
                                             backend.flux_model_name))
    console.print(f"Run folder: {store.run_dir}")
    runner = Runner(plan, rig, store, progress)
    live = _start_live_view(store.run_dir) if args.live and not args.quiet else None
    try:
        rows = runner.run(resume=bool(args.resume))
    except KeyboardInterrupt:
        resume = " ".join(["labflux run", str(args.protocol), *backend.command_options(), "--resume", str(store.run_dir)])
        print(f"Run interrupted: {runner.shutdown_summary}. Resume with:\n  {resume}", file=sys.stderr)
        raise
    except Exception as exc:
        from labflux.errors import LabfluxError

        if isinstance(exc, LabfluxError):
            print(f"Run stopped: {runner.shutdown_summary} ({store.run_dir}).", file=sys.stderr)
        raise
    finally:
        if live is not None:
            live.stop()
        backend.record_run(rig, store)
    print_points(rows, console)
    headline = _headline(store.run_dir)
    if headline:
        console.print(headline)
    console.print(f"Data: {store.run_dir}")
    return 0
