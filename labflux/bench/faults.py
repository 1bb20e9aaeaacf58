"""``labflux bench faults``: every injected fault kind at several phases of a run over the
emulated instruments, and what the recovery policy and the quality gates made of it.

Each cell is one run of a small protocol (two points × two repeats × 10 s) over a fresh
``EmulatedRig``; the fault is injected when the run reaches the phase. Printed per cell: how
the run ended (``ENDINGS``: stopped, the output's state then in its own column; redone: it
completed with every repeat the fault spoilt acquired again, the count in the redone column,
0 where the fault spoilt none; flagged: it completed with a repeat or point flagged), rig
seconds from the fault to the emulated generator's output going off, finished repeats lost
(finished before the fault, missing from the journal, or journaled twice), repeat attempts
set aside and redone, the gates that fired, wrong repeats kept as ``ok`` (a kept repeat whose
point is not flagged and whose Φ is more than 5 σ from the clean run's point, σ its stated
error, the world's repeat-to-repeat scatter and the clean point's error), and for a completed
run whether each point's Φ matches a clean run's within 3 σ (both referred to the bed-mass
law's depth). ``--markdown`` prints each kind's ending at each phase as a table for the docs.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import tempfile
import threading
import time
from pathlib import Path

import pandas as pd

from labflux import physics
from labflux.cli import main
from labflux.errors import UserError
from labflux.safety.guardian import stop_guardians
from labflux.sim.emulated_rig import EmulatedRig
from labflux.sim.rig_faults import KINDS, FaultSpec
from labflux.store.records import PointRedone, RepeatAbandoned, RepeatRecord, read_record, steps_done

PHASES = ("operator", "settling", "acquiring", "between")  #: as labflux.cli.bench's --phases help names them
PROTOCOL = """name = "bench-faults"
seed = 1
acquisition_s = 10
repeats = 2
[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91
[[sweep]]
kind = "frequency_gamma"
gammas = [4.0]
frequencies_hz = [60.0, 100.0]
"""
#: durations (rig s) the bench gives, where the kind's default would not test the policy
DURATIONS_S = {"balance-silence": 50.0}  # past the 1 s (wall) read timeout too, not only the 1 s (rig) hole


def _choose(text, allowed, what):
    if not text:
        return list(allowed)
    chosen = [t.strip() for t in text.split(",") if t.strip()]
    bad = [c for c in chosen if c not in allowed]
    if bad or not chosen:
        raise UserError(f"--{what}: {', '.join(bad) or text!r} not one of {', '.join(allowed)}")
    return chosen


#: how a cell may end: the run stopped, or completed with the spoilt repeats redone, or flagged
ENDINGS = ("stopped", "redone", "flagged")


def faults_bench(args) -> int:
    if not (math.isfinite(args.time_scale) and 1 <= args.time_scale <= 100):
        raise UserError(f"--time-scale must be in [1, 100] (got {args.time_scale:g})")
    kinds = _choose(args.kinds, list(KINDS), "kinds")
    phases = _choose(args.phases, PHASES, "phases")
    markdown = getattr(args, "markdown", False)
    clean = run_cell(None, None, args.time_scale)
    print(f"clean run: {clean['ending']}, {clean['wall_s']:.1f} s wall at time × {args.time_scale:g}", flush=True)
    print(
        f"{'fault':18s} {'phase':10s} {'ending':8s} {'output':7s} {'fault→off (rig s)':>18s} {'repeats lost':>13s} "
        f"{'redone':>6s} {'gates':>22s} {'wrong kept ok':>13s} {'Φ within 3σ of clean':>21s} {'wall s':>7s}"
    )
    endings: dict[str, dict[str, dict]] = {}
    for kind in kinds:
        for phase in phases:
            r = run_cell(kind, phase, args.time_scale, clean.get("summary"))
            endings.setdefault(kind, {})[phase] = r
            off = "—" if r["to_off_s"] is None else f"{r['to_off_s']:.1f}"
            match = {None: "—", True: "yes", False: "NO"}[r["match"]]
            print(
                f"{kind:18s} {phase:10s} {r['ending']:8s} {r['output']:7s} {off:>18s} {r['lost']:>13d} "
                f"{r['redone']:>6d} {r['gates'] or '—':>22s} {r['wrong_ok']:>13d} {match:>21s} {r['wall_s']:>7.1f}",
                flush=True,
            )
    if markdown:
        print()
        print(markdown_table(endings, phases, args.time_scale))
    return 0


def markdown_table(endings: dict[str, dict[str, dict]], phases, time_scale: float) -> str:
    """Each kind's ending at each phase (the redone count, the output's state when stopped),
    and the wrong repeats kept as ``ok`` over its cells: a markdown table."""
    lines = [
        f"| fault (`labflux bench faults --markdown`, time × {time_scale:g}) | "
        + " | ".join(phases)
        + " | wrong repeats kept `ok` |",
        "|---|" + "---|" * len(phases) + "---|",
    ]
    for kind, cells in endings.items():
        shown = []
        for phase in phases:
            r = cells[phase]
            text = r["ending"]
            if r["ending"] == "stopped":
                text += f", output {r['output']}"
            elif r["redone"] or r["ending"] == "redone":
                text += f" ({r['redone']})"
            if r["gates"]:
                text += f" [{r['gates']}]"
            shown.append(text)
        wrong = sum(cells[p]["wrong_ok"] for p in phases)
        lines.append(f"| `{kind}` | " + " | ".join(shown) + f" | {wrong} |")
    return "\n".join(lines)


def run_cell(kind, phase, time_scale, clean_summary=None, folder=None) -> dict:
    """One cell: the bench's protocol over a fresh emulated rig in ``folder`` (a new temporary
    folder when None), ``kind`` injected at ``phase`` (None, None: the clean run). Returns the
    cell's figures (``ending``, ``output``, ``redone``, ``wrong_ok``, ...) and its ``summary``."""
    tmp = Path(folder) if folder is not None else Path(tempfile.mkdtemp(prefix="labflux-bench-faults-"))
    (tmp / "p.toml").write_text(PROTOCOL)
    emu = EmulatedRig(time_scale=time_scale, seed=4)
    injected: dict = {}
    changes: list[tuple[float, bool]] = []  # (rig s, the emulated generator's output) at each change
    coupling = emu.generator.on_change
    assert coupling is not None  # the emulated rig couples its generator to the world

    def on_change(state):
        coupling(state)
        changes.append((emu.clock.now(), state.output))

    emu.generator.on_change = on_change

    def inject():
        if injected:
            return
        injected["t_s"] = emu.clock.now()
        injected["finished"] = _finished(tmp)
        injected["on"] = emu.generator.state.output
        spec = FaultSpec(kind, injected["t_s"], DURATIONS_S.get(kind))
        emu.start_fault(kind, spec.duration_s)
        if KINDS[kind].has_duration and math.isfinite(spec.end_s):
            threading.Timer(emu.clock.real_s(spec.end_s - spec.at_s), emu.end_fault, (kind,)).start()

    inject.kind = kind  # type: ignore[attr-defined]  # _arm reads the fault's kind off it
    if kind is not None:
        _arm(emu, phase, inject)
    t0 = time.monotonic()
    try:
        rig = emu.write_rig(tmp / "rig.toml")
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            rc = main(
                [
                    "run",
                    str(tmp / "p.toml"),
                    "--backend",
                    "hardware",
                    "--rig",
                    str(rig),
                    "--out",
                    str(tmp / "run"),
                    "--quiet",
                ]
            )
        wall_s = time.monotonic() - t0
        run = next((tmp / "run").iterdir())
        manifest = json.loads((run / "manifest.json").read_text())
        generator_on = emu.generator.state.output
    finally:
        stop_guardians("bench faults: the cell ended")  # before its generator goes for good
        emu.close()
    done = _finished(tmp)
    events = run_events(tmp)
    abandoned = [r for e in events if isinstance(r := read_record(e), RepeatAbandoned)]
    set_aside = [r for e in events if isinstance(r := read_record(e), PointRedone)]
    redone = len(abandoned) + sum(len(r.repeats) for r in set_aside)
    hard = sorted({g for r in abandoned for g in r.gates or []} | ({"outlier"} if set_aside else set()))
    soft = sorted(
        {g for r in steps_done(events) if isinstance(r, RepeatRecord) for g in r.quality_gates or []}
        | ({"scatter"} if any("scatter" in w for w in manifest.get("warnings") or []) else set())
        | ({"outlier"} if any("other repeats" in w for w in manifest.get("warnings") or []) else set())
    )
    gates = ",".join(hard) + ("+" + ",".join(soft) if soft else "")
    lost = len(set(injected.get("finished", [])) - set(done)) + (len(done) - len(set(done)))
    if manifest["status"] == "complete":
        ending = "flagged" if manifest.get("warnings") else "redone"
    else:
        ending = "stopped"
    if manifest["status"] == "complete":
        output = "off" if not generator_on else "UNSAFE"
    elif manifest.get("shaker_state") == "off":
        output = "off" if not generator_on else "UNSAFE"
    else:
        output = "unknown"
    if rc not in (0, 3) and manifest["status"] != "complete":
        ending = f"exit {rc}"
    if kind is not None and not injected:
        ending = f"{ending} (no fault)"
    to_off = None
    if injected:
        if not injected["on"]:
            to_off = 0.0
        else:
            offs = [t for t, on in changes if t >= injected["t_s"] and not on]
            to_off = offs[0] - injected["t_s"] if offs else None
    summary = pd.read_csv(run / "summary.csv") if (run / "summary.csv").exists() else None
    match = None
    if manifest["status"] == "complete" and clean_summary is not None and summary is not None:
        match = fluxes_agree(summary, clean_summary)
    flagged_points = (
        set() if summary is None else {int(p) for p, q in zip(summary["point"], summary["quality"]) if q != "ok"}
    )
    wrong_ok = 0 if clean_summary is None else len(wrong_kept_ok(kept_repeats(events), flagged_points, clean_summary))
    return {
        "ending": ending if rc in (0, 3) or manifest["status"] != "complete" else f"exit {rc}",
        "output": output,
        "to_off_s": to_off,
        "lost": lost,
        "redone": redone,
        "gates": gates,
        "wrong_ok": wrong_ok,
        "match": match,
        "summary": summary,
        "wall_s": wall_s,
    }


