"""The scatter gate: after each finished repeat of a point, a repeat that lies far beyond the
stated errors from the point's other repeats (``labflux.analysis.quality.outlier_finding``:
``[quality] scatter_sigmas`` σ, 5 by default) is evidence that something the run does not
measure went wrong (grains that missed the collector, a pan that stuck for a while): it is set
aside (kept as ``pNNN_rRR.outlierN.parquet``) and acquired again, journaled as a ``point_redone``
record for that one repeat and its ``repeat_redone``.

The gate looks once a point has three finished repeats (the median of the others can then tell
which one is off), or at the point's last planned repeat when it has two (the one further from
the model's Φ is the outlier). A point is redone at most the rig's redo limit times over the
whole run, resumes included (``[recovery] max_redos_per_repeat``, 3 by default; 3 on a
simulated rig, which has no ``[recovery]``); after that ``[quality] after_redos`` says what
happens: "stop" (the default) sets the outlier aside and stops the run like a fault (exit 3;
``--resume`` acquires it again after a person looked at the rig, and stops again at once if it
is still off), "flag" keeps it, the point flagged in the summary.
On the DEM (a model whose repeats may clog) the gate only warns: the scatter may be physics.
"""

from __future__ import annotations

import math

from labflux.analysis.quality import Outlier, outlier_finding, quality_spec
from labflux.protocol.plan import AcquireStep
from labflux.running.point_redo import PointRedo
from labflux.running.quality import QualityFault, may_clog, qlog
from labflux.running.state import RunState
from labflux.store.records import Event, PointRedone, read_record

#: the redo limit of a rig without a ``[recovery]`` section (the simulated rig): the hardware default
DEFAULT_REDO_LIMIT = 3
#: how the reason of a ``point_redone`` record of this gate's redos begins (the journal counts them)
_REDO_REASON = "scatter gate: "


class ScatterGate:
    def __init__(self, redo: PointRedo, plan, rig, store, state: RunState):
        self.redo, self.plan, self.rig, self.store, self.state = redo, plan, rig, store, state
        self.spec = quality_spec(plan.rig)
        recovery = getattr(plan.rig, "recovery", None)
        self.limit = int(getattr(recovery, "max_redos_per_repeat", DEFAULT_REDO_LIMIT))
        #: where the limit comes from, in the messages
        self.limit_from = "[recovery] max_redos_per_repeat" if recovery is not None else "the simulated rig's limit"

    def after_repeat(self, i: int, step: AcquireStep) -> None:
        """After a repeat of ``step``'s point was kept (step ``i``): its outlier redone while the
        limit allows, then stopped at or flagged as ``after_redos`` says."""
        p = step.point
        while True:
            outlier = self._outlier(i, p)
            if outlier is None:
                return
            why = outlier.finding.text
            if may_clog(self.rig):
                qlog.warning("point %d: %s (warned of only: the flux model may clog)", p, why)
                return
            used = self._redos_of(p)
            if used >= self.limit:
                self._spent(i, p, outlier)
                return
            self.state.scatter_redos[p] = used + 1
            qlog.warning(
                "point %d: %s; the scatter gate sets repeat %d aside and acquires it again (redo %d of %d)",
                p,
                why,
                outlier.repeat,
                used + 1,
                self.limit,
            )
            self._journal(i, p, outlier, f"{_REDO_REASON}{why}")
            self.redo.redo(i, p, [outlier.repeat], "outlier", first=used + 1)

    def _redos_of(self, p: int) -> int:
        """The point's scatter-gate redos so far, over every attempt of the run (the journal's
        ``point_redone`` records of this gate, read once a point; counted here after)."""
        if p not in self.state.scatter_redos:
            records = [read_record(ev) for ev in self.store.events() if ev.get("event") == Event.POINT_REDONE]
            self.state.scatter_redos[p] = sum(
                1
                for r in records
                if isinstance(r, PointRedone) and r.point == p and str(r.reason).startswith(_REDO_REASON)
            )
        return self.state.scatter_redos[p]

    def _outlier(self, i: int, p: int) -> Outlier | None:
        if p in self.state.skipped_points:
            return None
        done = [rec for _, rec in self.state.finished_repeats_of(p)]
        last_planned = not any(isinstance(s, AcquireStep) and s.point == p for s in self.plan.steps[i + 1 :])
        if len(done) < 2 or (len(done) == 2 and not last_planned):
            return None
        predicted = float(self.plan.points[p].predicted_flux_kg_s)
        return outlier_finding(done, self.spec, predicted if math.isfinite(predicted) else math.nan)

    def _journal(self, i: int, p: int, outlier: Outlier, reason: str) -> None:
        self.store.journal(Event.POINT_REDONE, sync=True, **PointRedone(i, p, [outlier.repeat], reason).fields())

    def _spent(self, i: int, p: int, outlier: Outlier) -> None:
        """The point's redos are spent and a repeat is still off: flagged, or set aside and the run stopped."""
        why = outlier.finding.text
        if self.spec.after_redos == "flag":
            qlog.warning(
                'point %d: %s after %d redo%s (%s): kept, flagged ([quality] after_redos = "flag")',
                p,
                why,
                self.limit,
                "" if self.limit == 1 else "s",
                self.limit_from,
            )
            return
        action = (
            f"after {self.limit} redo{'' if self.limit == 1 else 's'} ({self.limit_from}) the point's "
            f"repeats still disagree: repeat {outlier.repeat} is set aside and the run stops "
            f'([quality] after_redos = "stop"); look at the rig (the collector under the hole, the balance\'s pan), '
            f"then --resume acquires it again"
        )
        qlog.warning("point %d: %s; %s", p, why, action)
        self._journal(i, p, outlier, f"scatter gate, redos spent (the run stops): {why}")
        self.redo.set_aside(p, [outlier.repeat], "outlier", first=self.state.scatter_redos.get(p, 0) + 1)
        raise QualityFault(f"point {p}: {why} — {action}", (outlier.finding,))
