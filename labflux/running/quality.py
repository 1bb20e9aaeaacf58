"""Quality gates: each finished repeat is checked against what the run itself knows before it
counts, and each point's repeats against each other.

Hard gates (the repeat is not kept as good): no flow where the model expects flow (a fitted Φ
far below the model's, a reading frozen while grains should fall), a bed budget that does not
close (the bed as the rig knows it against the fill less the grains that reached the collector
since, by more than a few layers), the collector's mass gain not matching Φ × time within the
balance's noise. On hardware such a repeat is redone once after the shaker is switched off and
the operator is asked to look; a second failure stops the run like a fault (exit 3, resumable).
On the simulated rig a hard failure is a bug or an injected fault: the run stops at once.

Soft findings (the repeat counts, flagged): Φ outside the rig file's ``[quality] model_factor``
of the model's, and a point whose repeats scatter in excess of their own errors (the
repeat-excess test of ``labflux.analysis.repeats``). They are WARNINGs in run.log, ``log``
records in the journal, and the summary's ``quality`` and ``quality_notes`` columns.

The checks are pure functions of the repeat's m(t), its fit and the run's estimates
(``repeat_findings``, ``point_findings``); ``QualityGates`` is the ``Runner``'s part that applies them.
"""

from __future__ import annotations

import logging

from labflux.analysis.quality import Finding, discontinuity_findings, notes_text, quality_spec, repeat_findings
from labflux.errors import RigFault
from labflux.hal import OperatorStep

#: warnings of the gates: run.log, and the journal's ``log`` records (``runlog._JournalHandler``)
qlog = logging.getLogger("labflux.quality")


class QualityFault(RigFault):
    """A repeat failed a hard quality gate (again, on hardware): the run stops like a fault
    (exit 3; ``--resume`` redoes the repeat)."""

    def __init__(self, message: str, findings: tuple[Finding, ...] = ()):
        super().__init__(message)
        self.findings = findings