def kept_repeats(events) -> dict[tuple[int, int], RepeatRecord]:
    """The repeats a run's journal keeps at its end: each finished repeat, less those set aside
    (``point_redone``) until acquired again (``repeat_redone``)."""
    kept: dict[tuple[int, int], RepeatRecord] = {}
    for ev in events:
        rec = read_record(ev)
        if isinstance(rec, RepeatRecord):
            kept[rec.key] = rec
        elif isinstance(rec, PointRedone):
            for r in rec.repeats:
                kept.pop((rec.point, r), None)
    return kept


def wrong_kept_ok(kept: dict[tuple[int, int], RepeatRecord], flagged_points: set[int], clean_summary) -> list:
    """The kept repeats marked ``ok`` (they and their point not flagged) whose Φ is more than
    5 σ from the clean run's point, both referred to the bed-mass law's reference depth; σ the
    repeat's stated error, the world's repeat-to-repeat scatter and the clean point's error."""
    scatter = physics.ContinuumParameters().repeat_scatter_fraction
    clean = {}
    for p, f, layers, e in zip(
        clean_summary["point"],
        clean_summary["flux_kg_s"],
        clean_summary["bed_layers_mean"],
        clean_summary["flux_weighted_stderr_kg_s"],
    ):
        k = physics.bed_mass_factor(layers) if math.isfinite(layers) else 1.0
        clean[int(p)] = (f / k, e / k)
    out = []
    for (p, r), rec in sorted(kept.items()):
        if rec.quality != "ok" or p in flagged_points or p not in clean or rec.flux_kg_s is None:
            continue
        layers = rec.bed_layers_mean
        k = physics.bed_mass_factor(layers) if math.isfinite(layers) else 1.0
        flux, err = rec.flux_kg_s / k, float(rec.flux_stderr_kg_s or 0.0) / k
        ref, ref_err = clean[p]
        sigma = math.sqrt(err**2 + (scatter * ref) ** 2 + ref_err**2)
        if abs(flux - ref) > 5 * sigma:
            out.append((p, r, flux, ref))
    return out


