"""Quality gates: each finished repeat is checked against what the run itself knows before it
counts, and each point's repeats against each other.

Hard gates (the repeat is not kept as good): no flow where the model expects flow (a fitted Φ
far below the model's, a reading frozen while grains should fall), a bed budget that does not
close (the bed as the rig knows it against the fill less the grains that reached the collector
since, by more than a few layers), the collector's mass gain not matching Φ × time within the
balance's noise, a hardware balance's lines lost beyond what the fit can take (the timing
gate, ``timing_findings``). On hardware such a repeat is redone once after the shaker is switched off and
the operator is asked to look; a second failure stops the run like a fault (exit 3, resumable).
On the simulated rig a hard failure is a bug or an injected fault: the run stops at once.

Soft findings (the repeat counts, flagged): Φ outside the rig file's ``[quality] model_factor``
of the model's (on the simulated rig; on hardware the model band asks the operator to look and
redoes the repeat once, then stops or flags it as ``[quality] after_redos`` says: nothing on
the rig measures grains that miss the collector), and a point whose repeats scatter in excess
of their own errors (the repeat-excess test of ``labflux.analysis.repeats``), and a hardware
balance's lines that came with gaps or bursts beyond its rate (the timing gate). They are WARNINGs in run.log, ``log``
records in the journal, and the summary's ``quality`` and ``quality_notes`` columns.

The checks are pure functions of the repeat's m(t), its fit and the run's estimates
(``repeat_findings``, ``point_findings``); ``QualityGates`` applies them.
"""

from __future__ import annotations

import logging
from dataclasses import replace

from labflux.analysis.quality import Finding, notes_text, quality_spec, repeat_findings, timing_findings
from labflux.errors import RigFault
from labflux.running.state import RunState

#: warnings of the gates: run.log, and the journal's ``log`` records (``runlog._JournalHandler``)
qlog = logging.getLogger("labflux.quality")


class QualityFault(RigFault):
    """A repeat failed a hard quality gate (again, on hardware): the run stops like a fault
    (exit 3; ``--resume`` redoes the repeat)."""

    def __init__(self, message: str, findings: tuple[Finding, ...] = ()):
        super().__init__(message)
        self.findings = findings


class QualityGates:
    """Applies the gates: to each repeat (``gate_repeat``, before it counts) and, at the run's end,
    to its points (``report``: the run's warnings). What happens to a repeat that failed a hard
    gate is the redo policy's (``labflux.running.recovery``)."""

    def __init__(self, plan, rig, state: RunState):
        self.plan, self.rig, self.state = plan, rig, state
        self.spec = quality_spec(plan.rig)

    def gate_repeat(
        self, point, repeat, data, fit, bed_estimate_kg, bed_known_kg, layer_kg, timing=None
    ) -> list[Finding]:
        """The repeat's findings; a hard one raises ``QualityFault`` (the caller sets the attempt
        aside). An expensive model that may clog (the DEM) has its hard findings only warned of:
        no flow may be its physics. On hardware a Φ outside the model band raises too, the first
        time (the operator looks, the repeat is redone: ``recovery``); outside it again, the
        run stops or keeps it flagged as ``[quality] after_redos`` says. ``timing``: how the
        balance's lines came (``hal.StreamTiming``; None: no cadence to check), the timing gate."""
        findings = repeat_findings(
            data["t_s"],
            data["mass_kg"],
            fit,
            predicted_flux_kg_s=float(point.predicted_flux_kg_s),
            transient_s=self.plan.protocol.transient_s,
            readability_kg=float(self.rig.balance.readability_kg),
            spec=self.spec,
            bed_estimate_kg=bed_estimate_kg,
            bed_known_kg=bed_known_kg,
            layer_kg=layer_kg,
        ) + timing_findings(timing, self.spec)
        hard = tuple(f for f in findings if f.hard)
        if hard and not may_clog(self.rig):
            raise QualityFault(f"point {point.index}: {notes_text(hard)}", hard)
        model = tuple(f for f in findings if f.gate == "model")
        if model and self.rig.backend == "hardware":
            looked = self.state.quality_failures.get((point.index, repeat), 0) > 0
            if not looked or self.spec.after_redos == "stop":
                raise QualityFault(f"point {point.index}: {notes_text(model)}", model)
            findings = [
                replace(f, text=f"{f.text}; kept after the operator looked") if f in model else f for f in findings
            ]
        return findings

    def warn_findings(self, point_index: int, repeat: int, findings) -> None:
        for f in findings:
            qlog.warning(
                "point %d repeat %d: %s%s",
                point_index,
                repeat,
                f.text,
                " (a hard gate, warned of only: the flux model may clog)" if f.hard else "",
            )

    def report(self, rows: list[dict]) -> list[str]:
        """The run's warnings at its end, from its summary ``rows`` (their point findings): one
        line a flagged repeat or point, and a last line saying how many repeats were flagged
        and why (empty: none)."""
        lines: list[str] = []
        flagged, why = 0, dict[str, int]()
        for row in rows:
            p = row["point"]
            done = self.state.finished_repeats_of(p)
            for key, rec in done:
                if rec.quality_notes:
                    flagged += 1
                    for gate in rec.quality_gates:
                        why[gate] = why.get(gate, 0) + 1
                    lines.append(f"point {key[0]} repeat {key[1]}: {'; '.join(rec.quality_notes)}")
            for f in row.get("point_findings") or []:
                unflagged = sum(1 for _, rec in done if not rec.quality_notes)
                flagged += unflagged
                why[f.gate] = why.get(f.gate, 0) + unflagged
                lines.append(f"point {p}: {f.text}")
                qlog.warning("point %d: %s", p, f.text)
        if flagged:
            reasons = ", ".join(f"{n} {GATE_WORDS.get(g, g)}" for g, n in sorted(why.items(), key=lambda e: -e[1]) if n)
            lines.append(f"{flagged} repeat{'s' if flagged != 1 else ''} flagged ({reasons})")
        return lines


#: a gate's finding, in the run's last line
GATE_WORDS = {
    "model": "Φ far from the model",
    "scatter": "scattering in excess",
    "outlier": "far from the point's other repeats",
    "discontinuity": "not matching the repeats before a resume",
    "flow": "no flow (warned of)",
    "frozen": "a frozen reading (warned of)",
    "budget": "the bed budget (warned of)",
    "mass_gain": "mass gain mismatch (warned of)",
    "timing": "the balance's lines late, lost or in bursts",
}


def may_clog(rig) -> bool:
    """The simulated rig on the DEM: no flow may be the model's physics, not a fault."""
    return rig.backend == "sim" and (rig.description.get("config") or {}).get("flux_model") == "dem"
