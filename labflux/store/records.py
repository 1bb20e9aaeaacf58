"""The journal's schema, declared once: its event names, the typed record of each event the run
writes, and the schema version.

``journal.jsonl`` is one JSON object a line, ``{"event": NAME, "utc": ..., **fields}``; every
writer builds one of these records and every reader (resume, summary, design, lab time, quality,
world check, watch, the web) takes the record back with ``parse_event``, never a string key.

Schema versions:

- 1: journals written before this module (no ``schema`` field anywhere). The same events and
  fields; older runs may lack fields added over time (``segment``, ``collector_reading_kg``,
  ``collector_raw_kg``, the quality fields, the flux fit's noise terms): they read as their
  defaults below (``guardian_acted`` records, too, are new; a reader that does not know one skips it).
- 2: the ``started`` and ``resumed`` records carry ``schema`` (the version the appending code
  wrote; a v1 journal resumed by this code is v1 up to its first v2 ``resumed``).
- 3: every record ends with ``seq`` and ``prev``, its place in the journal and the hash of the
  line before it (``labflux.store.chain``); the manifest and the summary keep the journal's
  head. v1 and v2 journals have no chain and read as before ("not chained (written before v3)");
  one resumed by this code is chained from its first new line on. ``operator_confirmed`` gained
  ``user`` (the web page's person, ``labflux serve``'s named tokens) within v3: a line without it
  reads as None (the confirmer was the console, or a page of a server without users).

A record's ``fields()`` are the journal line's fields in their order (``event`` and ``utc`` are
the store's); ``from_fields`` reads a line of any version.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from dataclasses import fields as dataclass_fields
from enum import StrEnum
from typing import Any, ClassVar

#: the version this code writes (the ``schema`` field of ``started`` and ``resumed``)
SCHEMA_VERSION = 3
#: the version of a journal with no ``schema`` field
UNVERSIONED_SCHEMA = 1


class Event(StrEnum):
    """The journal's event names (a ``StrEnum``: each is its name as a string, in JSON too)."""

    FILE = "file"  #: a file put in place, with its SHA-256 (``labflux.store.integrity``)
    LOG = "log"  #: a warning or error of the Γ loop, the drivers, recovery, the gates (run.log's too)
    STARTED = "started"
    RESUMED = "resumed"
    STEP_DONE = "step_done"  #: a step of the plan finished: a repeat, an operator step, a skipped repeat
    DESIGNED = "designed"  #: an adaptive design's decision (its next acquisitions)
    REWOUND = "rewound"  #: a resume redoes from a damaged repeat on
    REPEAT_ABANDONED = "repeat_abandoned"  #: an attempt set aside (a fault, a hard quality gate)
    POINT_REDONE = "point_redone"  #: a point's repeats from before a resume set aside, to acquire again
    REPEAT_REDONE = "repeat_redone"  #: one of those repeats acquired again
    OPERATOR_WAITING = "operator_waiting"  #: a step shown to a person, waiting for them
    OPERATOR_CONFIRMED = "operator_confirmed"
    OPERATOR_STEP_EXTRA = "operator_step_extra"  #: a refill or emptying the plan did not foresee
    WORLD_CHECKED = "world_checked"  #: a hardware resume compared the rig with the run's record
    WORLD_CONFIRMED = "world_confirmed"
    WORLD_REFUSED = "world_refused"
    NOTIFIED = "notified"  #: a notice sent to people (the next operator step due, a wait, the end)
    FINISHED = "finished"
    INTERRUPTED = "interrupted"
    FAILED = "failed"
    #: the shaker's guardian (``labflux.safety.guardian``) switched the output off after the run's
    #: process was gone (or stalled, or ended with the output unknown), or a person stopped it first
    GUARDIAN_ACTED = "guardian_acted"


#: the events that end an attempt of a run (the last of a journal says how the run ended)
END_EVENTS: tuple[Event, ...] = (Event.FINISHED, Event.INTERRUPTED, Event.FAILED)
#: the events that begin an attempt
BEGIN_EVENTS: tuple[Event, ...] = (Event.STARTED, Event.RESUMED)


class StepKind(StrEnum):
    """A ``step_done`` record's ``kind`` besides the operator steps' own kinds (``prepare``,
    ``refill``, ``empty``, ``change``, ``inspect``: ``labflux.hal.OperatorStep``)."""

    ACQUIRE = "acquire"
    SKIPPED = "skipped"


