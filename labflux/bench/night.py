"""``labflux bench night``: a whole campaign over the emulated instruments at a high time scale,
faults injected about ``--faults-per-hour`` times a lab hour, run unattended; what recovery
made of each fault, and the summary against a clean reference.

The faults are drawn from ``--seed``: one in each slot of ``3600 / faults-per-hour`` seconds of
the plan's lab time less its operator steps (the emulated operator does them at once), at a
uniform time in the middle 80 % of its slot, of a kind drawn uniformly from the kinds the recovery policy lets a run go on after (``DRAWN_S``; the sensor
faults too with ``--skip-point-on-sensor-fault``, which writes that policy into the rig file).
The campaign runs over a fresh ``EmulatedRig`` with the faults at their rig times.

The clean reference (``--reference``): ``emulated`` (the default), a clean run over a fresh
``EmulatedRig`` at the same time scale, or ``sim``, the simulated backend's run of the protocol.
All are the same SimWorld (the continuum model, the default sim rig) but none repeats another's
draws: the emulated rig draws each repeat's bed state at the balance's tare (an abandoned
attempt's tare shifts every draw after it) and its settle times come from the Γ loop, so the
comparison is within the error bars: |ΔΦ| ≤ 3 σ with σ² the sum of the two points' squared
standard errors. The simulated run is not the same physics at a high time scale: each emulated
repeat lasts the software's own wall time times the scale longer (about 15 % of a 120 s repeat
at time x 100), so the bed between the plan's refills is shallower and Φ lower by the bed-mass
law (fig3 at x100: Φ 0.55 % below the simulated run's on average, mean z −0.53); a clean
emulated run has the same bias, so it is the reference that isolates what the faults did.
"""

from __future__ import annotations

import contextlib
import io
import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from labflux.backends import open_backend
from labflux.cli import main
from labflux.errors import RigFault, UserError
from labflux.protocol.plan import AcquireStep, make_plan
from labflux.protocol.spec import load_protocol
from labflux.safety.guardian import stop_guardians
from labflux.shipped import resolve_protocol
from labflux.sim.emulated_rig import EmulatedRig
from labflux.sim.rig_faults import FaultSpec
from labflux.store.journal import read_journal
from labflux.store.reader import read_manifest
from labflux.store.records import (
    Event,
    OperatorStepExtra,
    RepeatAbandoned,
    RepeatRecord,
    SkippedRepeat,
    read_record,
    steps_done,
)

#: kinds the draw takes, with the rig seconds each lasts (None: a kind without a duration)
DRAWN_S = {
    "balance-drop": 5.0,
    "balance-silence": 10.0,
    "balance-garbage": None,
    "scope-drop": 5.0,
    "operator-absent": 60.0,
}
#: drawn with ``--skip-point-on-sensor-fault`` (the point is skipped, the run goes on)
SENSOR_S = {"sensor-dead": 10.0, "sensor-drift": 10.0}
#: kinds left out of the draw, and why (docs/hardware.md, "Recovery")
EXCLUDED = {
    "balance-overload": "not a lost link: the policy stops the run (a person must look at the pan)",
    "generator-drop": "the generator unreachable is the dangerous case: the run stops once its output is confirmed off",
    "generator-hang": "as generator-drop (a hang within the link's timeout is only a slow reply)",
    "generator-error": "an error the generator reports stops the run",
    "balance-stuck": "plausible bad data, not a lost link: the quality gates redo the repeat once, then stop the "
    "run (labflux bench faults measures them)",
    "collector-miss": "plausible bad data: the model band asks the operator to look and redoes the repeat once, "
    "the scatter gate redoes an outlier (labflux bench faults measures them)",
    "vessel-empty": "a forgotten refill: the quality gates stop the run (labflux bench faults measures them)",
}
SENSOR_EXCLUDED = (
    "stops the point and the run ([recovery] skip_point_on_sensor_fault = false); "
    "--skip-point-on-sensor-fault draws them"
)
SIGMAS = 3.0
#: the collector's headroom the plan keeps (``[balance] load_margin_fraction``, default 0.05):
#: the emulated repeats take the software's own wall time (the Γ loop's updates, a stream's
#: end, the files) times the time scale longer than planned, 15–30 % of a 120 s repeat at
#: time x 100, and the grains keep falling meanwhile; with the default margin the collector
#: passes the balance's capacity before the planned emptying (an overload stops the run)
LOAD_MARGIN_FRACTION = 0.3
#: rig seconds after a fault's end within which an abandoned attempt is put down to it (a port
#: that dropped between repeats is found at the next tare)
ATTRIBUTE_S = 300.0
#: and before its start (the journal's and the faults' times are both the world's clock: a
#: fault's effects are put down to it from a little before it was logged)
CLOCK_OFFSET_S = 60.0


