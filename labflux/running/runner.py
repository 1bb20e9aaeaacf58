"""Run a plan on a rig: settle → tare → acquire → store, with a journal, resume and safe shutdown.

Whatever ends a run — the last step, Ctrl-C, a fault, any exception — the shaker is ramped
down and switched off, the open files are closed (a partial repeat stays as ``.csv.part``),
and the manifest says how the run ended.

The ``Runner`` is the acquisition loop (``run``, ``_acquire``) and the run's reporting (the
summary and manifest at its end, the progress display, the design's notes); its other jobs are
named parts, one module each: ``journal`` (the manifest and resume), ``recovery`` (a repeat
redone after a fault), ``operator_steps`` and ``shutdown`` (safe shutdown, SIGTERM as Ctrl-C).
"""

from __future__ import annotations

import math

import numpy as np

from labflux import physics
from labflux.analysis.flux import fit_flux
from labflux.hal import OperatorStep, Rig, SettleCriteria
from labflux.protocol import labtime
from labflux.protocol.plan import AcquireStep, Plan
from labflux.protocol.summary import summary_rows
from labflux.running.bed import BedDepth
from labflux.running.journal import JournalAndResume
from labflux.running.operator_steps import OperatorSteps
from labflux.running.progress import NullProgress
from labflux.running.quality import QualityGates
from labflux.running.recovery import Recovering
from labflux.running.runlog import log
from labflux.running.shutdown import SafeShutdown, sigterm_as_interrupt
from labflux.running.world_check import WorldCheck
from labflux.store import RunStore, utc_now
from labflux.store.records import RepeatRecord, RunBegun, record_event


#: loop updates a settle makes over emulators before its timeout may fail it (``SettleCriteria``)
SERVED_CLOCK_SETTLE_UPDATES = 40


