"""``labflux run PROTOCOL``: plan, check, and run a protocol on the simulated rig or hardware.

A thin layer over ``labflux.running.session`` (prepare_run, execute_run), which the Python
API (``labflux.run``) uses too."""

from __future__ import annotations

import math
import shlex
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from labflux.analysis.headline import safe_headline_text
from labflux.backends import BACKENDS
from labflux.cli import options
from labflux.errors import UserError
from labflux.protocol import labtime, visits
from labflux.protocol.labtime import format_lab_time
from labflux.protocol.spec import ProtocolSpec
from labflux.running.prepare import prepare_run
from labflux.running.progress import NullProgress, RichProgress
from labflux.store.reader import read_manifest


def configure(p) -> None:
    p.description = (
        "Plan a protocol, check it against the rig's envelope and inventory, and run it: "
        "m(t) for every repeat, a summary with Φ and its error bar per point."
    )
    p.add_argument(
        "protocol",
        metavar="PROTOCOL",
        help="protocol TOML file, or a shipped protocol by name (labflux protocols list), e.g. quickstart",
    )
    p.add_argument("--backend", choices=list(BACKENDS), default="sim", help="simulated rig (default) or instruments")
    options.rig(p, help=options.RIG_HELP + "; required for hardware")
    p.add_argument("--out", metavar="DIR", default="runs", help="where run folders are created (default: runs)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and its duration; drive nothing")
    p.add_argument("--resume", metavar="RUN_DIR", help="complete an interrupted run in RUN_DIR")
    p.add_argument("--speed", type=float, metavar="X", help="simulated rig: pace virtual time at X × real time")
    for name, option in OVERRIDE_OPTIONS.items():  # --seed, --acquisition-s, --repeats
        field = ProtocolSpec.model_fields[name]
        p.add_argument(
            option,
            type=field.annotation,
            metavar="T" if name.endswith("_s") else "N",
            help=f"override the protocol's {field.description}",
        )
    p.add_argument("--note", metavar="TEXT", help="a note on this run, kept in the manifest and the summary")
    dem = p.add_argument_group('DEM flux model (flux_model = "dem" in the --rig file)')
    options.scene_executor(dem, what="the run's scenes first")
    options.quiet(p)
    p.add_argument(
        "--log-level",
        choices=["debug", "info", "warning", "error"],
        default="info",
        help="what run.log in the run folder keeps (default info)",
    )
    p.add_argument(
        "--notify",
        metavar="CMD",
        help="run 'CMD RUN_DIR STATUS' when the run ends (complete, failed, "
        "interrupted) or waits for the operator (waiting-for-operator)",
    )
    p.add_argument(
        "--live",
        action="store_true",
        help="show the live view (labflux watch) in this terminal instead of the progress bar",
    )
    p.set_defaults(func=run_command)


#: The options of the protocol fields a run may override, by field (``--acquisition-s``), for
#: the parser and for messages.
OVERRIDE_OPTIONS = {name: "--" + name.replace("_", "-") for name in ProtocolSpec.overridable}


def _scene_executor(args) -> dict | None:
    """Where a DEM-backed run's scenes are computed (None: one at a time, when asked)."""
    if args.workers is None and args.scheduler is None and args.cluster is None:
        return None
    return {"workers": args.workers, "scheduler": args.scheduler, "cluster_file": args.cluster}


def _check_args(args) -> None:
    """What no backend or protocol can check: combinations of options."""
    if args.dry_run and args.resume:
        raise UserError("--dry-run and --resume cannot be combined")


#: A plan of more points shows its first and last ones only (a table of 10⁵ rows took minutes),
#: and as many of its operator steps
PLAN_ROWS = 200


def print_plan(plan, console) -> None:
    proto = plan.protocol
    title = (
        f"{proto.name}: the adaptive design's first {len(plan.points)} points, {plan.n_acquisitions} acquisitions "
        f"× {proto.acquisition_s:g} s"
        if plan.adaptive
        else f"{proto.name}: {len(plan.points)} points × {proto.repeats} repeats × {proto.acquisition_s:g} s"
    )
    table = Table(title=title)
    for col in ("#", "setup", "f (Hz)", "Γ", "A (mm)", "v_max (m/s)", "Φ model (g/s)"):
        table.add_column(col, justify="right" if col != "setup" else "left")
    shown = plan.points if len(plan.points) <= PLAN_ROWS else plan.points[:50] + plan.points[-10:]
    for k, p in enumerate(shown):
        if len(shown) < len(plan.points) and k == 50:
            table.add_row("…", f"{len(plan.points) - len(shown)} more points", *[""] * 5)
        table.add_row(
            str(p.index),
            p.setup.name,
            f"{p.frequency_hz:.4g}" if p.vibrated else "–",
            f"{p.gamma:g}" if p.vibrated else "–",
            f"{p.amplitude_m * 1e3:.3g}" if p.vibrated else "–",
            f"{p.vmax_m_s:.3g}" if p.vibrated else "–",
            f"{p.predicted_flux_kg_s * 1e3:.3f}",
        )
    console.print(table)
    if plan.adaptive:
        for line in plan.design.budget_lines():
            console.print(line)
    console.print(
        f"Estimated lab time{' of the first points' if plan.adaptive else ''} ({labtime.MEANING}): "
        f"{format_lab_time(plan.duration_s)} ({plan.n_acquisitions} acquisitions, "
        f"{format_lab_time(plan.acquisition_total_s, seconds=True)} acquiring, "
        f"{format_lab_time(plan.operator_total_s, seconds=True)} of operator steps)"
    )


