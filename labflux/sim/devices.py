"""Simulated instruments: views on one SimWorld that implement the roles of ``labflux.hal``.

The accelerometers are the shaker's own loop (``GammaLoop.read``), as on hardware: one
sensor model (``labflux.sim.plant.SimVibrationSensors``) read through one loop.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from labflux.control import GammaLoop, LoopSettings
from labflux.errors import BalanceOverload
from labflux.hal import MassBlock, MassReading, OperatorStep, SettleCriteria, SettleReport
from labflux.rigspec import Envelope
from labflux.sim.plant import ShakerPlant, SimDriveOutput, SimVibrationSensors
from labflux.sim.world import Drive, SimWorld


class SimBalance:
    """A balance with capacity, readability, update rate, reading noise, the stream's impact
    force, a stable/dynamic flag, and overload (raised as ``BalanceOverload``)."""

    def __init__(self, world: SimWorld):
        self.world = world
        spec = world.config.balance
        self.rate_hz = spec.rate_hz
        self.capacity_kg = spec.capacity_g * 1e-3
        self.readability_kg = spec.readability_g * 1e-3
        self._noise_kg = world.config.sim_balance.noise_g * 1e-3
        self._pan_kg = spec.collector_mass_g * 1e-3
        self._tare_kg = 0.0
        self._last_sample_t_s = world.clock.now()

    def _gross(self, collected_kg: np.ndarray, flux_kg_s: float) -> np.ndarray:
        load = self._pan_kg + collected_kg + self.world.impact_load_kg(flux_kg_s)
        return load + self._noise_kg * self.world.rng.standard_normal(np.shape(collected_kg))

    def _display(self, gross_kg: np.ndarray) -> np.ndarray:
        net = gross_kg - self._tare_kg
        # Whole counts of the readability, printed without binary noise (as a balance shows them).
        return (np.round(net / self.readability_kg) * self.readability_kg).round(10)

    def _check(self, gross_kg: np.ndarray, t_s: np.ndarray) -> None:
        over = gross_kg > self.capacity_kg
        if over.any():
            t = float(np.asarray(t_s)[np.argmax(over)])
            raise BalanceOverload(
                f"balance overloaded at t = {t:.1f} s: load above its {self.capacity_kg * 1e3:g} g capacity"
            )

    def _stable(self, flux_kg_s: float) -> bool:
        return flux_kg_s * 1.0 < self.readability_kg and self._noise_kg < self.readability_kg

    def _gross_now(self) -> tuple[float, np.ndarray]:
        t = self.world.clock.now()
        self.world.advance_to(t)
        return t, self._gross(np.array([self.world.collected_kg]), self.world.mean_flux_kg_s())

    def read(self) -> MassReading:
        t, gross = self._gross_now()
        flux = self.world.mean_flux_kg_s()
        self._check(gross, np.array([t]))
        return MassReading(t, float(self._display(gross)[0]), self._stable(flux))

    def tare(self) -> None:
        t, gross = self._gross_now()
        self._check(gross, np.array([t]))
        self._tare_kg = float(np.round(gross[0] / self.readability_kg) * self.readability_kg)

    def stream(self, duration_s: float, chunk_s: float = 1.0) -> Iterator[MassBlock]:
        clock = self.world.clock
        period = 1.0 / self.rate_hz
        n_total = int(round(duration_s * self.rate_hz))
        per_chunk = max(1, int(round(chunk_s * self.rate_hz)))
        t0 = clock.now()
        self.world.advance_to(t0)
        done = 0
        while done < n_total:
            n = min(per_chunk, n_total - done)
            times = t0 + period * np.arange(done + 1, done + n + 1)
            clock.sleep(float(times[-1]) - clock.now())
            flux = self.world.mean_flux_kg_s()
            gross = self._gross(self.world.sample_collected(times, flux), flux)
            self._check(gross, times)
            done += n
            yield MassBlock(times, self._display(gross), np.full(n, self._stable(flux)))


def _json_float(v):
    """NaN is not JSON: journal it as null."""
    return None if isinstance(v, float) and math.isnan(v) else v


class SimShaker:
    """The shaker under the closed Γ loop of ``labflux.control`` (the one the hardware rig
    runs), driving the shaker plant of ``labflux.sim.plant`` on this world: loop check at
    −20 dB, clipped dB steps, envelope clamp, abort checks, ramp down on stop."""

    def __init__(self, world: SimWorld, envelope: Envelope):
        self.world = world
        self.envelope = envelope
        self.plant = ShakerPlant(world)
        self.output = SimDriveOutput(self.plant)
        self.sensors = SimVibrationSensors(self.plant)
        self.loop = GammaLoop(
            self.output,
            self.sensors,
            world.clock,
            envelope,
            nominal_gain=self.plant.nominal_gain,
            settings=LoopSettings(ramp_down_s=world.config.sim_shaker.ramp_down_s),
        )
        self.events: list[tuple[float, str, float, float]] = []  #: (t_s, what, f, Γ) for diagnosis
        world.state_hooks["shaker"] = (self._get_state, self._set_state)

    _LOOP_FIELDS = (
        "frequency_hz",
        "target_gamma",
        "vpp",
        "gain_gamma_per_vpp",
        "settled",
        "armed",
        "in_tolerance",
        "disagree",
        "updates",
        "drive_started_s",
    )

    def _get_state(self) -> dict:
        st, out = self.loop.state, self.output
        return {
            "loop": {k: _json_float(getattr(st, k)) for k in self._LOOP_FIELDS},
            "output": [out._f, out._v, out._on],
            "plant": [self.plant.frequency_hz, self.plant.vpp, self.plant.on],
            "sensors_frequency_hz": self.sensors.frequency_hz,
            "tau_s": self.world.drive.tau_s,
        }

    def _set_state(self, state: dict) -> None:
        for k, v in state["loop"].items():
            setattr(self.loop.state, k, math.nan if v is None else v)
        self.output._f, self.output._v, self.output._on = state["output"]
        self.plant.frequency_hz, self.plant.vpp, self.plant.on = state["plant"]
        self.sensors.frequency_hz = state["sensors_frequency_hz"]
        d = self.world.drive
        self.world.drive = Drive(d.frequency_hz, d.gamma_from, d.gamma_to, d.t0_s, state["tau_s"])

    @property
    def driven(self) -> bool:
        return self.loop.driven or self.world.output_on

    def drive(self, frequency_hz: float, gamma: float) -> None:
        if self.world.output_on and not self.loop.driven:
            self._off_restored()
        t = self.world.clock.now()
        self.loop.drive(frequency_hz, gamma)
        self.world.setpoint = (frequency_hz, gamma)
        self.events.append((t, "drive", frequency_hz, gamma))

    def wait_settled(self, criteria: SettleCriteria) -> SettleReport:
        try:
            return self.loop.wait_settled(criteria)
        finally:
            if not self.driven and (not self.events or self.events[-1][1] != "off"):
                self.events.append((self.world.clock.now(), "off", 0.0, 0.0))

    def _off_restored(self) -> None:
        """A resumed world may say the output is on while this loop never drove it."""
        w = self.world
        t = w.clock.now()
        w.advance_to(t)
        w.drive = Drive(w.drive.frequency_hz, w.gamma_at(t), 0.0, t, w.config.sim_shaker.ramp_down_s / 5.0)
        w.clock.sleep(w.config.sim_shaker.ramp_down_s)
        w.advance_to(w.clock.now())
        w.drive = Drive(0.0, 0.0, 0.0, w.clock.now(), 0.0)
        w.output_on = False

    def emergency_off(self) -> str:
        """Output off at once (the watchdog's path); the simulated generator always answers."""
        self.output.output_off_now()
        return "off"

    def stop(self) -> None:
        if not self.driven:
            return
        if self.loop.driven:
            self.loop.stop()
        if self.world.output_on:
            self._off_restored()
        self.world.setpoint = (0.0, 0.0)
        self.events.append((self.world.clock.now(), "off", 0.0, 0.0))


class SimOperator:
    """Operator steps done at once on the simulated rig."""

    label = "operator (done by the simulated rig)"
    waits_for_person = False

    def __init__(self, world: SimWorld):
        self.world = world

    def perform(self, step: OperatorStep) -> None:
        self.world.apply(step)