def draw_faults(lab_s: float, per_hour: float, kinds: dict, seed: int) -> list:
    """``FaultSpec``s about ``per_hour`` a lab hour over ``lab_s``: one a slot, reproducible."""
    n = int(round(lab_s / 3600.0 * per_hour))
    if n <= 0:
        return []
    rng = np.random.default_rng(seed)
    slot_s = lab_s / n
    names = sorted(kinds)
    out = []
    for k in range(n):
        kind = names[int(rng.integers(len(names)))]
        at_s = (k + rng.uniform(0.1, 0.9)) * slot_s
        out.append(FaultSpec(kind, round(at_s, 1), kinds[kind]))
    return out


def night_bench(args) -> int:
    if not (math.isfinite(args.time_scale) and 1 <= args.time_scale <= 1000):
        raise UserError(f"--time-scale must be in [1, 1000] (got {args.time_scale:g})")
    if not (math.isfinite(args.faults_per_hour) and 0 <= args.faults_per_hour <= 120):
        raise UserError(f"--faults-per-hour must be in [0, 120] (got {args.faults_per_hour:g})")
    protocol_path, plan = _plan(args.protocol)
    kinds = {**DRAWN_S, **(SENSOR_S if args.skip_point_on_sensor_fault else {})}
    lab_s = plan.duration_s - plan.operator_total_s
    faults = draw_faults(lab_s, args.faults_per_hour, kinds, args.seed)
    p = plan.protocol
    print(
        f"protocol {p.name}: {len(plan.points)} points x {p.repeats} repeats x {p.acquisition_s:g} s, "
        f"{lab_s:,.0f} s of lab time planned without the operator's steps ({lab_s / 3600:.2f} h)"
    )
    print(
        f"time x {args.time_scale:g}, seed {args.seed}: {len(faults)} faults "
        f"({args.faults_per_hour:g} a lab hour) drawn from {', '.join(sorted(kinds))}"
    )
    excluded = {**EXCLUDED, **({} if args.skip_point_on_sensor_fault else dict.fromkeys(SENSOR_S, SENSOR_EXCLUDED))}
    for kind, why in excluded.items():
        print(f"  not drawn: {kind}: {why}")
    print(
        f"the rig file keeps {LOAD_MARGIN_FRACTION:.0%} of the balance's capacity free (default 5 %): each "
        "emulated repeat lasts the software's wall time x the time scale longer than planned"
    )
    with contextlib.ExitStack() as stack:
        if args.out:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
        else:
            out = Path(tempfile.mkdtemp(prefix="labflux-bench-night-"))
            stack.callback(shutil.rmtree, out, True)
        night = _campaign(
            protocol_path, plan, args.time_scale, args.seed, faults, args.skip_point_on_sensor_fault, out / "night"
        )
        _report_night(night, faults, args.time_scale)
        if night["summary"] is None:
            return 1
        if args.reference == "sim":
            reference = _sim_reference(protocol_path, out / "reference")
            print(
                f"reference: the simulated backend's run of {p.name} (same SimWorld and model; its own draws), "
                f"{reference['wall_s']:.1f} s wall"
            )
        else:
            reference = _campaign(
                protocol_path, plan, args.time_scale, args.seed, [], args.skip_point_on_sensor_fault, out / "reference"
            )
            print(
                f"reference: a clean emulated run at time x {args.time_scale:g}: {reference['outcome']}, "
                f"{reference['wall_s']:.0f} s wall, {reference['abandoned']} attempts abandoned"
            )
        agree = _compare(night["summary"], reference["summary"])
        if args.out:
            print(f"run folders: {out}")
    ok = (
        night["outcome"] == "complete"
        and night["lost"] == 0
        and night["duplicated"] == 0
        and not night["no_flow"]
        and agree
    )
    return 0 if ok else 1


