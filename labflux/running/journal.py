"""The journal and resume: a run's manifest when it starts, and replaying the journal of an
interrupted run (finished repeats, the bed's estimate, the design's decisions, the rig's state)
so it goes on from the first step still to do."""

from __future__ import annotations

import subprocess
from pathlib import Path

from labflux.errors import UserError
from labflux.hal import Rig
from labflux.protocol import labtime
from labflux.protocol.plan import Plan
from labflux.running.bed import BedDepth
from labflux.running.runlog import log
from labflux.store import utc_now
from labflux.store.integrity import damaged_repeats
from labflux.store.records import RepeatRecord
from labflux.version import __version__


class JournalAndResume:
    """The ``Runner``'s part that reads back its journal (``_replay_journal``)."""

    def _replay_journal(self) -> int:
        """Restore finished repeats and the rig state; return the first step still to do."""
        next_step = 0
        snapshot = None
        states = {}  #: step → (rig snapshot, bed estimate) after it, for a rewind
        events = self.store.events()
        #: repeats acquired from now are of a new segment (a discontinuity: the rig was left)
        self._segment = 1 + sum(1 for ev in events if ev["event"] == "resumed")
        self._lab_done_s = labtime.LabTime.of_journal(events, self.plan.protocol.acquisition_s).total_s
        for ev in events:
            if ev["event"] == "step_done":
                if ev["step"] != next_step:
                    raise UserError(f"{self.store.journal_path}: steps out of order at step {ev['step']}")
                next_step += 1
                snapshot = ev.get("rig_state") or snapshot
                self.bed.restore(ev.get("bed_estimate_kg"), ev.get("bed_grains"), ev.get("bed_collector_kg"))
                states[ev["step"]] = (snapshot, ev)
                if ev.get("kind") == "acquire":
                    self.repeats[(ev["point"], ev["repeat"])] = RepeatRecord.from_fields(ev)
                    # journaled, then stopped before its files were put in place: put them there
                    self.store.commit_prepared(ev["file"])
                elif ev.get("kind") == "skipped":
                    self._skipped_points[ev["point"]] = ev.get("reason", "")
            elif ev["event"] == "rewound":  # redo from a damaged repeat on: the steps after it are undone
                next_step = ev["step"]
                self.repeats = {k: r for k, r in self.repeats.items() if r.step < next_step}
                self._skipped_points = {}
                for state in (v for k, v in states.items() if k < next_step):
                    if state[1].get("kind") == "skipped":
                        self._skipped_points[state[1]["point"]] = state[1].get("reason", "")
                snapshot, before = states.get(next_step - 1, (None, {}))
                self.bed = BedDepth(self.rig, self.plan.vessel_diameter_m)
                if before:
                    self.bed.restore(before.get("bed_estimate_kg"), before.get("bed_grains"),
                                     before.get("bed_collector_kg"))
                states = {k: v for k, v in states.items() if k < next_step}
            elif ev["event"] == "point_redone":  # its earlier repeats are acquired again, one by one
                self._pending_redos[ev["point"]] = (ev["step"], list(ev["repeats"]))
                for r in ev["repeats"]:
                    self.repeats.pop((ev["point"], r), None)
            elif ev["event"] == "repeat_redone":
                self.repeats[(ev["point"], ev["repeat"])] = RepeatRecord.from_fields(ev)
                self.store.commit_prepared(ev["file"])
                snapshot = ev.get("rig_state") or snapshot
                self.bed.restore(ev.get("bed_estimate_kg"), ev.get("bed_grains"), ev.get("bed_collector_kg"))
                pending = self._pending_redos.get(ev["point"])
                if pending and ev["repeat"] in pending[1]:
                    pending[1].remove(ev["repeat"])
            elif ev["event"] == "designed":
                self.plan.replay(ev)
            elif ev["event"] in ("repeat_abandoned", "operator_step_extra") and "bed_estimate_kg" in ev:
                self.bed.restore(ev.get("bed_estimate_kg"), ev.get("bed_grains"), ev.get("bed_collector_kg"))
        if snapshot:
            self.rig.restore(snapshot)
        return next_step

    def _rewind_to_damaged(self) -> None:
        """A finished repeat whose file is damaged or missing is redone, and every step after
        it (the rig's state, the bed's depth follow the steps in order): the journal says
        ``rewound`` to that step. Only a simulated rig is rewound; on hardware ``prepare_run``
        refuses first, as the bench would have to be set up as it was then."""
        events = self.store.events()
        placed = [self.store.commit_prepared(ev["file"]) for ev in events  # journaled, stopped before their
                  if (ev["event"] == "step_done" and ev.get("kind") == "acquire")  # files were put in place:
                  or ev["event"] == "repeat_redone"]                              # put them there first
        if any(placed):  # their digests were journaled just now
            events = self.store.events()
        damaged = damaged_repeats(self.store.run_dir, events)
        if not damaged:
            return
        step, name, why = damaged[0]
        if self.rig.backend != "sim":
            raise UserError(f"--resume {self.store.run_dir}: {name} is {why}; a damaged repeat is redone only on "
                            f"the sim backend (set the rig up as at step {step} and start a new run)")
        names = ", ".join(f"{n} ({w})" for _, n, w in damaged)
        self.store.journal("rewound", sync=True, step=step, damaged=[n for _, n, _ in damaged])
        log.warning("resume: %d damaged repeat file(s): %s; redoing from step %d on", len(damaged), names, step)
        self.progress.note(f"damaged: {names}; redoing from step {step} on")


def new_manifest(plan: Plan, protocol_path: str, protocol_sha256: str, rig: Rig, flux_model: str) -> dict:
    return {
        "labflux_version": __version__,
        "status": "planned",
        "backend": rig.backend,
        "flux_model": flux_model,
        "seed": plan.protocol.seed,
        "protocol_path": protocol_path,
        "protocol_sha256": protocol_sha256,
        "protocol": plan.protocol.model_dump(mode="json"),
        "rig": rig.description,
        "n_points": len(plan.points),
        "n_acquisitions": plan.n_acquisitions,
        "estimated_lab_s": plan.duration_s,
        "started_utc": utc_now(),
        "finished_utc": None,
        "commit": _git_commit(),
    }


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=2)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None