def fluxes_agree(summary, clean_summary) -> bool:
    """Every point's Φ within 3 σ of the clean run's, both referred to the bed-mass law's depth
    (a recovery drains the bed: the redone repeat flows from a shallower bed). σ of a point is
    what its mean of n repeats is known to: the repeats' stated errors and the emulated world's
    repeat-to-repeat scatter (``repeat_scatter_fraction``) over √n; a standard deviation of two
    repeats would be no error bar (it was 0.02 % at one point of the clean run and 2.7 % at
    another)."""
    scatter = physics.ContinuumParameters().repeat_scatter_fraction

    def corrected(table):
        factor = [physics.bed_mass_factor(x) if math.isfinite(x) else 1.0 for x in table["bed_layers_mean"]]
        flux = table["flux_kg_s"] / factor
        sigma = [
            math.hypot(e / k, scatter * f / math.sqrt(n))
            for e, k, f, n in zip(table["flux_weighted_stderr_kg_s"], factor, flux, table["n_repeats"])
        ]
        return flux, sigma

    if len(summary) != len(clean_summary):  # zip would compare the common points only
        return False
    a, sa = corrected(summary)
    b, sb = corrected(clean_summary)
    return bool(all(abs(x - y) <= 3 * math.hypot(u, w) for x, y, u, w in zip(a, b, sa, sb)))


