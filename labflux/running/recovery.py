"""Recovery: an acquisition redone after a fault the rig recovers from (``Rig.recover``), the
attempt in progress set aside, a point whose sensors failed skipped when the policy says so.

The fault trail: every fault handled here is a WARNING in run.log and a ``log`` record in the
journal (the ``labflux.recovery`` logger; the run's own narrative, ``labflux.run``, is not
journaled), saying what failed, what the rig did, and what became of the repeat: the attempt
abandoned and kept as ``pNNN_rRR.abandonedN.part`` (or nothing acquired yet), then redone,
skipped with the point, or the run stopped; a redone repeat's success is a warning too. A
fault recovered at the first try leaves the same trail as one that took many.
"""

from __future__ import annotations

import logging

from labflux.analysis.quality import notes_text
from labflux.errors import LinkLost, RigFault, SensorFault
from labflux.hal import OperatorStep, Recovery
from labflux.protocol.plan import AcquireStep
from labflux.running.acquisition import Acquisition
from labflux.running.heartbeat import Heartbeat
from labflux.running.operator_steps import OperatorSteps
from labflux.running.quality import QualityFault, qlog
from labflux.running.state import Attempt, RunState
from labflux.store.records import Event, RepeatAbandoned, SkippedRepeat

#: the fault trail (journaled: not ``labflux.run``); the hardware policy logs its reconnects here too
trail = logging.getLogger("labflux.recovery")

#: what becomes of the repeat, by the rig's decision
_NEXT = {
    Recovery.REDO: "redoing the repeat",
    Recovery.SKIP_POINT: "skipping the point's remaining repeats",
    Recovery.STOP: "the run stops",
}


