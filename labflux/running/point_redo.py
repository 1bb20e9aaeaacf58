"""A point whose repeats were acquired on both sides of a ``--resume`` is tested at its last
planned repeat: when the two sides do not agree (``discontinuity_findings``), the repeats from
before the resume are set aside (kept as ``pNNN_rRR.supersededN``, N the resume's number or the
next free one) and acquired again, so the point's repeats are of one rig state; the journal says
so (``point_redone``, then a ``repeat_redone`` record for each; a run stopped in between
finishes the redo when resumed)."""

from __future__ import annotations

from labflux.analysis.quality import discontinuity_findings, notes_text, quality_spec
from labflux.protocol.plan import AcquireStep
from labflux.running.quality import qlog
from labflux.running.recovery import RecoveringAcquisition
from labflux.running.state import RunState
from labflux.store.contract import repeat_stem
from labflux.store.records import Event, PointRedone
from labflux.store.writer import set_aside


class PointRedo:
    def __init__(self, acquire: RecoveringAcquisition, plan, store, state: RunState):
        self.acquire, self.plan, self.store, self.state = acquire, plan, store, state

    def after_repeat(self, i: int, step: AcquireStep) -> None:
        """After a point's last planned repeat: its repeats from before a resume redone when they
        do not match those after it."""
        state, p = self.state, step.point
        if state.segment == 0 or p in state.skipped_points:
            return
        if any(isinstance(s, AcquireStep) and s.point == p for s in self.plan.steps[i + 1 :]):
            return  # not the point's last repeat yet
        done = state.finished_repeats_of(p)
        before = [key[1] for key, rec in done if int(rec.segment or 0) < state.segment]
        if not before or len(before) == len(done):
            return
        found = discontinuity_findings([rec for _, rec in done], quality_spec(self.plan.rig))
        if not found:
            return
        qlog.warning(
            "point %d: %s; its %d repeats from before the resume are set aside and acquired again",
            p,
            notes_text(found),
            len(before),
        )
        self.store.journal(Event.POINT_REDONE, sync=True, **PointRedone(i, p, before, notes_text(found)).fields())
        self._redo(i, p, before)

    def finish_pending(self) -> None:
        """Resume: the repeats of a point being redone whole that were not redone yet."""
        for p, (i, repeats) in sorted(self.state.pending_redos.items()):
            if repeats:
                self._redo(i, p, list(repeats))
        self.state.pending_redos.clear()

    def _redo(self, i: int, p: int, repeats: list[int]) -> None:
        self.redo(i, p, repeats, "superseded", first=self.state.segment)

    def set_aside(self, p: int, repeats: list[int], why: str, first: int = 1) -> None:
        """The repeats' files kept under a name that says ``why`` (``pNNN_rRR.<why>N.parquet``, N
        the first free from ``first``: a file set aside before is never overwritten,
        ``labflux.store.writer.set_aside``), their records out of the run's state: they no
        longer count."""
        for r in repeats:
            stem = repeat_stem(p, r)
            for suffix in (".parquet", ".csv"):  # kept, under a name that says why (never over another)
                old = self.store.data_dir / f"{stem}{suffix}"
                if old.exists():
                    set_aside(old, why, first=first)
            self.state.repeats.pop((p, r), None)

    def redo(self, i: int, p: int, repeats: list[int], why: str, first: int = 1) -> None:
        """The point's ``repeats`` set aside (``set_aside``) and acquired again, one by one,
        each journaled ``repeat_redone`` (the ``point_redone`` record is the caller's)."""
        for r in repeats:
            self.set_aside(p, [r], why, first)
            self.acquire(i, AcquireStep(p, r), event=Event.REPEAT_REDONE)