def _plan(name_or_path):
    path = resolve_protocol(name_or_path)
    backend = open_backend("sim")  # the emulated rig's world is the default sim rig's
    return path, make_plan(load_protocol(path), backend.spec, backend.planning_flux_model())


def _quiet_main(argv) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, err.getvalue()


def _campaign(protocol_path, plan, time_scale, seed, faults, skip_sensor, out) -> dict:
    out.mkdir(parents=True)
    t0 = time.monotonic()
    # the faults' times count from the run's first operator step, not the emulators' start: on a
    # busy machine opening the instruments took longer than the first fault's 55 rig s (x 100),
    # and a scope dropped while the run identified it stopped the night before it began
    emu = EmulatedRig(
        time_scale=time_scale,
        seed=seed,
        faults=faults,
        load_margin_fraction=LOAD_MARGIN_FRACTION,
        faults_from_first_step=True,
    )
    try:
        rig = emu.write_rig(out / "rig.toml")
        if skip_sensor:
            rig.write_text(rig.read_text() + "\n[recovery]\nskip_point_on_sensor_fault = true\n")
        rc, err = _quiet_main(
            [
                "run",
                str(protocol_path),
                "--backend",
                "hardware",
                "--rig",
                str(rig),
                "--out",
                str(out / "run"),
                "--quiet",
            ]
        )
        lab_s = emu.clock.now()
        generator_on = emu.generator.state.output
        fault_log = list(emu.fault_log)
        faults_t0_s = emu.faults_t0_s
    finally:
        stop_guardians("bench night: the night ended")  # before its generator goes for good
        emu.close()
    wall_s = time.monotonic() - t0
    runs = sorted((out / "run").glob("*/manifest.json"))
    if not runs:
        raise RigFault(f"the run over the emulators did not start (exit {rc}): {err.strip()[-500:]}")
    run = runs[0].parent

    manifest = read_manifest(run)

    events = read_journal(run / "journal.jsonl")
    records = [read_record(e) for e in events]
    repeats = [r for r in steps_done(events) if isinstance(r, RepeatRecord)]
    done = [r.key for r in repeats]
    skipped = {(r.point, r.repeat) for r in steps_done(events) if isinstance(r, SkippedRepeat)}
    extra = [r for r in records if isinstance(r, OperatorStepExtra)]
    planned = {(s.point, s.repeat) for s in plan.steps if isinstance(s, AcquireStep)}
    missing_files = [pr for pr in set(done) if not (run / "data" / f"p{pr[0]:03d}_r{pr[1]:02d}.csv").exists()]
    summary = pd.read_csv(run / "summary.csv") if manifest["status"] == "complete" else None
    return {
        "outcome": manifest["status"],
        "rc": rc,
        "err": err,
        "shaker_state": manifest.get("shaker_state"),
        "generator_on": generator_on,
        "events": events,
        "fault_log": fault_log,
        "faults_t0_s": faults_t0_s,
        "lab_s": lab_s,
        "wall_s": wall_s,
        "planned": len(planned),
        "finished": len(set(done)),
        "skipped": sorted(skipped),
        "lost": len(planned - set(done) - skipped) + len(missing_files),
        "duplicated": len(done) - len(set(done)),
        "abandoned": sum(1 for r in records if isinstance(r, RepeatAbandoned)),
        "summary": summary,
        "no_flow": [r.key for r in repeats if not r.flux_kg_s > 0],  # a vessel run dry
        "extra_steps": [r.message for r in extra],
        "extra_kinds": [(r.kind, "empty the collector" in r.message.lower()) for r in extra],
    }


