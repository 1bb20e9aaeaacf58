"""SimWorld: the one simulated apparatus that every simulated device is a view on.

It holds the vessel's inventory, the grains in the collector, the hole and grains fitted, the
vessel's vibration, and time. Devices advance it lazily to the clock's time when they are
read, so nothing is computed between readings that nobody asked for.

Flow noise is grain counting: the grains landing in an interval are Poisson-distributed
about the model's mean (relative noise 1/√N over N grains). Each repeat also draws a flux
factor (``repeat_scatter_fraction``), the repeat-to-repeat scatter of a real bed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labflux import physics
from labflux.flux_model import FlowState, FluxModel
from labflux.hal import OperatorStep, SetupSI
from labflux.sim.clock import VirtualClock
from labflux.sim.config import SimRigConfig


@dataclass
class Drive:
    """The vessel's vibration: Γ relaxes from ``gamma_from`` towards ``gamma_to`` after ``t0_s``."""

    frequency_hz: float = 0.0
    gamma_from: float = 0.0
    gamma_to: float = 0.0
    t0_s: float = 0.0
    tau_s: float = 0.25

    def gamma_at(self, t_s: float) -> float:
        if self.tau_s <= 0 or t_s <= self.t0_s:
            return self.gamma_from if t_s <= self.t0_s else self.gamma_to
        w = math.exp(-(t_s - self.t0_s) / self.tau_s)
        return self.gamma_to + (self.gamma_from - self.gamma_to) * w


def flow_state(
    hole_diameter_m: float,
    grain_diameter_m: float,
    bulk_density_kg_m3: float,
    frequency_hz: float,
    gamma: float,
    bed_layers: float,
) -> FlowState:
    """The state a flux model is asked for, rounded so its cache sees a handful of states a point
    (an expensive model is given the set-point and the depth to ten layers: ``steady_state_only``)."""
    return FlowState(*_flow_key(hole_diameter_m, grain_diameter_m, bulk_density_kg_m3, frequency_hz, gamma, bed_layers))


def _flow_key(
    hole_diameter_m: float,
    grain_diameter_m: float,
    bulk_density_kg_m3: float,
    frequency_hz: float,
    gamma: float,
    bed_layers: float,
) -> tuple[float, ...]:
    """``flow_state``'s fields as a tuple: the SimWorld's cache key (cheaper to make and hash than
    the dataclass, on every reading)."""
    return (hole_diameter_m, grain_diameter_m, bulk_density_kg_m3, round(frequency_hz, 6), round(gamma, 4), bed_layers)


#: A world before its first operator step: no plate, no grains (the default densities).
NO_SETUP = SetupSI(-1, "none", 0.0, 0.0, physics.BULK_DENSITY_KG_M3, physics.PARTICLE_DENSITY_KG_M3)
#: The setup's fields a snapshot keeps (the journal's ``rig_state``), by their names there.
SETUP_KEYS = ("hole_diameter_m", "grain_diameter_m", "bulk_density_kg_m3", "particle_density_kg_m3")