def finite_or_none(x: float) -> float | None:
    """NaN (a bed no fill was confirmed for) is not JSON: journaled as null."""
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class JournalRecord:
    """A typed journal record; ``EVENT`` its event name."""

    EVENT: ClassVar[Event]

    def fields(self) -> dict[str, Any]:
        """The journal line's fields, in order (without ``event`` and ``utc``)."""
        return {f.name: getattr(self, f.name) for f in dataclass_fields(self)}

    @classmethod
    def from_fields(cls, ev: dict) -> JournalRecord:
        """The record of a journal line (any schema version: a missing field is its default)."""
        names = {f.name for f in dataclass_fields(cls)}
        return cls(**{k: v for k, v in ev.items() if k in names})


@dataclass(frozen=True)
class BedEstimate:
    """What resuming needs to go on estimating the bed (hardware) after a step: journaled with
    every step that changes it (``bed_estimate_kg`` null: no fill confirmed)."""

    bed_estimate_kg: float | None = None
    bed_grains: list | None = None  #: the grains' key (diameter m, bulk density kg/m³)
    bed_collector_kg: float | None = 0.0

    def fields(self) -> dict[str, Any]:
        return {
            "bed_estimate_kg": self.bed_estimate_kg,
            "bed_grains": self.bed_grains,
            "bed_collector_kg": self.bed_collector_kg,
        }

    @classmethod
    def of(cls, ev: dict) -> BedEstimate | None:
        """The estimate a journal line carries (None: it carries none)."""
        if "bed_estimate_kg" not in ev:
            return None
        return cls(ev.get("bed_estimate_kg"), ev.get("bed_grains"), ev.get("bed_collector_kg"))


@dataclass(frozen=True)
class RunBegun(JournalRecord):
    """``started`` (``resumed`` when ``resumed``): an attempt of the run begins at ``first_step``."""

    EVENT: ClassVar[Event] = Event.STARTED
    first_step: int = 0
    n_steps: int = 0
    schema: int = SCHEMA_VERSION
    resumed: bool = field(default=False, repr=False)

    def fields(self) -> dict[str, Any]:
        return {"first_step": self.first_step, "n_steps": self.n_steps, "schema": self.schema}

    @property
    def event(self) -> Event:
        return Event.RESUMED if self.resumed else Event.STARTED


@dataclass(frozen=True)
class RepeatRecord(JournalRecord):
    """One finished repeat: the ``step_done`` record of kind ``acquire`` (``repeat_redone`` for a
    repeat of a point redone whole after a resume). The summary, the design, the lab time, the
    quality gates, the world check, watch and the web read a run's repeats as these."""

    EVENT: ClassVar[Event] = Event.STEP_DONE
    step: int
    point: int
    repeat: int
    flux_kg_s: float
    flux_stderr_kg_s: float = math.nan
    flux_random_walk_kg2_s: float | None = None
    flux_white_noise_kg: float | None = None
    flux_outliers: int | None = None
    gamma_measured: float | None = None  #: the mean of the two sensors over the repeat (None: at rest)
    settle_s: float | None = None  #: how long Γ took to settle (None: at rest)
    n_samples: int | None = None
    file: str = ""  #: the m(t) files' stem (``p000_r00``)
    start_utc: str | None = None
    bed_start_kg: float | None = None
    bed_end_kg: float | None = None
    bed_start_layers: float | None = None
    bed_end_layers: float | None = None
    quality: str = "ok"  #: "ok" or "flagged" (a soft finding)
    quality_notes: list[str] = field(default_factory=list)
    quality_gates: list[str] = field(default_factory=list)
    #: the balance's last reading (this tare): a hardware resume compares the collector with it
    collector_reading_kg: float | None = None
    #: the same reading raw (untared: net plus the balance's tare weight, MT-SICS ``TA``); None:
    #: the balance does not say its tare (SBI), or a journal from before it was recorded
    collector_raw_kg: float | None = None
    #: resumes before it: repeats of another segment are tested against each other
    segment: int = 0

    def fields(self) -> dict[str, Any]:
        out = super().fields()
        return {"step": out.pop("step"), "kind": StepKind.ACQUIRE, **out}

    @classmethod
    def from_fields(cls, ev: dict) -> RepeatRecord:
        rec = super().from_fields(ev)
        assert isinstance(rec, RepeatRecord)
        return rec

    @property
    def key(self) -> tuple[int, int]:
        """(point, repeat)."""
        return self.point, self.repeat

    @property
    def bed_kg_mean(self) -> float | None:
        """The bed's mean mass over the repeat (None: not known at both ends)."""
        if self.bed_start_kg is None or self.bed_end_kg is None:
            return None
        return 0.5 * (self.bed_start_kg + self.bed_end_kg)

    @property
    def bed_layers_mean(self) -> float:
        """The bed's mean depth in layers over the repeat (NaN: not known at both ends)."""
        if self.bed_start_layers is None or self.bed_end_layers is None:
            return math.nan
        return 0.5 * (self.bed_start_layers + self.bed_end_layers)