def print_visits(prepared, console) -> None:
    """The people's side of the plan: its visits to the bench as a timetable, and their count
    with each step when it is forced and batched (``[visits]`` in the rig file)."""
    plan = prepared.plan
    if plan.adaptive:
        console.print("Visits: an adaptive design chooses its acquisitions as it runs; its visits follow them.")
        return
    spec = plan.rig.visits
    as_needed, batched = visits.as_needed_and_batched(
        plan.protocol, plan.rig, prepared.backend.planning_flux_model(), plan=plan
    )
    chosen = batched if spec.batch else as_needed
    console.print(f"Visits to the bench ({'batched' if spec.batch else 'each step when it is needed'}):")
    for line in chosen.lines():
        console.print("  " + line, markup=False, highlight=False, soft_wrap=True)
    console.print(chosen.summary(), markup=False, highlight=False, soft_wrap=True)
    console.print(
        f"Visits: {len(as_needed.visits)} with each step when it is needed, {len(batched.visits)} batched "
        f"(the rig file's [visits] batch = {'true' if spec.batch else 'false'})",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )


def print_points(rows, console) -> None:
    table = Table(title="Points (Φ measured, as acquired; labflux analyze fits the depth-corrected Φ)")
    for col in ("#", "setup", "f (Hz)", "Γ", "v_max (m/s)", "Φ measured (g/s)", "± std (g/s)", "n"):
        # the setup's label whole (a person matches it to the protocol); on 80 columns the numbers' headers wrap
        table.add_column(col, justify="right" if col != "setup" else "left", no_wrap=col == "setup")
    for r in rows:
        table.add_row(
            str(r["point"]),
            r["label"],
            f"{r['frequency_hz']:.4g}" if r["vibrated"] else "–",
            f"{r['gamma']:g}" if r["vibrated"] else "–",
            f"{r['vmax_m_s']:.3g}" if r["vibrated"] else "–",
            f"{r['flux_kg_s'] * 1e3:.3f}",
            f"{r['flux_std_kg_s'] * 1e3:.3f}" if math.isfinite(r["flux_std_kg_s"]) else "– (one repeat)",
            str(r["n_repeats"]),
        )
    console.print(table)


def run_command(args) -> int:
    console = Console(stderr=False)
    _check_args(args)
    prepared = prepare_run(
        args.protocol,
        backend=args.backend,
        rig=args.rig,
        speed=args.speed,
        resume=args.resume,
        overrides={name: getattr(args, name) for name in OVERRIDE_OPTIONS},
        option_names=OVERRIDE_OPTIONS,
        note=args.note,
        scenes=_scene_executor(args),
        dem_cache=args.cache,
    )
    if args.dry_run:
        print_plan(prepared.plan, console)
        print_visits(prepared, console)
        for line in prepared.backend.describe_plan(prepared.plan):
            console.print(line)
        console.print("Dry run: nothing was driven and no files were written.")
        return 0
    return _execute(args, prepared, console)


def _execute(args, prepared, console) -> int:
    """The run itself, then its points, the design's outcome and the fits' headline."""
    from labflux.running.session import execute_run  # the run: its runner and store (pyarrow), never a dry run's

    progress = NullProgress() if args.quiet or args.live else RichProgress()
    views = []

    def announce(run_dir: Path) -> None:
        console.print(f"Run folder: {run_dir}")
        if args.live and not args.quiet:
            from labflux.watch.live import start_live_view  # the live view (pyarrow, rich.live): only with --live

            views.append(start_live_view(run_dir))  # --live: labflux watch's view, in a background thread

    def leave_the_views() -> None:
        while views:
            views.pop().stop()

    def say_how_it_stopped(message: str) -> None:
        """How the run stopped and its resume command: after the live view has left the screen
        (printed while it is up, the full-screen view took it away: only run.log had it)."""
        leave_the_views()
        print(message, file=sys.stderr, flush=True)

    try:
        done = execute_run(
            prepared,
            out=args.out,
            progress=progress,
            announce=announce,
            note_line=None if args.quiet else lambda line: print(line, file=sys.stderr, flush=True),
            log_level=args.log_level,
            notify=args.notify,
            say=say_how_it_stopped,
        )
    finally:
        leave_the_views()
    print_points(done.rows, console)
    try:  # what an adaptive design reached and why it stopped, from the run's manifest
        outcomes = list(read_manifest(done.run_dir).get("design") or [])
    except UserError:  # no readable manifest: nothing to say
        outcomes = []
    for outcome in outcomes:
        console.print(f"Adaptive design, d = {outcome['grain_diameter_m'] * 1e3:g} mm: {outcome['reason']}")
    headline = safe_headline_text(done.run_dir, done.rows)
    if headline:
        console.print(headline)
    for line in done.warnings[:-1][:20]:  # the quality gates' flagged repeats and points, then their count
        console.print(f"WARNING: {line}")
    if len(done.warnings) > 21:
        console.print(f"WARNING: ... and {len(done.warnings) - 21} more (run.log, the summary's quality_notes)")
    if done.warnings:
        console.print(f"Quality: {done.warnings[-1]}: the run is complete with warnings")
    else:
        console.print("Quality: no repeat flagged")
    console.print(f"Data: {done.run_dir}")
    for line in next_steps(done.run_dir, args.out):
        console.print(line, highlight=False, soft_wrap=True)
    return 0


def next_steps(run_dir: Path, out) -> list[str]:
    """What a finished run's person does next, as commands to type (quoted for a shell)."""
    return [
        "Next:",
        f"  labflux analyze {shlex.quote(str(run_dir))}    # fits, figures and report.md, in its analysis/",
        f"  labflux serve {shlex.quote(str(out))}    # the runs in a browser, live",
    ]