def run_events(tmp) -> list[dict]:
    """The journal so far of the run under ``tmp/run`` (complete lines only)."""
    out = []
    for path in (tmp / "run").glob("*/journal.jsonl"):
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:  # the line being written
                pass
    return out


def _finished(tmp) -> list[tuple[int, int]]:
    """(point, repeat) of every finished repeat journaled so far (a repeat twice: listed twice)."""
    return [r.key for r in steps_done(run_events(tmp)) if isinstance(r, RepeatRecord)]


def _arm(emu, phase, inject) -> None:
    """Inject when the run reaches ``phase``: during the operator's fill (``vessel-empty``: right
    after it, as a forgotten refill leaves the vessel), while point 1 settles,
    2.5 s into the second acquisition, or right after the first acquisition's stream ends."""
    if phase == "operator" and kind_is_operator(inject):
        inject()  # the run's first step is the operator's: absent from the start
        return
    if phase == "operator":
        perform = emu.operator.perform

        def performing(step):
            if inject.kind == "vessel-empty":  # a forgotten refill: the step confirmed, the vessel empty
                perform(step)
                inject()
                return
            inject()
            perform(step)

        emu.operator.perform = performing
        return
    commands = emu.balance.commands
    gen = emu.generator
    predicates = {
        "settling": lambda: (
            commands.count("SIR") == 2
            and "SI" in commands[_last(commands, "SIR") :]
            and gen.state.output
            and gen.state.frequency_hz == 100.0
        ),
        "acquiring": lambda: commands.count("SIR") >= 2,
        "between": lambda: commands.count("SIR") == 1 and "SI" in commands[_last(commands, "SIR") :],
    }
    delay_s = {"acquiring": 0.1}.get(phase, 0.0)

    def watch():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if predicates[phase]():
                time.sleep(delay_s)
                inject()
                return
            time.sleep(0.002)

    threading.Thread(target=watch, daemon=True).start()


def kind_is_operator(inject) -> bool:
    return getattr(inject, "kind", None) == "operator-absent"


def _last(items, value) -> int:
    return len(items) - 1 - items[::-1].index(value) if value in items else len(items)
