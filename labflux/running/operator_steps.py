"""Operator steps: done with the shaker off and the watchdog paused while a person works, and
the extra refill or emptying the plan did not foresee (``top_up``); each journaled with the
bed's estimate resuming needs."""

from __future__ import annotations

import math

from labflux.hal import OperatorStep
from labflux.protocol import labtime
from labflux.protocol.inventory import Inventory
from labflux.protocol.plan import AcquireStep
from labflux.running.heartbeat import Heartbeat
from labflux.running.runlog import log
from labflux.running.state import RunState
from labflux.store.confirm import ConfirmationDoor
from labflux.store.records import Event, OperatorConfirmed, OperatorStepDone, OperatorStepExtra, OperatorWaiting


class OperatorSteps:
    """The handler of an ``OperatorStep`` (``__call__``), and the operator's part of other steps:
    ``perform`` (a step with the shaker off and the watchdog paused, e.g. the inspection before
    a redo), ``top_up`` (the refill or emptying the plan did not foresee)."""

    def __init__(self, plan, rig, store, state: RunState, progress, heartbeat: Heartbeat, notify):
        self.plan, self.rig, self.store, self.state = plan, rig, store, state
        self.progress, self.heartbeat, self.notify = progress, heartbeat, notify
        self.hold_s = plan.protocol.settle.hold_s

    def __call__(self, i: int, step: OperatorStep) -> None:
        self.perform(i, step)
        self.store.journal(
            Event.STEP_DONE,
            **OperatorStepDone(i, step.kind, step.message).fields(),
            **self.state.bed.estimate().fields(),
            rig_state=self.rig.snapshot(),
        )
        self.progress.operator_step_done(step.kind)

    def perform(self, i: int, step: OperatorStep) -> None:
        """An operator step done with the shaker off (the watchdog paused while a person works)."""
        rig = self.rig
        self.heartbeat.beat(f"before operator step {i}")
        if rig.shaker.driven:
            rig.shaker.stop()
        self.state.commanded_on = False
        self.progress.note(f"{rig.operator.label}: {step.message}")
        log.info("operator step %d (%s): %s", i, step.kind, step.message)
        if rig.operator.waits_for_person:
            self.notify("waiting-for-operator")
        # an operator step has no deadline of the watchdog's (it may wait for a person)
        self.heartbeat.pause(f"waiting for the operator (step {i})")
        if rig.operator.waits_for_person:
            self._wait_for_person(i, step)
        else:
            rig.operator.perform(step)
        self.heartbeat.beat(f"after operator step {i}")
        self.state.bed.operator_done(step)

    def _wait_for_person(self, i: int, step: OperatorStep) -> None:
        """The step shown to the person, confirmed at the console or on the run's web page
        (``labflux.store.confirm``: whichever comes first); the journal says which, from where."""
        wait = sum(1 for e in self.store.events() if e.get("event") == Event.OPERATOR_WAITING)
        self.store.journal(
            Event.OPERATOR_WAITING,
            sync=True,
            **OperatorWaiting(i, wait, step.kind, step.message, step.to_dict()).fields(),
        )
        door = ConfirmationDoor(self.store.run_dir, wait)
        self.rig.operator.perform(step, door)
        confirmed = door.confirmation() or {"by": "unknown"}
        self.store.journal(
            Event.OPERATOR_CONFIRMED,
            sync=True,
            **OperatorConfirmed(
                i, wait, confirmed.get("by"), confirmed.get("address"), _user(confirmed.get("user"))
            ).fields(),
        )
        log.info(
            "operator step %d confirmed: %s%s%s",
            i,
            confirmed.get("by"),
            f" ({_user(confirmed.get('user'))})" if _user(confirmed.get("user")) else "",
            f", from {confirmed['address']}" if confirmed.get("address") else "",
        )

    def top_up(self, i: int, step: AcquireStep) -> None:
        """Before each attempt on a rig whose bed is estimated (hardware): the refill or emptying
        the plan did not foresee. Abandoned attempts' grains left the vessel and fill the
        collector, and repeats last longer than planned; the planner's inventory, given the
        bed's and the collector's estimates, says whether the repeat still fits."""
        spec, bed = self.plan.rig, self.state.bed
        if spec is None or not bed.estimated or math.isnan(bed.vessel_kg) or bed.grain_key is None:
            return
        point = self.plan.points[step.point]
        inventory = Inventory(spec)
        inventory.setup = point.setup
        inventory.vessel_kg = float(bed.now_kg())  # plain floats: the step goes out as JSON
        inventory.collected_kg = float(bed.collector_kg)
        per_repeat_s = labtime.repeat_s(
            self.plan.protocol.acquisition_s, labtime.planned_settle_s(True, True, self.hold_s)
        )
        # a repeat that took longer on the rig's clock (a slow settle, an emulator behind its
        # time scale) drains more: plan the next one as long as the longest of the last ones
        per_repeat_s = max([per_repeat_s, *self.state.repeat_rig_s])
        flux_kg_s = point.predicted_flux_kg_s if math.isfinite(point.predicted_flux_kg_s) else bed.flux_kg_s
        extra = inventory.before_acquisition(float(flux_kg_s), per_repeat_s)
        if extra is None:
            return
        log.warning(
            "point %d repeat %d: the bed is at %.0f g with %.0f g collected, more than the plan foresaw "
            "(abandoned attempts, longer repeats); an extra step first: %s",
            step.point,
            step.repeat,
            inventory.vessel_kg * 1e3,
            bed.collector_kg * 1e3,
            extra.message,
        )
        self.perform(i, extra)
        self.store.journal(
            Event.OPERATOR_STEP_EXTRA,
            **OperatorStepExtra(i, extra.kind, extra.message).fields(),
            **bed.estimate().fields(),
        )


def _user(name) -> str | None:
    """The web page's person as the confirmation names them (a name only: at most 64 characters)."""
    return name[:64] if isinstance(name, str) and name else None