class Runner(JournalAndResume, Recovering, OperatorSteps, SafeShutdown, QualityGates, WorldCheck):
    def __init__(self, plan: Plan, rig: Rig, store: RunStore, progress=None, notify=None, watchdog=None):
        """``notify(status)``: told when the run waits for a person (``waiting-for-operator``);
        ``watchdog``: a ``labflux.running.watchdog.Watchdog`` the run beats at every step and
        chunk (started and stopped here)."""
        self.plan = plan
        self.notify = notify or (lambda status: None)
        self.watchdog = watchdog
        self.rig = rig
        self.store = store
        self.progress = progress or NullProgress()
        self.settle = SettleCriteria(
            tolerance_db=plan.protocol.settle.tolerance_db,
            hold_s=plan.protocol.settle.hold_s,
            timeout_s=plan.protocol.settle.timeout_s,
            # over emulators (a served rig clock) sped up on a busy machine, the timeout's rig
            # seconds passed in a few loop updates: the loop looks this often first
            min_updates=SERVED_CLOCK_SETTLE_UPDATES if hasattr(rig.clock, "holding") else 0,
        )
        self.repeats: dict[tuple[int, int], RepeatRecord] = {}
        self._segment = 0  #: resumes before this attempt (journal.py counts them)
        #: point → (step, repeats still to redo) of a point being redone whole (journal.py)
        self._pending_redos: dict[int, tuple[int, list[int]]] = {}
        self._lab_done_s = 0.0  #: lab time of the steps finished before this attempt (resume)
        self.bed = BedDepth(rig, plan.vessel_diameter_m)
        self._writer = None
        self._t0_s = 0.0  #: the rig time the m(t) being acquired counts from
        #: rig seconds the last repeats took, drive to last reading (``_top_up`` plans with the longest)
        self._repeat_rig_s: list[float] = []
        #: the runner's last word to the shaker was drive (not stop): were it found off, something
        #: switched it off at once, without the ramp down (the Γ loop on a fault, or a recovery)
        self._commanded_on = False
        self._skipped_points: dict[int, str] = {}  #: point → why its remaining repeats were skipped
        #: how the rig was left when the run stopped early, in words (only what was confirmed)
        self.shutdown_summary = ""
        #: the run's quality warnings at its end (flagged repeats and points, then the count)
        self.warnings: list[str] = []

    # -- the run ------------------------------------------------------------------------------
    def run(self, resume: bool = False) -> list[dict]:
        store, rig, plan = self.store, self.rig, self.plan
        if resume:
            self._rewind_to_damaged()
        start = self._replay_journal() if resume else 0
        self._first_new_step = start
        begun = RunBegun(first_step=start, n_steps=len(plan.steps), resumed=resume)  # with the schema it writes
        store.journal(record_event(begun), **begun.fields())
        log.info("%s %s on the %s backend: step %d of %d, %d acquisitions planned", record_event(begun),
                 plan.protocol.name, rig.backend, start, len(plan.steps), plan.n_acquisitions)
        manifest = store.read_manifest()
        recorded = dict(manifest)  #: as the last attempt left it (the world check compares with it)
        if resume:  # how the last attempt ended is history (the journal keeps it), not this run's state
            for stale in ("reason", "shaker_state", "finished_utc"):
                manifest.pop(stale, None)
            manifest["resumed_utc"] = utc_now()
        store.write_manifest({**manifest, "status": "running"})
        self.progress.start(plan, done_lab_s=self._lab_done_s)
        if self.watchdog is not None:
            self.watchdog.start()
        try:
            with sigterm_as_interrupt():
                if resume:  # hardware: the instruments, the collector and the operator's word first
                    self._check_world(recorded)
                    self._finish_pending_redos()  # a point being redone whole when the run stopped
                i = start
                while i < len(plan.steps) or self._extend():
                    step = plan.steps[i]
                    if isinstance(step, OperatorStep):
                        self._operator(i, step)
                    else:
                        self._acquire_recovering(i, step)
                        self._redo_point_if_discontinuous(i, step)  # repeats across a resume must agree
                    i += 1
                self._beat("stopping the shaker", stoppable=False)
                rig.shaker.stop()
                self._commanded_on = False
                # the run's end is written inside: a full disk here fails the run like any fault
                rows = summary_rows(plan, self.repeats)
                store.write_summary(rows, tuple(plan.protocol.metadata))
                self.warnings = self._quality_report(rows)  # quality gates: the flagged repeats and points
                design = {"design": plan.design.outcomes, "n_points": len(plan.points),
                          "n_acquisitions": plan.n_acquisitions, "estimated_lab_s": plan.duration_s} if plan.adaptive else {}
                store.update_manifest(status="complete", finished_utc=utc_now(), warnings=self.warnings, **design)
                # last: the journal ends with how the run ended
                store.journal("finished", sync=True, **({"warnings": self.warnings} if self.warnings else {}))
        except BaseException as exc:
            self._beat("shutting down", stoppable=False)
            self._shutdown(exc)
            raise
        finally:
            self.progress.stop()
            if self.watchdog is not None:
                self.watchdog.stop()
        log.info("complete: %d points, summary written%s", len(rows),
                 f"; {self.warnings[-1]}" if self.warnings else "")
        store.close()
        rig.close()
        return rows


    def _extend(self) -> bool:
        """An adaptive plan's next acquisitions (journaled before they run); False when there
        are none: a fixed plan's end, or the design finished."""
        decision = self.plan.extend(self.repeats)
        if decision is None:
            return False
        self.store.journal("designed", sync=True, **decision)
        # what is planned now, for the live view and for ``labflux runs``
        self.store.update_manifest(n_points=len(self.plan.points), n_acquisitions=self.plan.n_acquisitions,
                                   estimated_lab_s=self.plan.duration_s)
        alpha, rel = decision.get("alpha"), decision.get("alpha_rel_error")
        where = f"α = {alpha:.4g} ± {rel * 100:.2f} %" if alpha is not None and rel is not None else "α not fitted yet"
        placed = ", ".join(f"point {p['point']} ({_drive_text(p)}) × {p['repeats']}" for p in decision["placements"])
        text = f"design: {where}; {decision['action'].replace('_', ' ')}" + (f": {placed}" if placed else "")
        if decision.get("reason"):
            text += f" — {decision['reason']}"
        log.info("%s", text)
        self.progress.note(text)
        self.progress.plan_extended(self.plan)
        return bool(decision["placements"]) or self._extend()

    def _beat(self, phase: str, stoppable: bool = True) -> None:
        if self.watchdog is not None:
            self.watchdog.beat(phase)
        if stoppable:  # a stop asked from another process (labflux stop): here, as Ctrl-C (shutdown.py)
            self._stop_if_asked()


    def _acquire(self, i: int, step: AcquireStep, event: str = "step_done") -> None:
        """One repeat: settle, tare, stream, fit, gate, store; journaled as ``event``
        (``repeat_redone`` for a repeat of a point redone whole after a resume)."""
        rig, plan = self.rig, self.plan
        point = plan.points[step.point]
        proto = plan.protocol
        rig.seed_repeat((proto.seed, point.index, step.repeat))
        started_s = rig.clock.now()
        self.progress.repeat_started(point, step.repeat)
        self._beat(f"settling point {point.index} repeat {step.repeat}")
        settle = None
        if point.vibrated:
            self._commanded_on = True
            rig.shaker.drive(point.frequency_hz, point.gamma)
            settle = rig.shaker.wait_settled(self.settle)
            log.info("point %d repeat %d: Γ settled at %g in %.2f s (sensors %.4g, %.4g)", point.index, step.repeat,
                     point.gamma, settle.elapsed_s, settle.gamma_a, settle.gamma_b)
        else:
            if rig.shaker.driven:
                rig.shaker.stop()
            self._commanded_on = False
        rig.balance.tare()
        start_utc = utc_now()
        layer_kg = self.bed.layer_kg(point.setup)
        bed_start_kg = self.bed.now_kg()
        metadata = {**point.parameters(), "repeat": step.repeat, "seed": proto.seed, "start_utc": start_utc,
                    "acquisition_s": proto.acquisition_s, "transient_s": proto.transient_s,
                    "rate_hz": rig.balance.rate_hz, "backend": rig.backend,
                    "bed_start_kg": _finite_or_none(bed_start_kg),
                    "bed_start_layers": _finite_or_none(bed_start_kg / layer_kg)}
        writer = self.store.repeat_writer(point.index, step.repeat, metadata,
                                          flush_after_s=getattr(rig, "chunk_flush_after_s", 0.0))
        self._writer = writer
        t0 = rig.clock.now()
        self._t0_s = t0
        gamma_sum = 0.0
        gamma_n = 0
        shown_s = 0.0  #: lab time of this repeat the progress was told of so far
        phase = f"acquiring point {point.index} repeat {step.repeat}"
        vibrated, period_s = point.vibrated, 1.0 / rig.balance.rate_hz
        self._beat(phase)
        for block in rig.balance.stream(proto.acquisition_s, rig.stream_chunk_s):
            self._beat(phase)
            # Γ is read once a chunk and held over the chunk's samples; gamma_t_s says when
            if vibrated:
                vib = rig.accelerometers.read()
                ga, gb, gt = vib.gamma_a, vib.gamma_b, vib.t_s - t0
                gamma_sum += vib.gamma_mean
                gamma_n += 1
            else:  # no reading is taken of a vessel at rest
                ga = gb = gt = float("nan")
            writer.append((block.t_s - t0).round(6), block.mass_kg, block.stable, ga, gb, round(gt, 6))
            chunk_s = float(block.t_s[-1] - block.t_s[0]) + period_s
            self.progress.advance(chunk_s)
            shown_s += chunk_s
        data = writer.arrays()
        fit = fit_flux(data["t_s"], data["mass_kg"], proto.transient_s,
                       grain_kg=physics.grain_mass_kg(point.setup.grain_diameter_m, point.setup.particle_density_kg_m3))
        gamma_measured = gamma_sum / gamma_n if gamma_n else 0.0
        collected_kg = float(data["mass_kg"][-1]) if len(data["mass_kg"]) else 0.0
        ended_s = t0 + float(data["t_s"][-1]) if len(data["t_s"]) else None
        # quality gates, before the repeat counts (a hard failure raises QualityFault: set aside)
        findings = self._gate_repeat(point, data, fit, self.bed.vessel_kg - collected_kg, self.bed.known_kg(), layer_kg)
        bed_end_kg = self.bed.acquisition_done(collected_kg, fit.flux_kg_s, ended_s)
        if ended_s is not None:  # drive to the last reading (not the fit after it: wall time, scaled over emulators)
            self._repeat_rig_s = [*self._repeat_rig_s[-4:], ended_s - started_s]
        fit_fields = {"flux_kg_s": fit.flux_kg_s, "flux_stderr_kg_s": fit.stderr_kg_s,
                      "flux_random_walk_kg2_s": fit.random_walk_kg2_s, "flux_white_noise_kg": fit.white_noise_kg,
                      "flux_outliers": fit.n_outliers}
        bed_fields = {"bed_start_kg": metadata["bed_start_kg"], "bed_end_kg": _finite_or_none(bed_end_kg),
                      "bed_start_layers": metadata["bed_start_layers"],
                      "bed_end_layers": _finite_or_none(bed_end_kg / layer_kg)}
        quality_fields = {"quality": "flagged" if findings else "ok", "quality_notes": [f.text for f in findings],
                          "quality_gates": [f.gate for f in findings]}
        # written beside its place, journaled, then put in place: a file in place is a journaled
        # repeat, which --resume never acquires again (issue 21 §2)
        writer.prepare(durable=rig.durable, extra_metadata={**fit_fields, "gamma_measured": gamma_measured, **bed_fields,
                                                             **quality_fields})
        record = {
            "step": i, "kind": "acquire", "point": point.index, "repeat": step.repeat,
            **fit_fields,
            "gamma_measured": gamma_measured if point.vibrated else None,
            "settle_s": settle.elapsed_s if settle else None, "n_samples": int(len(data["t_s"])),
            "file": writer.stem, "start_utc": start_utc, **bed_fields, **quality_fields,
            "collector_reading_kg": collected_kg,  #: the balance's last reading (this tare): a resume compares
            "segment": self._segment,  #: resumes before it: repeats of another segment are tested
        }
        self.repeats[(point.index, step.repeat)] = RepeatRecord.from_fields(record)
        self.store.journal(event, sync=rig.durable, **record, **self._bed_estimate(), rig_state=rig.snapshot())
        writer.commit()
        self._writer = None
        # the rest of the repeat's lab time (settle, tare), as ``labflux watch`` counts it from the record
        self.progress.advance(labtime.finished_step_s(self.repeats[(point.index, step.repeat)], proto.acquisition_s)
                              - shown_s)
        self._warn_findings(point.index, step.repeat, findings)
        self.progress.repeat_done(point, step.repeat, fit.flux_kg_s)
        log.info("point %d repeat %d: Φ = %.4f ± %.4f g/s (%s)", point.index, step.repeat, fit.flux_kg_s * 1e3,
                 fit.stderr_kg_s * 1e3, writer.stem)


def _drive_text(placement: dict) -> str:
    if not placement["gamma"]:
        return "Φ0"
    return f"v_max {placement['vmax_m_s']:.3g} m/s, Γ {placement['gamma']:g}"


def _finite_or_none(x: float) -> float | None:
    """NaN (a bed no fill was confirmed for) is not JSON: journal it as null."""
    return float(x) if math.isfinite(x) else None


