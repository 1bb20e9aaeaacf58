"""A person's visits to the bench: when a plan needs someone, for what and for how long.

A visit is the operator steps a plan holds between two acquisitions (fit a plate, refill the
vessel, empty the collector), at the lab time the plan reaches them (``Plan.step_start_s``).
With ``[visits] hours`` a visit due while nobody is present waits, with the shaker off (an
operator step always has it off), until the hours begin; everything after it moves by the wait.
The timetable also finds the stretches the rig acquires with nobody there and names those
longer than ``max_unattended_h``. The plan itself is not changed: the timetable is what the
plan means for the people at the bench (``labflux run --dry-run``, a campaign's dry run).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from labflux.hal import OperatorStep
from labflux.protocol import labtime
from labflux.protocol.labtime import format_lab_time
from labflux.rigspec import VisitsSpec, parse_clock

DAY_S = 86400.0


def clock_text(start_clock_s: float, t_s: float) -> str:
    """``day 2 08:15``: ``t_s`` after a start at clock time ``start_clock_s``, as the day (from 1)
    and the clock."""
    day, tod = divmod(start_clock_s + t_s, DAY_S)
    h, m = divmod(int(tod // 60), 60)
    return f"day {int(day) + 1} {h:02d}:{m:02d}"


@dataclass(frozen=True)
class Visit:
    number: int  #: from 1, in order
    due_s: float  #: when the plan reaches it, waits before it included [s from the start]
    at_s: float  #: when a person does it (after a wait for the hours) [s from the start]
    duration_s: float  #: what the person takes (the lab-time module's estimates)
    what: str  #: the steps' words, as the operator reads them
    kinds: tuple[str, ...]
    before: str = ""  #: the acquisition it comes before ("point 3 repeat 1"; empty: at the end)

    @property
    def wait_s(self) -> float:
        return self.at_s - self.due_s

    def line(self, start_clock_s: float, offset_s: float = 0.0) -> str:
        """When (``offset_s`` later: a later run of a campaign), how long, before which acquisition, what."""
        wait = f" (waited {format_lab_time(self.wait_s)} for the hours)" if self.wait_s > 0 else ""
        where = f"before {self.before}" if self.before else "at the end"
        when = clock_text(start_clock_s, offset_s + self.at_s)
        return f"{when:<14} {format_lab_time(self.duration_s):>7}  {where}: {self.what}{wait}"


@dataclass
class Timetable:
    visits: list[Visit]
    start_clock_s: float  #: the start's clock time [s after midnight]
    end_s: float  #: the plan's end with every wait [s from the start]
    plan_s: float  #: the plan's lab time without waits [s]
    spec: VisitsSpec
    #: (from, to) [s from the start]: the rig acquiring with nobody present, longer than the limit
    long_unattended: list[tuple[float, float]] = field(default_factory=list)

    @property
    def waited_s(self) -> float:
        return sum(v.wait_s for v in self.visits)

    @property
    def person_s(self) -> float:
        return sum(v.duration_s for v in self.visits)

    def clock(self, t_s: float) -> str:
        return clock_text(self.start_clock_s, t_s)

    def attendance_s(self) -> float:
        """The hours someone must be there for: each day, from its first visit to the end of its last."""
        days: dict[int, tuple[float, float]] = {}
        for v in self.visits:
            day = int((self.start_clock_s + v.at_s) // DAY_S)
            first, last = days.get(day, (v.at_s, v.at_s + v.duration_s))
            days[day] = (min(first, v.at_s), max(last, v.at_s + v.duration_s))
        return sum(last - first for first, last in days.values())

    def lines(self) -> list[str]:
        """The timetable for a person: one line a visit (time, how long, what), then the totals."""
        return [f"{'when':<14} {'takes':>7}  what"] + [v.line(self.start_clock_s) for v in self.visits]

    def summary(self) -> str:
        hours = f", present {self.spec.hours}" if self.spec.hours else ""
        text = (
            f"{len(self.visits)} visits{hours}: {format_lab_time(self.person_s)} of a person's time, "
            f"{format_lab_time(self.attendance_s())} of attendance from the first visit of each day to its last; "
            f"the plan ends {self.clock(self.end_s)} ({format_lab_time(self.end_s)} after the start"
        )
        text += f", {format_lab_time(self.waited_s)} of it waiting for a person)" if self.waited_s > 0 else ")"
        for begin, end in self.long_unattended:
            text += (
                f"; the rig acquires unattended from {self.clock(begin)} to {self.clock(end)} "
                f"({format_lab_time(end - begin)}, longer than max_unattended_h = {self.spec.max_unattended_h:g})"
            )
        return text


def start_clock_s(spec: VisitsSpec, now: float | None = None) -> float:
    """The timetable's start as seconds after midnight: ``[visits] start``, else the local time now."""
    if spec.start:
        return parse_clock(spec.start)
    t = time.localtime(time.time() if now is None else now)
    return float(t.tm_hour * 3600 + t.tm_min * 60)


