"""The bed's depth at each repeat's start and end, in kg and grain layers.

The rig's own figure when it has one (the simulated rig knows its bed exactly); otherwise the
estimate: the fill the operator confirmed, less the mass collected since: each repeat's m(t) (an abandoned
attempt's too, up to its last reading) plus, between acquisitions, the last fitted flux over
the time the hole was open. The same grains are in the collector: its estimate starts empty and
is emptied by a confirmed step that empties it. The estimate is kept on the simulated rig too,
so the quality gates can check the bed's budget against the rig's own figure (``known_kg``).
"""

from __future__ import annotations

import math

from labflux import physics
from labflux.hal import OperatorStep, Rig, SetupSI
from labflux.store.records import BedEstimate


class BedDepth:
    def __init__(self, rig: Rig, vessel_diameter_m: float):
        self.rig = rig
        self.vessel_diameter_m = vessel_diameter_m
        self.reset()

    def reset(self) -> None:
        """As before the first step (a resume rewound to a damaged repeat starts from here)."""
        self.vessel_kg = math.nan  #: the estimate; NaN before the first confirmed fill
        self.collector_kg = 0.0  #: the grains in the collector (hardware's estimate)
        self.grain_key: tuple | None = None
        self._flux_kg_s = 0.0  #: the last fitted flux, for the flow between acquisitions
        self._since_s: float | None = None  #: when the last acquisition ended

    @property
    def estimated(self) -> bool:
        """Whether the bed is estimated (hardware), not known exactly (the simulated rig)."""
        return self._exact_kg() is None

    @property
    def flux_kg_s(self) -> float:
        """The last fitted flux (the flow between acquisitions)."""
        return self._flux_kg_s

    def layer_kg(self, setup: SetupSI) -> float:
        return physics.layer_mass_kg(setup.grain_diameter_m, setup.bulk_density_kg_m3, self.vessel_diameter_m)

    def _exact_kg(self) -> float | None:
        exact = getattr(self.rig.state, "bed_mass_kg", None)
        return float(exact()) if callable(exact) else None

    def operator_done(self, step: OperatorStep) -> None:
        """A confirmed step: new grains empty the vessel; a fill brings it to its layers."""
        key = (step.setup.grain_diameter_m, step.setup.bulk_density_kg_m3)
        if step.fits_setup and key != self.grain_key:
            self.vessel_kg = 0.0
            self.grain_key = key
        if step.empties_collector:
            self.collector_kg = 0.0
        if step.fill_to_layers:
            fill_kg = step.fill_to_layers * self.layer_kg(step.setup)
            self.vessel_kg = fill_kg if math.isnan(self.vessel_kg) else max(self.vessel_kg, fill_kg)
        # the hole is closed while the operator works, open again from now at the last flux fitted
        # (none yet for a plate or grains just fitted)
        if step.fits_setup:
            self._flux_kg_s = 0.0
        self._since_s = self.rig.clock.now()

    def now_kg(self) -> float:
        """The bed's mass now."""
        if self._since_s is not None:
            drained = self._flux_kg_s * max(0.0, self.rig.clock.now() - self._since_s)
            self._moved(drained)
            self._since_s = self.rig.clock.now()
        exact = self._exact_kg()
        return exact if exact is not None else self.vessel_kg

    def known_kg(self) -> float | None:
        """The bed as the rig knows it, independently of the estimate (the simulated world's
        figure; None on hardware, where the estimate is all there is)."""
        return self._exact_kg()

    def acquisition_done(self, collected_kg: float, flux_kg_s: float, ended_s: float | None = None) -> float:
        """An acquisition collected ``collected_kg`` (its m(t)'s last reading, at rig time
        ``ended_s``: the flow after it is counted from then; None: from now); the bed's mass after it."""
        exact = self._exact_kg()
        self._moved(collected_kg)
        self._flux_kg_s = max(float(flux_kg_s), 0.0) if math.isfinite(flux_kg_s) else 0.0
        self._since_s = ended_s if ended_s is not None else self.rig.clock.now()
        return exact if exact is not None else self.vessel_kg

    def attempt_abandoned(self, collected_kg: float | None, ended_s: float | None = None) -> None:
        """An attempt set aside after its m(t) read ``collected_kg`` at rig time ``ended_s``
        (None: it had no m(t) yet): those grains left the vessel too; the flow after its last
        reading is counted from then."""
        if math.isnan(self.vessel_kg):
            return
        if collected_kg is not None and math.isfinite(collected_kg):
            self._moved(collected_kg)
            self._since_s = ended_s if ended_s is not None else self.rig.clock.now()

    def _moved(self, mass_kg: float) -> None:
        """``mass_kg`` fell from the vessel into the collector."""
        mass_kg = max(float(mass_kg), 0.0)
        self.vessel_kg = max(0.0, self.vessel_kg - mass_kg)
        self.collector_kg += mass_kg

    def restore(self, vessel_kg: float | None, grain_key, collector_kg: float | None = None) -> None:
        """Resume: the estimate journalled with the last finished step."""
        if vessel_kg is not None:
            self.vessel_kg = float(vessel_kg)
        if collector_kg is not None:
            self.collector_kg = float(collector_kg)
        if grain_key is not None:
            self.grain_key = tuple(grain_key)

    def restore_estimate(self, estimate: BedEstimate | None) -> None:
        """Resume: the estimate a journal record carries (None: it carries none)."""
        if estimate is not None:
            self.restore(estimate.bed_estimate_kg, estimate.bed_grains, estimate.bed_collector_kg)

    def estimate(self) -> BedEstimate:
        """What resuming needs to go on estimating the bed (hardware) after this step."""
        return BedEstimate(
            None if math.isnan(self.vessel_kg) else self.vessel_kg,
            list(self.grain_key) if self.grain_key else None,
            self.collector_kg,
        )
