"""The planner's inventory: the grains in the vessel and in the collector, followed through a plan.

It says which operator step (with the words the operator reads) comes before a setup or an
acquisition: fit the first plate and load the grains, change plate or grains, refill the bed
before it falls below its least depth, empty the collector before the balance passes its
capacity. It refuses an acquisition no refill or emptying can make possible.
"""

from __future__ import annotations

from labflux import physics
from labflux.errors import UserError
from labflux.hal import OperatorStep, SetupSI
from labflux.rigspec import RigSpec

#: The planner drains this much more than the model's flux, for the repeat-to-repeat scatter.
DRAIN_MARGIN = 1.05
#: A batched visit tops the vessel up, or empties the collector, when it is more than this many
#: layers' mass from full or from empty (less is not worth the person's minute).
BATCH_SLACK_LAYERS = 1.0


class Inventory:
    """Bed and collector masses [kg] as the plan goes; every change goes through a method."""

    def __init__(self, rig: RigSpec):
        self.vessel = rig.vessel
        self.balance = rig.balance
        #: ``[visits] batch``: a visit does all the vessel and the collector need, not only what forced it
        self.batch = rig.visits.batch
        b = rig.balance
        #: what the collector may hold: the capacity less the margin and the empty collector
        self.capacity_kg = b.capacity_g * 1e-3 * (1.0 - b.load_margin_fraction) - b.collector_mass_g * 1e-3
        self.vessel_kg = 0.0
        self.collected_kg = 0.0
        self.setup: SetupSI | None = None

    # -- the bed -----------------------------------------------------------------------------
    def layer_kg(self, setup: SetupSI | None = None) -> float:
        s = setup or self.setup
        assert s is not None, "the bed's grains are known once a setup is fitted"
        return physics.layer_mass_kg(s.grain_diameter_m, s.bulk_density_kg_m3, self.vessel.diameter_mm * 1e-3)

    @property
    def full_kg(self) -> float:
        return self.vessel.max_layers * self.layer_kg()

    @property
    def floor_kg(self) -> float:
        return self.vessel.min_layers * self.layer_kg()

    @property
    def layers(self) -> float:
        return self.vessel_kg / self.layer_kg()

    # -- operator steps ---------------------------------------------------------------------
    @staticmethod
    def _key(s: SetupSI) -> tuple:
        return (s.hole_diameter_m, s.grain_diameter_m, s.bulk_density_kg_m3, s.particle_density_kg_m3)

    def fit(self, s: SetupSI) -> OperatorStep | None:
        """The step that fits setup ``s`` (None when it is fitted already)."""
        if self.setup is not None and self._key(s) == self._key(self.setup):
            return None
        first = self.setup is None
        new_grains = self.setup is None or self._key(s)[1:] != self._key(self.setup)[1:]
        full_g = self.vessel.max_layers * self.layer_kg(s) * 1e3
        hole, grain, layers = (
            f"{s.hole_diameter_m * 1e3:g}",
            f"{s.grain_diameter_m * 1e3:g}",
            f"{self.vessel.max_layers:g}",
        )
        if first:
            kind = "prepare"
            msg = (
                f"Fit the D = {hole} mm hole plate, load {grain} mm grains to {layers} layers ({full_g:.0f} g), "
                f"put the empty collector on the balance"
            )
        elif new_grains:
            kind = "change_setup"
            msg = (
                f"Change to the D = {hole} mm plate and {grain} mm grains: empty the vessel, "
                f"load {layers} layers ({full_g:.0f} g), empty the collector"
            )
        else:
            kind = "change_setup"
            msg = f"Change the hole plate to D = {hole} mm"
        step = OperatorStep(
            kind,
            msg,
            s,
            fill_to_layers=self.vessel.max_layers if new_grains else None,
            empty_collector=new_grains and self.collected_kg > 0,
        )
        self.setup = s
        if new_grains:
            self.vessel_kg = self.full_kg
            self.collected_kg = 0.0
        return step

    def check_acquisition(self, where: str, flux_kg_s: float, per_repeat_s: float, acquisition_s: float) -> None:
        """Refuse an acquisition that drains more than the bed may lose, or more than the
        balance holds, even from a full vessel and an empty collector."""
        drain_kg = flux_kg_s * per_repeat_s * DRAIN_MARGIN
        layer_kg = self.layer_kg()
        may_lose_kg = self.full_kg - self.floor_kg
        if drain_kg > may_lose_kg:
            most_s = may_lose_kg / (flux_kg_s * DRAIN_MARGIN) - (per_repeat_s - acquisition_s)
            raise UserError(
                f"{where}: one {acquisition_s:g} s acquisition drains {drain_kg / layer_kg:.0f} layers "
                f"at {flux_kg_s * 1e3:.3g} g/s, more than the {self.vessel.max_layers - self.vessel.min_layers:g} "
                f"the vessel may lose; use acquisition_s ≤ {max(most_s, 0):.0f} s or a smaller hole"
            )
        if drain_kg > self.capacity_kg:
            raise UserError(
                f"{where}: one acquisition collects {drain_kg * 1e3:.0f} g, more than the balance's "
                f"{self.balance.capacity_g:g} g capacity; shorten acquisition_s"
            )

    def before_acquisition(self, flux_kg_s: float, per_repeat_s: float) -> OperatorStep | None:
        """The refill or emptying an acquisition at this flux needs first (None when none)."""
        drain_kg = flux_kg_s * per_repeat_s * DRAIN_MARGIN
        refill = self.vessel_kg - drain_kg < self.floor_kg
        empty = self.collected_kg + drain_kg > self.capacity_kg
        if not (refill or empty):
            return None
        assert self.setup is not None, "an acquisition follows a fitted setup"
        if self.batch:  # the person is here anyway: top the vessel up and empty the collector
            refill = refill or self.vessel_kg < self.full_kg - BATCH_SLACK_LAYERS * self.layer_kg()
            empty = empty or self.collected_kg > BATCH_SLACK_LAYERS * self.layer_kg()
        parts = []
        if refill:
            parts.append(
                f"refill the vessel to {self.vessel.max_layers:g} layers "
                f"(add {(self.full_kg - self.vessel_kg) * 1e3:.0f} g)"
            )
        if empty:
            parts.append(f"empty the collector ({self.collected_kg * 1e3:.0f} g)")
        step = OperatorStep(
            "refill" if refill else "empty_collector",
            "; ".join(parts).capitalize(),
            self.setup,
            fill_to_layers=self.vessel.max_layers if refill else None,
            empty_collector=empty,
        )
        if refill:
            self.vessel_kg = self.full_kg
        if empty:
            self.collected_kg = 0.0
        return step

    def drain(self, mass_kg: float) -> None:
        """An acquisition moved ``mass_kg`` from the vessel to the collector."""
        self.vessel_kg -= mass_kg
        self.collected_kg += mass_kg