@dataclass(frozen=True)
class OperatorStepDone(JournalRecord):
    """The ``step_done`` record of an operator step (``kind`` is the step's)."""

    EVENT: ClassVar[Event] = Event.STEP_DONE
    step: int
    kind: str
    message: str = ""


@dataclass(frozen=True)
class SkippedRepeat(JournalRecord):
    """The ``step_done`` record of a repeat skipped with its point (its sensors failed)."""

    EVENT: ClassVar[Event] = Event.STEP_DONE
    step: int
    point: int
    repeat: int
    reason: str = ""

    def fields(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "kind": StepKind.SKIPPED,
            "point": self.point,
            "repeat": self.repeat,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class RepeatAbandoned(JournalRecord):
    """An attempt set aside: after a fault the rig recovered from (``shaker_state`` as the rig
    confirmed it), or a hard quality gate (``gates``)."""

    EVENT: ClassVar[Event] = Event.REPEAT_ABANDONED
    step: int
    point: int
    repeat: int
    attempt: int
    rig_t_s: float | None = None
    part_file: str | None = None  #: the attempt's m(t) as kept (``pNNN_rRR.abandonedN.part``)
    fault: str = ""
    gates: list[str] | None = None  #: the hard gates failed (a quality fault only)
    recovery: str = ""  #: what the rig's policy decided (``Recovery``), or inspect_redo / stop
    detail: str = ""
    shaker_state: str | None = None  #: as the recovery confirmed it (a fault only)

    def fields(self) -> dict[str, Any]:
        out = super().fields()
        # as written since the gates: a fault's record has no ``gates``, a gate's no ``shaker_state``
        if self.gates is None:
            out.pop("gates")
        else:
            out.pop("shaker_state")
        return out


@dataclass(frozen=True)
class PointRedone(JournalRecord):
    EVENT: ClassVar[Event] = Event.POINT_REDONE
    step: int
    point: int
    repeats: list[int]
    reason: str = ""


@dataclass(frozen=True)
class Rewound(JournalRecord):
    EVENT: ClassVar[Event] = Event.REWOUND
    step: int
    damaged: list[str]


@dataclass(frozen=True)
class OperatorWaiting(JournalRecord):
    EVENT: ClassVar[Event] = Event.OPERATOR_WAITING
    step: int
    wait: int  #: this run's waits before it (the confirmation door's number)
    kind: str
    message: str
    #: the step itself (``OperatorStep.to_dict``); journals of before it was journaled lack it
    operator_step: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Notified(JournalRecord):
    EVENT: ClassVar[Event] = Event.NOTIFIED
    kind: str  #: step_due, waiting-for-operator, complete, failed, interrupted
    message: str
    step: int | None = None  #: the operator step it is about
    due_in_s: float | None = None  #: rig seconds until that step, as planned, when it was sent
    rig_t_s: float | None = None


@dataclass(frozen=True)
class OperatorConfirmed(JournalRecord):
    EVENT: ClassVar[Event] = Event.OPERATOR_CONFIRMED
    step: int
    wait: int
    by: str | None = None  #: the console, or the web page's operator
    address: str | None = None
    #: the web page's person (``labflux serve``'s user, "shared": its own token); absent before it
    user: str | None = None


@dataclass(frozen=True)
class OperatorStepExtra(JournalRecord):
    EVENT: ClassVar[Event] = Event.OPERATOR_STEP_EXTRA
    step: int
    kind: str
    message: str


@dataclass(frozen=True)
class WorldChecked(JournalRecord):
    EVENT: ClassVar[Event] = Event.WORLD_CHECKED
    changed: list[str]
    instruments: dict | None = None
    balance_reading_kg: float | None = None
    #: the balance's tare weight at the check (None: it does not say; journals before it)
    balance_tare_kg: float | None = None


@dataclass(frozen=True)
class WorldVerdict(JournalRecord):
    """``world_confirmed`` (or ``world_refused`` when not ``confirmed``)."""

    EVENT: ClassVar[Event] = Event.WORLD_CONFIRMED
    changed: list[str]
    confirmed: bool = field(default=True, repr=False)

    def fields(self) -> dict[str, Any]:
        return {"changed": self.changed}

    @property
    def event(self) -> Event:
        return Event.WORLD_CONFIRMED if self.confirmed else Event.WORLD_REFUSED


@dataclass(frozen=True)
class Designed(JournalRecord):
    """An adaptive design's decision (``labflux.protocol.design``: its own fields, kept whole)."""

    EVENT: ClassVar[Event] = Event.DESIGNED
    decision: dict

    def fields(self) -> dict[str, Any]:
        return dict(self.decision)

    @classmethod
    def from_fields(cls, ev: dict) -> Designed:
        return cls({k: v for k, v in ev.items() if k not in ("event", "utc")})


@dataclass(frozen=True)
class GuardianActed(JournalRecord):
    """What the guardian did once the run left the generator unconfirmed: ``shaker_state``
    "off" only when the generator answered ``OUTP?`` 0 over the guardian's own connection;
    "unknown" when a person stopped it first (or someone else took the port)."""

    EVENT: ClassVar[Event] = Event.GUARDIAN_ACTED
    cause: str  #: why it acted: the run's process gone, its heartbeat stale, its end unconfirmed
    shaker_state: str = "unknown"
    tries: int = 0  #: emergency offs sent over the guardian's connection
    detail: str = ""  #: the last try's words (``OffReport.lines``), or who stopped it
    guardian_pid: int | None = None


@dataclass(frozen=True)
class RunFinished(JournalRecord):
    EVENT: ClassVar[Event] = Event.FINISHED
    warnings: list[str] = field(default_factory=list)

    def fields(self) -> dict[str, Any]:
        return {"warnings": self.warnings} if self.warnings else {}


@dataclass(frozen=True)
class RunStopped(JournalRecord):
    """``interrupted`` or ``failed``: how the shutdown left the output (``shaker_state`` "off"
    only when confirmed)."""

    EVENT: ClassVar[Event] = Event.FAILED
    reason: str
    shaker_off: bool | None = None  #: True when confirmed off, else null (never a guess of False)
    shaker_state: str = "unknown"
    shaker_error: str | None = None
    interrupted: bool = field(default=False, repr=False)

    def fields(self) -> dict[str, Any]:
        return {
            "reason": self.reason,
            "shaker_off": self.shaker_off,
            "shaker_state": self.shaker_state,
            "shaker_error": self.shaker_error,
        }

    @property
    def event(self) -> Event:
        return Event.INTERRUPTED if self.interrupted else Event.FAILED


def parse_event(ev: dict) -> JournalRecord | None:
    """The typed record of a journal line the run wrote (None: a ``file`` or ``log`` line, or an
    event this version does not know)."""
    name = ev.get("event")
    if name == Event.STEP_DONE:
        kind = ev.get("kind")
        if kind == StepKind.ACQUIRE:
            return RepeatRecord.from_fields(ev)
        if kind == StepKind.SKIPPED:
            return SkippedRepeat.from_fields(ev)
        return OperatorStepDone.from_fields(ev)
    if name == Event.REPEAT_REDONE:
        return RepeatRecord.from_fields(ev)
    if name in BEGIN_EVENTS:
        return RunBegun(
            int(ev.get("first_step") or 0),
            int(ev.get("n_steps") or 0),
            int(ev.get("schema") or UNVERSIONED_SCHEMA),
            resumed=name == Event.RESUMED,
        )
    if name in (Event.WORLD_CONFIRMED, Event.WORLD_REFUSED):
        return WorldVerdict(list(ev.get("changed") or []), confirmed=name == Event.WORLD_CONFIRMED)
    if name == Event.FINISHED:
        return RunFinished(list(ev.get("warnings") or []))
    if name in (Event.INTERRUPTED, Event.FAILED):
        return RunStopped(
            str(ev.get("reason") or ""),
            ev.get("shaker_off"),
            str(ev.get("shaker_state") or "unknown"),
            ev.get("shaker_error"),
            interrupted=name == Event.INTERRUPTED,
        )
    typed = _BY_EVENT.get(name)  # type: ignore[arg-type]
    return typed.from_fields(ev) if typed is not None else None


_BY_EVENT: dict[Event, type[JournalRecord]] = {
    cls.EVENT: cls
    for cls in (
        RepeatAbandoned,
        PointRedone,
        Rewound,
        OperatorWaiting,
        OperatorConfirmed,
        OperatorStepExtra,
        WorldChecked,
        Designed,
        GuardianActed,
    )
}


def read_record(ev: dict) -> JournalRecord | None:
    """``parse_event`` for the readers that show or check a journal as it is on disk (verify,
    watch, the web, the benches), which may be damaged or edited by hand: a line whose fields do
    not make its record (a required field missing, a number that is not one) is None too."""
    try:
        return parse_event(ev)
    except (TypeError, ValueError):
        return None


def steps_done(events: list[dict]) -> list[RepeatRecord | SkippedRepeat | OperatorStepDone]:
    """A journal's ``step_done`` records, in order (a step rewound and done again: each time),
    read with ``read_record``; not ``repeat_redone``: a repeat of a point redone whole is no
    step of the plan."""
    out: list[RepeatRecord | SkippedRepeat | OperatorStepDone] = []
    for ev in events:
        if ev.get("event") == Event.STEP_DONE:
            rec = read_record(ev)
            if isinstance(rec, (RepeatRecord, SkippedRepeat, OperatorStepDone)):
                out.append(rec)
    return out