class RecoveringAcquisition:
    """The handler of an ``AcquireStep``: the ``Acquisition`` redone after a fault the rig
    recovers from (``Rig.recover``) or a hard quality gate (once on hardware, after the operator
    looked); the attempt in progress is set aside (its ``.part`` kept, journaled
    ``repeat_abandoned``); a point whose sensors failed is skipped when the rig's policy says so.
    The whole redo policy is here."""

    def __init__(
        self,
        acquisition: Acquisition,
        operator: OperatorSteps,
        plan,
        rig,
        store,
        state: RunState,
        progress,
        heartbeat: Heartbeat,
    ):
        self.acquisition, self.operator = acquisition, operator
        self.plan, self.rig, self.store, self.state = plan, rig, store, state
        self.progress, self.heartbeat = progress, heartbeat

    def __call__(self, i: int, step: AcquireStep, event: Event = Event.STEP_DONE) -> None:
        state = self.state
        if step.point in state.skipped_points:
            skipped = SkippedRepeat(i, step.point, step.repeat, state.skipped_points[step.point])
            self.store.journal(Event.STEP_DONE, **skipped.fields())
            self.progress.step_finished(skipped)
            return
        attempt = 0
        kept_files: list[str] = []
        while True:
            try:
                self.operator.top_up(i, step)
                self.acquisition.acquire(i, step, event)
                if attempt:
                    trail.warning(
                        "point %d repeat %d: redone after %d abandoned attempt%s (kept as %s)",
                        step.point,
                        step.repeat,
                        attempt,
                        "" if attempt == 1 else "s",
                        ", ".join(kept_files) if kept_files else "nothing acquired",
                    )
                return
            except QualityFault as fault:  # a hard quality gate: the attempt is set aside, redone once (hardware)
                attempt += 1
                kept = self._set_aside(attempt)
                if kept is not None:
                    kept_files.append(f"data/{kept.name}")
                self._after_quality_fault(i, step, fault, attempt, kept)
            except (LinkLost, SensorFault) as fault:
                self.heartbeat.stop_if_asked()  # a stop asked meanwhile (labflux stop): no recovery, stop
                attempt += 1
                kept = self._set_aside(attempt)
                if kept is not None:
                    kept_files.append(f"data/{kept.name}")
                if self._after_fault(i, step, fault, attempt, kept):
                    return

    def _after_fault(self, i: int, step: AcquireStep, fault: Exception, attempt: int, kept) -> bool:
        """A link lost or a sensor failed, the attempt set aside as ``kept``: the rig recovers as
        its policy says; journaled. True: the point is skipped; False: redo; else raises."""
        self.heartbeat.beat(f"recovering point {step.point} repeat {step.repeat} (attempt {attempt})")
        outcome = self.rig.recover(fault, attempt)  # bounded by the policy's back-off window
        self.heartbeat.beat(f"recovered point {step.point} repeat {step.repeat}")
        self._journal_abandoned(
            i,
            step,
            attempt,
            kept,
            fault,
            recovery=outcome.action,
            detail=outcome.detail,
            shaker_state=outcome.output_state,
        )
        self.progress.note(f"point {step.point} repeat {step.repeat}: {outcome.detail}")
        fate = _NEXT.get(outcome.action, outcome.action)
        said = f"{type(fault).__name__}: {fault}"
        did = outcome.detail.replace(said, type(fault).__name__)  # the fault once, not again in the rig's words
        trail.warning(
            "point %d repeat %d abandoned (attempt %d): %s; %s; the rig: %s%s",
            step.point,
            step.repeat,
            attempt,
            said,
            f"kept as data/{kept.name}" if kept is not None else "nothing acquired yet",
            did,
            "" if did.endswith(fate) else f"; {fate}",
        )
        if outcome.action == Recovery.SKIP_POINT:
            self.state.skipped_points[step.point] = outcome.detail
            skipped = SkippedRepeat(i, step.point, step.repeat, outcome.detail)
            self.store.journal(Event.STEP_DONE, **skipped.fields())
            self.progress.step_finished(skipped)
            return True
        if outcome.action != Recovery.REDO:
            raise _with_detail(fault, outcome.detail) from fault
        return False

    def _after_quality_fault(self, i: int, step: AcquireStep, fault: QualityFault, attempt: int, kept) -> None:
        """A repeat failed a hard gate, its attempt set aside as ``kept``: journaled; on hardware
        the first time, the operator looks and the repeat is redone; else the run stops (raises)."""
        failures = self.state.quality_failures
        key = (step.point, step.repeat)
        failures[key] = failures.get(key, 0) + 1
        redo = self.rig.backend == "hardware" and failures[key] == 1
        if redo:
            action = "the shaker off, the operator asked to look, the repeat redone once"
        elif self.rig.backend == "hardware" and all(f.gate == "model" for f in fault.findings):
            action = (
                "Φ is outside the model band again after the operator looked: the run stops "
                '([quality] after_redos = "stop"; "flag" keeps such a repeat, flagged, or widen [quality] model_factor)'
            )
        elif self.rig.backend == "hardware":
            action = "it failed again after the operator looked: the run stops"
        else:
            action = "on the simulated rig a hard gate fails only for a bug or an injected fault: the run stops"
        qlog.warning(
            "point %d repeat %d failed a quality gate (%s); attempt kept as %s; %s",
            step.point,
            step.repeat,
            notes_text(fault.findings),
            kept.name if kept else "nothing",
            action,
        )
        self._journal_abandoned(
            i,
            step,
            attempt,
            kept,
            fault,
            recovery="inspect_redo" if redo else "stop",
            detail=action,
            gates=[f.gate for f in fault.findings],
        )
        self.progress.note(f"point {step.point} repeat {step.repeat}: quality gate failed; {action}")
        if not redo:
            raise QualityFault(f"{fault} — {action}", fault.findings) from None
        self._inspect(i, step, fault)

    def _journal_abandoned(self, i: int, step: AcquireStep, attempt: int, kept, fault: Exception, **how) -> None:
        """The attempt set aside, journaled with what became of it (``how``: the record's
        recovery, detail, and the confirmed output state or the gates failed) and the bed's estimate."""
        record = RepeatAbandoned(
            i,
            step.point,
            step.repeat,
            attempt,
            rig_t_s=round(float(self.rig.clock.now()), 3),
            part_file=kept.name if kept else None,
            fault=f"{type(fault).__name__}: {fault}",
            **how,
        )
        self.store.journal(Event.REPEAT_ABANDONED, sync=True, **record.fields(), **self.state.bed.estimate().fields())

    def _inspect(self, i: int, step: AcquireStep, fault: QualityFault) -> None:
        """Before the one redo of a repeat that failed a hard gate (hardware): shaker off, the
        operator asked to look, told what was seen."""
        point = self.plan.points[step.point]
        message = (
            f"point {step.point} repeat {step.repeat} failed a quality gate: {notes_text(fault.findings)}. "
            f"Look at the rig (the balance's pan, the collector under the hole, the vessel's grains), "
            f"put right what you find; the repeat is then redone once"
        )
        qlog.warning("%s", message)
        self.operator.perform(i, OperatorStep("inspect", message, point.setup))

    def _set_aside(self, attempt: int):
        """The attempt in progress abandoned: its grains counted out of the bed, its ``.part``
        kept as ``.abandoned<attempt>.part`` (returned; None when there was none)."""
        current, self.state.attempt = self.state.attempt, None
        self.state.bed.attempt_abandoned(*_last_reading(current))
        return current.writer.set_aside(attempt) if current is not None else None


def _last_reading(attempt: Attempt | None) -> tuple[float | None, float | None]:
    """An attempt's m(t)'s last mass and its rig time (None, None: no attempt, or nothing
    written yet)."""
    if attempt is None:
        return None, None
    try:
        data = attempt.writer.arrays()
    except Exception:  # noqa: BLE001 - a writer broken by the fault being handled
        return None, None
    if not len(data["mass_kg"]):
        return None, None
    return float(data["mass_kg"][-1]), attempt.t0_s + float(data["t_s"][-1])


def _with_detail(fault: Exception, detail: str) -> Exception:
    """The fault again, its message followed by what recovery found (a plug-in's exception
    that cannot be built from a message becomes a ``RigFault``)."""
    try:
        return type(fault)(f"{fault} — {detail}")
    except Exception:  # noqa: BLE001 - any constructor
        return RigFault(f"{type(fault).__name__}: {fault} — {detail}")
