"""Lab time: what a run costs on the rig, counted in one place.

**Lab time = acquiring + settling + taring + operator steps.** Acquiring is each repeat's
``acquisition_s``; settling is Γ reaching its set-point and holding there (a vibrated repeat
only); taring is the balance's tare before each repeat; an operator step (prepare, change the
setup, refill, empty the collector) costs what a person takes for it, estimated below.

The planner's estimate (``plan.Schedule``), the run's progress bar and ETA
(``labflux.running``), ``labflux watch``'s lab time done and ETA (``labflux.watch.frame``),
``labflux protocols list``, the dry run and the README all count with this module, so they
agree. A plan counts a settle at its estimate; a finished repeat counts the settle its journal
record measured (``settle_s``), so a finished run's lab time done is what happened.

**One ETA** (``eta``), for the progress bar, ``labflux watch`` and the web alike: the lab time
left that the backend really spends on its clock (``rig_left_s``), and the wall time that takes
at the pace so far. An operator step costs rig time only when a person does it (the operator
``waits_for_person``): the simulated rig's operator and the emulated one act at once, so their
planned minutes are left out of what is left and of the pace. **Progress** (``progress_fraction``)
is lab time done against the plan's estimate, and 1 once the run is complete (the plan counts
each settle at its estimate, which the run's measured settles undercut).
"""

from __future__ import annotations

from dataclasses import dataclass

from labflux.store.records import OperatorStepDone, RepeatRecord, SkippedRepeat, steps_done

#: Γ ramping to a new set-point before the hold starts (an estimate) [s].
SETTLE_NEW_SETPOINT_S = 3.0
#: The balance's tare before each repeat [s].
TARE_S = 0.5
#: What a person takes for each kind of operator step (estimates) [s].
OPERATOR_STEP_S = {"prepare": 600.0, "change_setup": 600.0, "refill": 180.0, "empty_collector": 60.0}
#: An operator step of a kind not listed above (a plug-in's) [s].
OTHER_OPERATOR_STEP_S = 60.0

#: What "lab time" means, in the words every display uses.
MEANING = "acquiring + settling + taring + operator steps"


def operator_step_s(kind: str) -> float:
    """Lab time of one operator step of ``kind``."""
    return OPERATOR_STEP_S.get(str(kind), OTHER_OPERATOR_STEP_S)


def planned_settle_s(vibrated: bool, new_setpoint: bool, hold_s: float) -> float:
    """The planner's settle before a repeat: a new set-point's ramp, then the hold (nothing for
    a vessel at rest)."""
    if not vibrated:
        return 0.0
    return (SETTLE_NEW_SETPOINT_S if new_setpoint else 0.0) + hold_s


def repeat_s(acquisition_s: float, settle_s: float) -> float:
    """Lab time of one repeat: its settle, the tare, the acquisition."""
    return settle_s + TARE_S + acquisition_s


def finished_step_s(record: RepeatRecord | SkippedRepeat | OperatorStepDone, acquisition_s: float) -> float:
    """Lab time of a finished step, from its journal record (``step_done``): a repeat with the
    settle it measured, an operator step at its estimate, a skipped repeat nothing."""
    if isinstance(record, RepeatRecord):
        return repeat_s(acquisition_s, float(record.settle_s or 0.0))
    if isinstance(record, SkippedRepeat):
        return 0.0
    return operator_step_s(str(record.kind))


@dataclass
class LabTime:
    """Lab time by part [s]; ``total_s`` is lab time."""

    acquiring_s: float = 0.0
    settling_s: float = 0.0
    taring_s: float = 0.0
    operator_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.acquiring_s + self.settling_s + self.taring_s + self.operator_s

    def add_repeat(self, acquisition_s: float, settle_s: float) -> None:
        self.acquiring_s += acquisition_s
        self.settling_s += settle_s
        self.taring_s += TARE_S

    def add_operator_step(self, kind: str) -> None:
        self.operator_s += operator_step_s(kind)

    @classmethod
    def of_journal(cls, events, acquisition_s: float) -> LabTime:
        """What a run's finished steps cost (its ``step_done`` records; each step once, the
        last record of a step counting, as a resumed run may journal it again)."""
        lab = cls()
        for rec in each_step_once(steps_done(events)):
            if isinstance(rec, RepeatRecord):
                lab.add_repeat(acquisition_s, float(rec.settle_s or 0.0))
            elif isinstance(rec, OperatorStepDone):
                lab.add_operator_step(str(rec.kind))
        return lab