class QualityGates:
    """The ``Runner``'s part that applies the gates: after each repeat (``_gate_repeat``), before
    a redo on hardware (``_inspect``), and at the run's end (``_quality_report``)."""

    def _gate_repeat(self, point, data, fit, bed_estimate_kg, bed_known_kg, layer_kg) -> list[Finding]:
        """The repeat's findings; soft ones warned of here; a hard one raises ``QualityFault``
        (the caller sets the attempt aside). An expensive model that may clog (the DEM) has its
        hard findings only warned of: no flow may be its physics."""
        spec = quality_spec(self.plan.rig)
        findings = repeat_findings(
            data["t_s"], data["mass_kg"], fit, predicted_flux_kg_s=float(point.predicted_flux_kg_s),
            transient_s=self.plan.protocol.transient_s, readability_kg=float(self.rig.balance.readability_kg),
            spec=spec, bed_estimate_kg=bed_estimate_kg, bed_known_kg=bed_known_kg, layer_kg=layer_kg)
        hard = tuple(f for f in findings if f.hard)
        if hard and not _may_clog(self.rig):
            raise QualityFault(f"point {point.index}: {notes_text(hard)}", hard)
        return findings

    def _warn_findings(self, point_index: int, repeat: int, findings) -> None:
        for f in findings:
            qlog.warning("point %d repeat %d: %s%s", point_index, repeat, f.text,
                         " (a hard gate, warned of only: the flux model may clog)" if f.hard else "")

    def _after_quality_fault(self, i: int, step, fault: QualityFault, attempt: int, kept) -> None:
        """A repeat failed a hard gate, its attempt set aside as ``kept``: journaled; on hardware
        the first time, the operator looks and the repeat is redone; else the run stops (raises)."""
        failures = self.__dict__.setdefault("_quality_failures", {})
        key = (step.point, step.repeat)
        failures[key] = failures.get(key, 0) + 1
        redo = self.rig.backend == "hardware" and failures[key] == 1
        if redo:
            action = "the shaker off, the operator asked to look, the repeat redone once"
        elif self.rig.backend == "hardware":
            action = "it failed again after the operator looked: the run stops"
        else:
            action = "on the simulated rig a hard gate fails only for a bug or an injected fault: the run stops"
        qlog.warning("point %d repeat %d failed a quality gate (%s); attempt kept as %s; %s", step.point, step.repeat,
                     notes_text(fault.findings), kept.name if kept else "nothing", action)
        self.store.journal("repeat_abandoned", sync=True, step=i, point=step.point, repeat=step.repeat, attempt=attempt,
                           rig_t_s=round(float(self.rig.clock.now()), 3), part_file=kept.name if kept else None,
                           fault=f"QualityFault: {fault}", gates=[f.gate for f in fault.findings],
                           recovery="inspect_redo" if redo else "stop", detail=action, **self._bed_estimate())
        self.progress.note(f"point {step.point} repeat {step.repeat}: quality gate failed; {action}")
        if not redo:
            raise QualityFault(f"{fault} — {action}", fault.findings) from None
        self._inspect(i, step, fault)

    def _redo_point_if_discontinuous(self, i: int, step) -> None:
        """After a point's last planned repeat: when its repeats acquired after a resume do not
        match those before it (``discontinuity_findings``), the earlier ones are set aside and
        acquired again, so the point's repeats are of one rig state; the journal says so
        (``point_redone``, then ``repeat_redone`` for each)."""
        from labflux.protocol.plan import AcquireStep

        p = step.point
        if self._segment == 0 or p in self._skipped_points:
            return
        if any(isinstance(s, AcquireStep) and s.point == p for s in self.plan.steps[i + 1:]):
            return  # not the point's last repeat yet
        keys = sorted(k for k in self.repeats if k[0] == p)
        before = [k[1] for k in keys if int(self.repeats[k].segment or 0) < self._segment]
        if not before or len(before) == len(keys):
            return
        found = discontinuity_findings([self.repeats[k] for k in keys], quality_spec(self.plan.rig))
        if not found:
            return
        qlog.warning("point %d: %s; its %d repeats from before the resume are set aside and acquired again", p,
                     notes_text(found), len(before))
        self.store.journal("point_redone", sync=True, step=i, point=p, repeats=before, reason=notes_text(found))
        self._redo_repeats(i, p, before)

    def _finish_pending_redos(self) -> None:
        """Resume: the repeats of a point being redone whole that were not redone yet."""
        for p, (i, repeats) in sorted(self._pending_redos.items()):
            if repeats:
                self._redo_repeats(i, p, list(repeats))
        self._pending_redos.clear()

    def _redo_repeats(self, i: int, p: int, repeats: list[int]) -> None:
        from labflux.protocol.plan import AcquireStep
        from labflux.store.contract import repeat_stem

        for r in repeats:
            stem = repeat_stem(p, r)
            for suffix in (".parquet", ".csv"):  # kept, under a name that says why
                old = self.store.data_dir / f"{stem}{suffix}"
                if old.exists():
                    old.replace(old.with_name(f"{stem}.superseded{self._segment}{suffix}"))
            self.repeats.pop((p, r), None)
            self._acquire_recovering(i, AcquireStep(p, r), event="repeat_redone")

    def _inspect(self, i: int, step, fault: QualityFault) -> None:
        """Before the one redo of a repeat that failed a hard gate (hardware): shaker off, the
        operator asked to look, told what was seen."""
        point = self.plan.points[step.point]
        message = (f"point {step.point} repeat {step.repeat} failed a quality gate: {notes_text(fault.findings)}. "
                   f"Look at the rig (the balance's pan, the collector under the hole, the vessel's grains), "
                   f"put right what you find; the repeat is then redone once")
        qlog.warning("%s", message)
        self._perform(i, OperatorStep("inspect", message, point.setup))

    def _quality_report(self, rows: list[dict]) -> list[str]:
        """The run's warnings at its end, from its summary ``rows`` (their point findings): one
        line a flagged repeat or point, and a last line saying how many repeats were flagged
        and why (empty: none)."""
        lines, flagged, why = [], 0, {}
        for row in rows:
            p = row["point"]
            keys = sorted(k for k in self.repeats if k[0] == p)
            for key in keys:
                notes = self.repeats[key].quality_notes or []
                if notes:
                    flagged += 1
                    for gate in self.repeats[key].quality_gates or []:
                        why[gate] = why.get(gate, 0) + 1
                    lines.append(f"point {key[0]} repeat {key[1]}: {'; '.join(notes)}")
            for f in row.get("point_findings") or []:
                unflagged = sum(1 for k in keys if not self.repeats[k].quality_notes)
                flagged += unflagged
                why[f.gate] = why.get(f.gate, 0) + unflagged
                lines.append(f"point {p}: {f.text}")
                qlog.warning("point %d: %s", p, f.text)
        if flagged:
            reasons = ", ".join(f"{n} {GATE_WORDS.get(g, g)}" for g, n in sorted(why.items(), key=lambda e: -e[1]) if n)
            lines.append(f"{flagged} repeat{'s' if flagged != 1 else ''} flagged ({reasons})")
        return lines


#: a gate's finding, in the run's last line
GATE_WORDS = {"model": "Φ far from the model", "scatter": "scattering in excess",
              "discontinuity": "not matching the repeats before a resume", "flow": "no flow (warned of)",
              "frozen": "a frozen reading (warned of)", "budget": "the bed budget (warned of)",
              "mass_gain": "mass gain mismatch (warned of)"}


def _may_clog(rig) -> bool:
    """The simulated rig on the DEM: no flow may be the model's physics, not a fault."""
    return rig.backend == "sim" and (rig.description.get("config") or {}).get("flux_model") == "dem"
