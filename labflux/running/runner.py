"""Run a plan on a rig: the executor. Each step kind of the plan maps to a handler (an
``AcquireStep`` to the recovering acquisition, an ``OperatorStep`` to the operator steps); the
handlers share the run's state (``RunState``) and name their collaborators (the plan, the rig,
the store, the progress display, the heartbeat); none reads another's attributes.

Whatever ends a run — the last step, Ctrl-C, a fault, any exception — the shaker is ramped
down and switched off, the open files are closed (a partial repeat stays as ``.csv.part``),
and the manifest says how the run ended (``shutdown``).

The parts, one module each: ``acquisition`` (settle and tare, stream, fit-gate-record),
``recovery`` (the redo policy: faults and hard gates), ``point_redo`` (a point's repeats that
disagree across a resume), ``scatter_gate`` (a repeat far from its point's others, redone),
``operator_steps``, ``quality`` (the gates), ``world_check`` (a hardware resume), ``resume``
(replaying the journal), ``shutdown``, ``heartbeat``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from labflux.hal import OperatorStep, Rig
from labflux.protocol.plan import AcquireStep, Plan
from labflux.protocol.summary import summary_rows
from labflux.running.acquisition import Acquisition
from labflux.running.bed import BedDepth
from labflux.running.heartbeat import Heartbeat
from labflux.running.notify import Notifications, NullNotifications, StepDueNotices
from labflux.running.operator_steps import OperatorSteps
from labflux.running.point_redo import PointRedo
from labflux.running.progress import NullProgress
from labflux.running.quality import QualityGates
from labflux.running.recovery import RecoveringAcquisition
from labflux.running.resume import Resume
from labflux.running.runlog import log
from labflux.running.scatter_gate import ScatterGate
from labflux.running.shutdown import Shutdown, sigterm_as_interrupt
from labflux.running.state import RunState
from labflux.running.world_check import WorldCheck
from labflux.store import RunStore, utc_now
from labflux.store.records import SCHEMA_VERSION, Designed, RunBegun, RunFinished


class Runner:
    def __init__(self, plan: Plan, rig: Rig, store: RunStore, progress=None, notify=None, watchdog=None, guardian=None):
        """``notify(status)``: told when the run waits for a person (``waiting-for-operator``);
        ``watchdog``: a ``Watchdog`` the run beats at every step and chunk (started and stopped here);
        ``guardian``: the shaker's guardian's handle, beaten with it (its end is the session's)."""
        self.plan, self.rig, self.store = plan, rig, store
        self.progress = progress or NullProgress()
        notify = notify or NullNotifications()
        self.state = RunState(bed=BedDepth(rig, plan.vessel_diameter_m))
        self.heartbeat = Heartbeat(watchdog, guardian)
        #: the notice of each operator step ahead of it (``[notify] step_due_min``), at every step and beat
        self.due = StepDueNotices(plan, rig.clock.now, notify) if isinstance(notify, Notifications) else None
        if self.due is not None:
            self.heartbeat.listeners.append(self.due.tick)
        parts = (plan, rig, store, self.state)
        gates = QualityGates(plan, rig, self.state)
        self.gates = gates
        self.operator = OperatorSteps(*parts, self.progress, self.heartbeat, notify)
        acquisition = Acquisition(*parts, gates, self.progress, self.heartbeat)
        self.acquire = RecoveringAcquisition(acquisition, self.operator, *parts, self.progress, self.heartbeat)
        self.point_redo = PointRedo(self.acquire, plan, store, self.state)
        self.scatter_gate = ScatterGate(self.point_redo, *parts)
        self.world_check = WorldCheck(*parts, self.progress, self.heartbeat, notify)
        self.resume = Resume(plan, rig, store, self.state, self.progress)
        self.shutdown = Shutdown(plan, rig, store, self.state, self.heartbeat)
        #: the command table: a plan step's type → its handler
        self.handlers: dict[type, Callable[[int, Any], None]] = {
            AcquireStep: self._acquire_step,
            OperatorStep: self.operator,
        }

    # what the session reads once the run ended (and the stop listener calls)
    @property
    def shutdown_state(self) -> str | None:
        return self.state.shutdown_state

    @property
    def shutdown_summary(self) -> str:
        return self.state.shutdown_summary

    @property
    def shutdown_error(self) -> str:
        return self.state.shutdown_error

    @property
    def warnings(self) -> list[str]:
        return self.state.warnings

    def request_stop(self, request: dict) -> None:
        """Stop at the next beat, as Ctrl-C would (called from the stop listener's thread)."""
        self.heartbeat.request_stop(request)

    # -- the run ------------------------------------------------------------------------------
    def run(self, resume: bool = False) -> list[dict]:
        store, rig, plan, state = self.store, self.rig, self.plan, self.state
        if resume:
            self.resume.rewind_to_damaged()
        start = self.resume.replay() if resume else 0
        state.first_new_step = start
        begun = RunBegun(start, len(plan.steps), SCHEMA_VERSION, resumed=resume)
        store.journal(begun.event, **begun.fields())
        log.info(
            "%s %s on the %s backend: step %d of %d, %d acquisitions planned",
            "resumed" if resume else "started",
            plan.protocol.name,
            rig.backend,
            start,
            len(plan.steps),
            plan.n_acquisitions,
        )
        recorded = self._mark_running(resume)
        self.progress.start(
            plan,
            done_lab_s=state.lab_done_s,
            done=state.done_before,
            operator_spends_rig_time=bool(rig.operator.waits_for_person),
        )
        self.heartbeat.start()
        try:
            with sigterm_as_interrupt():
                if resume:  # hardware: the instruments, the collector and the operator's word first
                    self.world_check.check(recorded)
                    pending = dict(self.state.pending_redos)
                    self.point_redo.finish_pending()  # a point being redone whole when the run stopped
                    for p, (step, _) in sorted(pending.items()):  # its repeats, redone, checked again
                        self.scatter_gate.after_repeat(step, AcquireStep(p, 0))
                i = start
                while i < len(plan.steps) or self._extend():
                    step = plan.steps[i]
                    if self.due is not None:
                        self.due.at_step(i)
                    self._handler_of(step)(i, step)
                    i += 1
                rows = self._finish()
        except BaseException as exc:
            self.heartbeat.beat("shutting down", stoppable=False)
            self.shutdown(exc)
            raise
        finally:
            self.progress.stop()
            self.heartbeat.stop()
        log.info(
            "complete: %d points, summary written%s", len(rows), f"; {state.warnings[-1]}" if state.warnings else ""
        )
        store.close()
        rig.close()
        return rows

    def _handler_of(self, step) -> Callable[[int, Any], None]:
        for kind in type(step).__mro__:
            if kind in self.handlers:
                return self.handlers[kind]
        raise TypeError(f"no handler for a plan step of type {type(step).__name__}")

    def _acquire_step(self, i: int, step: AcquireStep) -> None:
        self.acquire(i, step)
        self.point_redo.after_repeat(i, step)  # repeats across a resume must agree
        self.scatter_gate.after_repeat(i, step)  # a repeat far beyond its errors from the others is redone

    def _mark_running(self, resume: bool) -> dict:
        """The manifest says ``running``; returned as the last attempt left it (the world check
        compares with it)."""
        manifest = self.store.read_manifest()
        recorded = dict(manifest)
        if resume:  # how the last attempt ended is history (the journal keeps it), not this run's state
            for stale in ("reason", "shaker_state", "finished_utc"):
                manifest.pop(stale, None)
            manifest["resumed_utc"] = utc_now()
        # what every ETA counts with (labtime.eta), also in a manifest written before it was there
        manifest["estimated_operator_s"] = self.plan.operator_total_s
        manifest["operator_spends_rig_time"] = bool(self.rig.operator.waits_for_person)
        self.store.write_manifest({**manifest, "status": "running"})
        return recorded

    def _finish(self) -> list[dict]:
        """The shaker stopped, the summary, the quality report, the manifest and the journal's
        last word: the run's end is written inside the run, so a full disk here fails the run
        like any fault. Returns the summary's rows."""
        plan, store, state = self.plan, self.store, self.state
        self.heartbeat.beat("stopping the shaker", stoppable=False)
        self.rig.shaker.stop()
        state.commanded_on = False
        rows = summary_rows(plan, state.repeats, getattr(self.rig, "calibrations", None))
        store.write_summary(rows, tuple(plan.protocol.metadata))
        state.warnings = self.gates.report(rows)  # quality gates: the flagged repeats and points
        design = {}
        if plan.design is not None:  # an adaptive plan: what its design decided
            design = {
                "design": plan.design.outcomes,
                "n_points": len(plan.points),
                "n_acquisitions": plan.n_acquisitions,
                "estimated_lab_s": plan.duration_s,
                "estimated_operator_s": plan.operator_total_s,
            }
        store.update_manifest(status="complete", finished_utc=utc_now(), warnings=state.warnings, **design)
        finished = RunFinished(state.warnings)
        store.journal(finished.EVENT, sync=True, **finished.fields())  # last: how the run ended
        self.progress.run_complete()
        return rows

    def _extend(self) -> bool:
        """An adaptive plan's next acquisitions (journaled before they run); False when there
        are none: a fixed plan's end, or the design finished."""
        decision = self.plan.extend(self.state.repeats)
        if decision is None:
            return False
        designed = Designed(decision)
        self.store.journal(designed.EVENT, sync=True, **designed.fields())
        # what is planned now, for the live view and for ``labflux runs``
        self.store.update_manifest(
            n_points=len(self.plan.points),
            n_acquisitions=self.plan.n_acquisitions,
            estimated_lab_s=self.plan.duration_s,
            estimated_operator_s=self.plan.operator_total_s,
        )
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


def _drive_text(placement: dict) -> str:
    if not placement["gamma"]:
        return "Φ0"
    return f"v_max {placement['vmax_m_s']:.3g} m/s, Γ {placement['gamma']:g}"