class SimWorld:
    def __init__(self, config: SimRigConfig, flux_model: FluxModel, clock: VirtualClock):
        self.config = config
        self.flux_model = flux_model
        self.clock = clock
        self.t_s = clock.now()
        self.setup = NO_SETUP  #: the hole plate and grains fitted (an operator step fits them)
        self.vessel_mass_kg = 0.0
        self.collected_kg = 0.0  #: grains in the collector
        self.drive = Drive(tau_s=config.sim_shaker.plant.time_constant_s)
        self.output_on = False
        #: (f, Γ) the shaker was last asked for; (0, 0) when stopped
        self.setpoint: tuple[float, float] = (0.0, 0.0)
        self.rng = np.random.default_rng(0)
        self.repeat_factor = 1.0
        self._flux_cache: dict[tuple[float, ...], float] = {}  #: ``_flow_key`` → the model's flux
        #: Devices with state of their own (the shaker's control loop) register
        #: ``name: (get, set)`` here; it travels in the snapshot, so a resume continues exactly.
        self.state_hooks: dict = {}
        #: the fraction of the falling grains that miss the collector (an injected fault, 0 normally)
        self.collector_miss_fraction = 0.0
        self._masses: tuple = (None, (math.inf, 0.0))  #: (setup, ``_setup_masses()``)

    # -- noise ---------------------------------------------------------------------------
    def seed_repeat(self, key: tuple[int, ...]) -> None:
        self.rng = np.random.default_rng([int(k) for k in key])
        self.repeat_factor = max(0.0, 1.0 + self.config.continuum.repeat_scatter_fraction * self.rng.standard_normal())

    # -- operator actions ----------------------------------------------------------------
    def apply(self, step: OperatorStep) -> None:
        """Carry out an operator step at once: fit the setup, empty the collector, fill the bed."""
        if step.fits_setup:
            self.fit_setup(step.setup)
        if step.empties_collector:
            self.empty_collector()
        if step.fill_to_layers:
            self.fill_to_layers(step.fill_to_layers)

    def fit_setup(self, setup: SetupSI) -> None:
        self.advance_to(self.clock.now())
        if setup.grain_diameter_m != self.setup.grain_diameter_m:
            self.vessel_mass_kg = 0.0  # changing grains empties the vessel
        self.setup = setup

    def fill_to_layers(self, layers: float) -> None:
        self.advance_to(self.clock.now())
        self.vessel_mass_kg = max(self.vessel_mass_kg, layers * self.layer_mass_kg)

    def empty_vessel(self) -> None:
        """Every grain out of the vessel at once (an injected fault: a forgotten refill)."""
        self.advance_to(self.clock.now())
        self.vessel_mass_kg = 0.0

    def empty_collector(self) -> None:
        self.advance_to(self.clock.now())
        self.collected_kg = 0.0

    # -- state -----------------------------------------------------------------------------
    @property
    def layer_mass_kg(self) -> float:
        return self._setup_masses()[0]

    def _setup_masses(self) -> tuple[float, float]:
        """(a grain layer's mass in the vessel, one grain's mass) for the setup fitted, worked
        out once a setup (every reading asks them); inf and 0 before grains are fitted."""
        setup, masses = self._masses
        if setup is not self.setup:
            d = self.setup.grain_diameter_m
            masses = (
                (
                    physics.layer_mass_kg(d, self.setup.bulk_density_kg_m3, self.config.vessel.diameter_mm * 1e-3),
                    physics.grain_mass_kg(d, self.setup.particle_density_kg_m3),
                )
                if d > 0
                else (math.inf, 0.0)
            )
            self._masses = (self.setup, masses)
        return masses

    def bed_mass_kg(self) -> float:
        """The grains in the vessel now (exact: the world follows every grain it lets fall)."""
        self.advance_to(self.clock.now())
        return self.vessel_mass_kg

    @property
    def bed_layers(self) -> float:
        return self.vessel_mass_kg / self.layer_mass_kg if self.setup.grain_diameter_m > 0 else 0.0

    def gamma_at(self, t_s: float) -> float:
        return self.drive.gamma_at(t_s)

    def mean_flux_kg_s(self, t_s: float | None = None) -> float:
        """The model's mean flux now (repeat factor included), 0 with an empty vessel."""
        if self.vessel_mass_kg <= 0 or self.setup.grain_diameter_m <= 0:
            return 0.0
        t = self.t_s if t_s is None else t_s
        gamma = self.gamma_at(t)
        f = self.drive.frequency_hz if gamma > 0 else 0.0
        layers = round(self.bed_layers, 1)
        if getattr(self.flux_model, "steady_state_only", False):
            # An expensive model (the DEM) is asked for steady states only: the shaker's
            # set-point rather than the loop's every step, the depth to ten layers (Φ depends
            # on it by under 10 % over 20–90 layers), so a point costs one or two scenes.
            if gamma > 0:
                f, gamma = self.setpoint if self.setpoint[1] > 0 else (f, float(f"{gamma:.2g}"))
            layers = round(self.bed_layers, -1)
        setup = self.setup
        key = _flow_key(setup.hole_diameter_m, setup.grain_diameter_m, setup.bulk_density_kg_m3, f, gamma, layers)
        flux = self._flux_cache.get(key)
        if flux is None:
            flux = self.flux_model.mean_flux_kg_s(FlowState(*key))
            if len(self._flux_cache) > 100_000:
                self._flux_cache.clear()
            self._flux_cache[key] = flux
        return flux * self.repeat_factor

    def impact_load_kg(self, flux_kg_s: float) -> float:
        """Extra load of the stream landing on the collector, in kg on the pan."""
        return physics.stream_impact_load_kg(flux_kg_s, self.config.sim_balance.fall_height_mm * 1e-3)

    # -- time --------------------------------------------------------------------------------
    def advance_to(self, t_s: float) -> None:
        """Let grains flow until ``t_s``."""
        if t_s > self.t_s:
            self.sample_collected(np.array([t_s]))

    def sample_collected(self, times_s: np.ndarray, flux_kg_s: float | None = None) -> np.ndarray:
        """Collected mass at each (increasing, future) time, advancing the world to the last.

        The flux is evaluated once per call, at its start: callers ask for chunks of about a
        second, over which the bed's depth and the drive do not change measurably. A caller
        that asked ``mean_flux_kg_s()`` just before (the balance's stream) passes it on.
        """
        times_s = np.asarray(times_s, dtype=np.float64)
        if times_s.size == 0:
            return times_s
        # the intervals from the world's time on (np.diff with prepend, without its concatenation)
        dts = np.empty(times_s.shape)
        dts[0] = times_s[0] - self.t_s
        np.subtract(times_s[1:], times_s[:-1], out=dts[1:])
        if dts.min() < -1e-12:  # (a NaN interval passes, as it passed ``(dts < -1e-12).any()``)
            raise ValueError("the simulated world cannot go back in time")
        flux = self.mean_flux_kg_s() if flux_kg_s is None else flux_kg_s
        grain_kg = self._setup_masses()[1]
        if flux > 0 and grain_kg > 0:
            grains = self.rng.poisson(np.maximum(dts, 0.0) * flux / grain_kg)
            increments = grains * grain_kg
            total = float(increments.sum())
            if total > self.vessel_mass_kg:  # the vessel runs dry during this chunk
                cum = np.minimum(np.cumsum(increments), self.vessel_mass_kg)
                increments = np.diff(cum, prepend=0.0)
                total = self.vessel_mass_kg
            landed = 1.0 - self.collector_miss_fraction  # the rest misses the collector (a fault)
            cum = increments.cumsum()
            collected = self.collected_kg + (cum * landed if landed != 1.0 else cum)  # x · 1.0 is x, bit for bit
            self.collected_kg += total * landed
            self.vessel_mass_kg = max(0.0, self.vessel_mass_kg - total)
        else:
            collected = np.full(times_s.shape, self.collected_kg)
        self.t_s = float(times_s[-1])
        return collected

    # -- resume ---------------------------------------------------------------------------
    def snapshot(self) -> dict:
        self.advance_to(self.clock.now())
        return {
            "t_s": self.t_s,
            **{key: getattr(self.setup, key) for key in SETUP_KEYS},
            "vessel_mass_kg": self.vessel_mass_kg,
            "collected_kg": self.collected_kg,
            "output_on": self.output_on,
            "setpoint": list(self.setpoint),
            "drive": [self.drive.frequency_hz, self.drive.gamma_from, self.drive.gamma_to, self.drive.t0_s],
            "devices": {name: get() for name, (get, _) in self.state_hooks.items()},
        }

    def restore(self, state: dict) -> None:
        self.clock.set(state["t_s"])
        self.t_s = state["t_s"]
        self.setup = SetupSI(-1, "restored", *(float(state[key]) for key in SETUP_KEYS))
        for key in ("vessel_mass_kg", "collected_kg", "output_on"):
            setattr(self, key, state[key])
        self.setpoint = tuple(state["setpoint"])
        f, g0, g1, t0 = state["drive"]
        self.drive = Drive(f, g0, g1, t0, self.config.sim_shaker.plant.time_constant_s)
        for name, device_state in state.get("devices", {}).items():
            if name in self.state_hooks:
                self.state_hooks[name][1](device_state)