def _sim_reference(protocol_path, out) -> dict:
    t0 = time.monotonic()
    rc, err = _quiet_main(["run", str(protocol_path), "--out", str(out), "--quiet"])
    if rc != 0:
        raise RigFault(f"the simulated reference run failed (exit {rc}): {err.strip()[-300:]}")
    run = next(out.iterdir())
    return {"summary": pd.read_csv(run / "summary.csv"), "wall_s": time.monotonic() - t0}


def _abandoned(events) -> list[RepeatAbandoned]:
    return [r for e in events if isinstance(r := read_record(e), RepeatAbandoned)]


def _within(rig_t_s, t_s, until_s) -> bool:
    return t_s <= (rig_t_s or -1) < until_s


def _what_recovery_did(events, t_s, until_s) -> str:
    """The journal's account of the faults between rig times ``t_s`` and ``until_s``."""
    abandoned = [r for r in _abandoned(events) if _within(r.rig_t_s, t_s, until_s)]
    # ``log`` lines are the store's, untyped (``labflux.running.runlog``): level, logger, message, rig_t_s
    logged = [e for e in events if e.get("event") == Event.LOG and _within(e.get("rig_t_s"), t_s, until_s)]
    if abandoned:
        parts = []
        for r in abandoned:
            fault = r.fault.split(":")[0]
            if r.recovery == "skip_point":
                parts.append(f"p{r.point} r{r.repeat} abandoned ({fault}), point {r.point} skipped")
            else:
                parts.append(f"p{r.point} r{r.repeat} abandoned ({fault}), {r.recovery}")
        return "; ".join(parts)
    waited = [e for e in logged if "operator" in e.get("message", "").lower()]
    if waited:
        return f"no repeat abandoned; the run waited for the operator ({len(waited)} log records)"
    warned = f"; {len(logged)} warnings logged" if logged else ""
    return "no repeat abandoned (the faulty part was not in use)" + warned


def _report_night(night, faults, time_scale) -> None:
    started = [t for t, _, what in night["fault_log"] if what == "start"]
    print(f"{'#':>3s} {'fault':16s} {'rig t (s)':>10s} {'lasts (s)':>9s}  what recovery did")
    windows = []  # (from, until) rig s of each injected fault's consequences
    t0 = night["faults_t0_s"]  # the world's time the faults' times count from (the run's first step)
    for i, f in enumerate(faults):
        injected = i < len(started)
        at_s = t0 + f.at_s  # the world's time (the journal's clock)
        until = min(
            t0 + faults[i + 1].at_s if i + 1 < len(faults) else math.inf, at_s + (f.duration_s or 0.0) + ATTRIBUTE_S
        )
        if injected:
            windows.append((at_s - CLOCK_OFFSET_S, until))
        what = (
            _what_recovery_did(night["events"], at_s - CLOCK_OFFSET_S, until)
            if injected
            else "not reached (the run had ended)"
        )
        lasts = "—" if f.duration_s is None else f"{f.duration_s:g}"
        print(f"{i:>3d} {f.kind:16s} {at_s:>10.1f} {lasts:>9s}  {what}")
    state = {True: "the emulated generator's output ON", False: "the emulated generator's output off"}
    print(
        f"outcome: {night['outcome']} (exit {night['rc']}), output {night['shaker_state'] or 'off'} as labflux "
        f"recorded it, {state[night['generator_on']]}"
    )
    if night["outcome"] != "complete":
        print("  " + night["err"].strip().replace("\n", "\n  ")[-2000:])
    unattributed = [r for r in _abandoned(night["events"]) if not any(_within(r.rig_t_s, a, b) for a, b in windows)]
    if unattributed:
        print(
            f"abandoned with no injected fault shortly before: {len(unattributed)} ("
            + "; ".join(f"p{r.point} r{r.repeat} at {r.rig_t_s} s: {r.fault[:150]}" for r in unattributed)
            + ")"
        )
    skipped_points = sorted({p for p, _ in night["skipped"]})
    print(
        f"repeats: {night['finished']} finished of {night['planned']} planned, {night['abandoned']} attempts "
        f"abandoned and redone or skipped, {len(night['skipped'])} skipped"
        + (f" (points {', '.join(map(str, skipped_points))})" if skipped_points else "")
        + f"; finished repeats lost {night['lost']}, duplicated {night['duplicated']}"
    )
    print(
        f"finished repeats with no flow (a vessel run dry): {len(night['no_flow'])}"
        + (f" ({', '.join(f'p{p} r{r}' for p, r in night['no_flow'])})" if night["no_flow"] else "")
        + f"; extra operator steps before a repeat: {len(night['extra_steps'])}"
        + (f" ({_step_counts(night['extra_kinds'])})" if night["extra_steps"] else "")
    )
    print(
        f"lab time {night['lab_s']:,.0f} s on the rig clock ({night['lab_s'] / 3600:.2f} h), "
        f"{night['wall_s']:.0f} s wall ({night['lab_s'] / night['wall_s']:.0f} x real time at time x {time_scale:g})"
    )