def each_step_once(records):
    """A run's finished-step records, each step once: its last record (a resumed run may journal
    a step again; every tally of lab time counts it once)."""
    return list({int(r.step): r for r in records}.values())


def rig_spent_s(lab_s: float, operator_s: float, operator_spends_rig_time: bool) -> float:
    """Of ``lab_s`` lab time (``operator_s`` of it operator steps), what the backend spends on
    its clock: all of it when a person does the operator steps, else all but them."""
    return lab_s if operator_spends_rig_time else max(0.0, lab_s - operator_s)


def planned_step_s(
    record: RepeatRecord | SkippedRepeat | OperatorStepDone, acquisition_s: float, hold_s: float
) -> float:
    """What the plan counted for a step now finished (``plan.Schedule``: a vibrated repeat at a
    new set-point's settle, one at rest with none, an operator step at its estimate; a skipped
    repeat as a vibrated one, the plan's larger count): the estimate it takes out of what is left."""
    if isinstance(record, OperatorStepDone):
        return operator_step_s(str(record.kind))
    vibrated = not isinstance(record, RepeatRecord) or record.settle_s is not None
    return repeat_s(acquisition_s, planned_settle_s(vibrated, True, hold_s))


@dataclass
class Done:
    """The finished steps of a run, as every ETA counts them: their lab time as it happened
    (``lab_s``, ``operator_s`` of it operator steps) and the plan's estimate of them (``planned_s``)."""

    lab_s: float = 0.0
    operator_s: float = 0.0
    planned_s: float = 0.0

    def add(self, record: RepeatRecord | SkippedRepeat | OperatorStepDone, acquisition_s: float, hold_s: float) -> None:
        lab_s = finished_step_s(record, acquisition_s)
        self.lab_s += lab_s
        self.operator_s += lab_s if isinstance(record, OperatorStepDone) else 0.0
        self.planned_s += planned_step_s(record, acquisition_s, hold_s)

    @classmethod
    def of_records(cls, records, acquisition_s: float, hold_s: float) -> Done:
        """The tally of finished steps (each once: a step's last record, as a resumed run may
        journal it again)."""
        done = cls()
        for rec in each_step_once(records):
            done.add(rec, acquisition_s, hold_s)
        return done


@dataclass(frozen=True)
class Eta:
    """What is left of a run: the rig time the backend will still spend, and the wall time
    that takes at the pace so far (None before anything was spent, or when unknown)."""

    rig_left_s: float
    wall_left_s: float | None


def eta(
    *,
    estimated_s: float,
    estimated_operator_s: float,
    done: Done,
    in_progress_s: float = 0.0,
    operator_spends_rig_time: bool,
    spent_rig_s: float,
    wall_s: float,
) -> Eta:
    """The one ETA of a run: the plan's lab time (``estimated_s``, ``estimated_operator_s`` of
    it operator steps) less its estimate of the steps done and the current step's lab time so
    far (``in_progress_s``), counting the operator steps left only when they cost rig time; the
    wall time left is that at the pace of this attempt so far (``wall_s`` for ``spent_rig_s`` of
    rig-spending lab time)."""
    left_s = max(0.0, estimated_s - done.planned_s - in_progress_s)
    left_operator_s = min(left_s, max(0.0, estimated_operator_s - done.operator_s))
    rig_left_s = rig_spent_s(left_s, left_operator_s, operator_spends_rig_time)
    if spent_rig_s <= 0.0 or wall_s <= 0.0:
        return Eta(rig_left_s, None if rig_left_s > 0.0 else 0.0)
    return Eta(rig_left_s, rig_left_s * wall_s / spent_rig_s)


def progress_fraction(done_s: float, estimated_s: float, complete: bool) -> float:
    """How far a run is, 0 to 1: lab time done against the plan's estimate, 1 once complete."""
    if complete:
        return 1.0
    if estimated_s <= 0.0:
        return 0.0
    return min(1.0, max(0.0, done_s / estimated_s))


def format_lab_time(s: float, seconds: bool = False) -> str:
    """``1 h 12 min``, ``38 min`` (``seconds``: ``38 min 05 s`` under an hour)."""
    h, rem = divmod(int(round(s)), 3600)
    m, sec = divmod(rem, 60)
    if h:
        return f"{h} h {m:02d} min"
    return f"{m} min {sec:02d} s" if seconds else f"{m} min"