def _wait_for_hours(absolute_s: float, hours: tuple[float, float] | None) -> float:
    """How long a visit due at ``absolute_s`` (s after the first midnight) waits for the hours."""
    if hours is None:
        return 0.0
    tod = absolute_s % DAY_S
    begin, end = hours
    if tod < begin:
        return begin - tod
    if tod >= end:
        return DAY_S - tod + begin
    return 0.0


def _unattended(from_s: float, to_s: float, hours: tuple[float, float] | None, origin_s: float):
    """The stretches of [from_s, to_s] (s from the start) outside the hours."""
    if hours is None or to_s <= from_s:
        return []
    begin, end = hours
    stretches = []
    day = int((origin_s + from_s) // DAY_S) - 1
    while True:  # each night: from a day's end to the next day's beginning
        night = (day * DAY_S + end - origin_s, (day + 1) * DAY_S + begin - origin_s)
        if night[0] >= to_s:
            break
        lo, hi = max(night[0], from_s), min(night[1], to_s)
        if hi > lo:
            stretches.append((lo, hi))
        day += 1
    return stretches


def timetable(plan, spec: VisitsSpec, start_s: float) -> Timetable:
    """The visits a plan needs, from a start at clock time ``start_s`` (s after midnight)."""
    hours = spec.hours_s
    visits: list[Visit] = []
    group: list[OperatorStep] = []
    group_due = 0.0
    shift = 0.0  #: the waits so far
    last_person_s = 0.0  #: when the last visit ended (the rig acquires alone from then)
    long_unattended: list[tuple[float, float]] = []
    limit_s = spec.max_unattended_h * 3600.0

    def close_group(before: str = "") -> None:
        nonlocal shift, last_person_s
        if not group:
            return
        wait = _wait_for_hours(start_s + group_due + shift, hours)
        due = group_due + shift
        for stretch in _unattended(last_person_s, due, hours, start_s):
            if stretch[1] - stretch[0] > limit_s:
                long_unattended.append(stretch)
        shift += wait
        duration = sum(labtime.operator_step_s(s.kind) for s in group)
        what = "; ".join(s.message.rstrip(".") for s in group)
        kinds = tuple(str(s.kind) for s in group)
        visits.append(Visit(len(visits) + 1, due, due + wait, duration, what, kinds, before))
        last_person_s = due + wait + duration
        group.clear()

    starts = plan.step_start_s if len(plan.step_start_s) == len(plan.steps) else [0.0] * len(plan.steps)
    for step, step_start in zip(plan.steps, starts, strict=True):
        if isinstance(step, OperatorStep):
            if not group:
                group_due = step_start
            group.append(step)
        else:
            close_group(f"point {step.point} repeat {step.repeat}")
    close_group()
    end_s = plan.duration_s + shift
    for stretch in _unattended(last_person_s, end_s, hours, start_s):
        if stretch[1] - stretch[0] > limit_s:
            long_unattended.append(stretch)
    return Timetable(visits, start_s, end_s, plan.duration_s, spec, long_unattended)


def as_needed_and_batched(protocol, rig, flux_model, plan=None) -> tuple[Timetable, Timetable]:
    """The protocol's visits planned both ways on this rig: each operator step when it is forced
    (``batch = false``) and batched (``batch = true``); the same points, acquisitions and order.
    ``plan``: the protocol already planned on ``rig`` (its own setting is not planned again)."""
    from labflux.protocol.plan import make_plan  # plan imports nothing of this module: no circle

    start = start_clock_s(rig.visits)
    tables = []
    for batch in (False, True):
        spec = rig.model_copy(update={"visits": rig.visits.model_copy(update={"batch": batch})})
        planned = plan if plan is not None and rig.visits.batch == batch else make_plan(protocol, spec, flux_model)
        tables.append(timetable(planned, spec.visits, start))
    return tables[0], tables[1]