def _step_counts(kinds) -> str:
    refills = sum(1 for kind, _ in kinds if kind == "refill")
    empties = sum(1 for _, empties in kinds if empties)
    return f"{refills} refills, {empties} with the collector emptied"


def _compare(night, reference) -> bool:
    """Per point: Φ of the night's run against the reference's, within SIGMAS of the two
    standard errors combined. Prints the table; True when every point measured in both agrees."""
    if reference is None:  # the reference run ended without a summary
        print("the reference run wrote no summary: not compared")
        return False
    if len(night) != len(reference):  # row k of one is point k of the other, or nothing compares
        print(f"the night's summary has {len(night)} points and the reference's {len(reference)}: not compared")
        return False
    print(f"{'point':>5s} {'f (Hz)':>7s} {'Γ':>5s} {'Φ night (g/s)':>16s} {'Φ reference (g/s)':>20s} {'z':>6s}")
    agree = n = 0
    worst = 0.0
    zs = []
    for (_, a), (_, b) in zip(night.iterrows(), reference.iterrows()):
        sigma = math.hypot(a["flux_sem_kg_s"], b["flux_sem_kg_s"])
        z = (a["flux_kg_s"] - b["flux_kg_s"]) / sigma if sigma > 0 else math.nan
        if math.isfinite(z):
            zs.append(z)
            n += 1
            agree += abs(z) <= SIGMAS
            worst = max(worst, abs(z))
        f = "—" if not a["vibrated"] else f"{a['frequency_hz']:.1f}"
        g = "—" if not a["vibrated"] else f"{a['gamma']:g}"
        mark = "" if not math.isfinite(z) or abs(z) <= SIGMAS else "  <- outside"
        print(
            f"{int(a['point']):>5d} {f:>7s} {g:>5s} {a['flux_kg_s'] * 1e3:>8.4f} ± {a['flux_sem_kg_s'] * 1e3:.4f}"
            f" {b['flux_kg_s'] * 1e3:>11.4f} ± {b['flux_sem_kg_s'] * 1e3:.4f} {z:>6.2f}{mark}"
        )
    unmeasured = len(night) - n
    mean_z = sum(zs) / len(zs) if zs else math.nan
    print(
        f"agreement: {agree} of {n} points within {SIGMAS:g} σ (max |z| {worst:.2f}, mean z {mean_z:+.2f})"
        + (f"; {unmeasured} without a standard error in one run (skipped or one repeat)" if unmeasured else "")
    )
    return agree == n
