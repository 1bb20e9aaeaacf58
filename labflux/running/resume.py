"""Resume: replaying the journal of an interrupted run (finished repeats, the bed's estimate,
the design's decisions, the rig's state) so it goes on from the first step still to do, after
redoing from a damaged repeat on (the simulated rig)."""

from __future__ import annotations

from dataclasses import dataclass, field

from labflux.errors import UserError
from labflux.hal import Rig
from labflux.protocol import labtime
from labflux.protocol.plan import Plan
from labflux.running.runlog import log
from labflux.running.state import RunState
from labflux.store.integrity import damaged_repeats
from labflux.store.records import (
    BedEstimate,
    Event,
    PointRedone,
    RepeatRecord,
    Rewound,
    SkippedRepeat,
    parse_event,
    steps_done,
)
from labflux.store.writer import set_aside


class Resume:
    """Reads back an interrupted run's journal into the ``RunState``: ``rewind_to_damaged``
    first, then ``replay`` (the first step still to do)."""

    def __init__(self, plan: Plan, rig: Rig, store, state: RunState, progress):
        self.plan, self.rig, self.store, self.state, self.progress = plan, rig, store, state, progress

    def replay(self) -> int:
        """Restore finished repeats, the bed's estimate, the design's decisions and the rig's
        state; return the first step still to do."""
        events = self.store.events()
        #: repeats acquired from now are of a new segment (a discontinuity: the rig was left)
        self.state.segment = 1 + sum(1 for ev in events if ev["event"] == Event.RESUMED)
        proto = self.plan.protocol
        self.state.lab_done_s = labtime.LabTime.of_journal(events, proto.acquisition_s).total_s
        self.state.done_before = labtime.Done.of_records(steps_done(events), proto.acquisition_s, proto.settle.hold_s)
        cursor = _Cursor()
        for ev in events:
            replay = self._REPLAY.get(ev["event"])
            if replay is not None:
                replay(self, cursor, ev)
        if cursor.snapshot:
            self.rig.restore(cursor.snapshot)
        return cursor.next_step

    def _step_done(self, cursor: _Cursor, ev: dict) -> None:
        if ev["step"] != cursor.next_step:
            raise UserError(f"{self.store.journal_path}: steps out of order at step {ev['step']}")
        cursor.next_step += 1
        cursor.snapshot = ev.get("rig_state") or cursor.snapshot
        self.state.bed.restore_estimate(BedEstimate.of(ev))
        cursor.done[ev["step"]] = (cursor.snapshot, ev)
        record = parse_event(ev)
        if isinstance(record, RepeatRecord):
            self.state.repeats[record.key] = record
            # journaled, then stopped before its files were put in place: put them there
            self.store.commit_prepared(record.file)
        elif isinstance(record, SkippedRepeat):
            self.state.skipped_points[record.point] = record.reason

    def _rewound(self, cursor: _Cursor, ev: dict) -> None:
        """Redo from a damaged repeat on: the steps from it are undone."""
        state, step = self.state, int(ev["step"])
        cursor.next_step = step
        state.repeats = {k: r for k, r in state.repeats.items() if r.step < step}
        cursor.done = {k: v for k, v in cursor.done.items() if k < step}
        state.skipped_points = {}
        for _, done in cursor.done.values():
            skipped = parse_event(done)
            if isinstance(skipped, SkippedRepeat):
                state.skipped_points[skipped.point] = skipped.reason
        cursor.snapshot, before = cursor.done.get(step - 1, (None, {}))
        state.bed.reset()
        state.bed.restore_estimate(BedEstimate.of(before))

    def _point_redone(self, cursor: _Cursor, ev: dict) -> None:
        """Its earlier repeats are acquired again, one by one."""
        redone = PointRedone.from_fields(ev)
        assert isinstance(redone, PointRedone)
        self.state.pending_redos[redone.point] = (redone.step, list(redone.repeats))
        for r in redone.repeats:
            self.state.repeats.pop((redone.point, r), None)

    def _repeat_redone(self, cursor: _Cursor, ev: dict) -> None:
        state = self.state
        record = RepeatRecord.from_fields(ev)
        state.repeats[record.key] = record
        self.store.commit_prepared(record.file)
        cursor.snapshot = ev.get("rig_state") or cursor.snapshot
        state.bed.restore_estimate(BedEstimate.of(ev))
        pending = state.pending_redos.get(record.point)
        if pending and record.repeat in pending[1]:
            pending[1].remove(record.repeat)

    def _designed(self, cursor: _Cursor, ev: dict) -> None:
        self.plan.replay(ev)

    def _bed_only(self, cursor: _Cursor, ev: dict) -> None:
        """An abandoned attempt's or an extra step's estimate of the bed."""
        self.state.bed.restore_estimate(BedEstimate.of(ev))

    #: an event → how it is replayed (the others change nothing a resume needs)
    _REPLAY = {
        Event.STEP_DONE: _step_done,
        Event.REWOUND: _rewound,
        Event.POINT_REDONE: _point_redone,
        Event.REPEAT_REDONE: _repeat_redone,
        Event.DESIGNED: _designed,
        Event.REPEAT_ABANDONED: _bed_only,
        Event.OPERATOR_STEP_EXTRA: _bed_only,
    }

    def rewind_to_damaged(self) -> None:
        """A finished repeat whose file is damaged or missing is redone, and every step after
        it (the rig's state, the bed's depth follow the steps in order): the journal says
        ``rewound`` to that step. Only a simulated rig is rewound; on hardware ``prepare_run``
        refuses first, as the bench would have to be set up as it was then."""
        events = self.store.events()
        # journaled, stopped before their files were put in place: put them there first
        placed = [
            self.store.commit_prepared(rec.file) for rec in map(parse_event, events) if isinstance(rec, RepeatRecord)
        ]
        if any(placed):  # their digests were journaled just now
            events = self.store.events()
        damaged = damaged_repeats(self.store.run_dir, events)
        if not damaged:
            return
        step, name, why = damaged[0]
        if self.rig.backend != "sim":
            raise UserError(
                f"--resume {self.store.run_dir}: {name} is {why}; a damaged repeat is redone only on "
                f"the sim backend (set the rig up as at step {step} and start a new run)"
            )
        names = ", ".join(f"{n} ({w})" for _, n, w in damaged)
        # the damaged files are kept (``pNNN_rRR.damagedN.*``), never deleted nor overwritten; a
        # repeat's other file, intact, goes aside when the redone one is put in place (``superseded``)
        kept = [
            set_aside(self.store.run_dir / n, "damaged") for _, n, _ in damaged if (self.store.run_dir / n).is_file()
        ]
        self.store.journal(Event.REWOUND, sync=True, **Rewound(step, [n for _, n, _ in damaged]).fields())
        log.warning("resume: %d damaged repeat file(s): %s; redoing from step %d on", len(damaged), names, step)
        if kept:
            log.warning("resume: damaged file(s) kept as %s", ", ".join(p.name for p in kept))
        self.progress.note(f"damaged: {names}; redoing from step {step} on")


@dataclass
class _Cursor:
    """Where the replay of a journal is."""

    next_step: int = 0
    snapshot: dict | None = None  #: the rig's state after the last step replayed
    #: step → (rig snapshot, its record) after it, for a rewind
    done: dict[int, tuple[dict | None, dict]] = field(default_factory=dict)
