"""Simulated instruments: views on one SimWorld that implement the roles of ``labflux.hal``."""

from __future__ import annotations

import math
from typing import Iterator

import numpy as np

from labflux.errors import BalanceOverload, ShakerFault
from labflux.hal import MassBlock, MassReading, SettleCriteria, SettleReport, VibrationReading
from labflux.rigspec import Envelope
from labflux.errors import EnvelopeError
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
        return np.round(np.round(net / self.readability_kg) * self.readability_kg, 10)

    def _check(self, gross_kg: np.ndarray, t_s: np.ndarray) -> None:
        over = gross_kg > self.capacity_kg
        if np.any(over):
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
            gross = self._gross(self.world.sample_collected(times), flux)
            self._check(gross, times)
            done += n
            yield MassBlock(times, self._display(gross), np.full(n, self._stable(flux)))


class SimAccelerometers:
    """Two rim sensors reading the vessel's Γ, with a calibration mismatch and noise."""

    def __init__(self, world: SimWorld):
        self.world = world
        cfg = world.config.sim_shaker
        self._gain_a = 1.0 - 0.5 * cfg.sensor_mismatch_fraction
        self._gain_b = 1.0 + 0.5 * cfg.sensor_mismatch_fraction
        self._noise = cfg.sensor_noise_fraction

    def read(self) -> VibrationReading:
        t = self.world.clock.now()
        gamma = self.world.gamma_at(t)
        na, nb = self.world.rng.standard_normal(2)
        return VibrationReading(
            t_s=t,
            frequency_hz=self.world.drive.frequency_hz,
            gamma_a=max(0.0, gamma * self._gain_a * (1.0 + self._noise * na)),
            gamma_b=max(0.0, gamma * self._gain_b * (1.0 + self._noise * nb)),
        )


class SimShaker:
    """The shaker under closed-loop control: Γ approaches the set-point with the loop's time
    constant (the loop holds the mean of the two sensors on target)."""

    def __init__(self, world: SimWorld, accelerometers: SimAccelerometers, envelope: Envelope):
        self.world = world
        self.accelerometers = accelerometers
        self.envelope = envelope
        self.events: list[tuple[float, str, float, float]] = []  #: (t_s, what, f, Γ) for diagnosis

    @property
    def driven(self) -> bool:
        return self.world.output_on

    def drive(self, frequency_hz: float, gamma: float) -> None:
        problems = self.envelope.drive_problems(frequency_hz, gamma)
        if problems:
            raise EnvelopeError(f"shaker refused f = {frequency_hz:g} Hz, Γ = {gamma:g}: " + "; ".join(problems))
        w = self.world
        t = w.clock.now()
        w.advance_to(t)
        now_gamma = w.gamma_at(t) if w.drive.frequency_hz == frequency_hz else 0.0
        if w.output_on and w.drive.frequency_hz == frequency_hz and w.drive.gamma_to == gamma:
            return
        if w.output_on and w.drive.frequency_hz != frequency_hz:
            self._ramp_down()
            now_gamma = 0.0
        w.drive = Drive(frequency_hz, now_gamma, gamma, t, w.config.sim_shaker.response_time_s)
        w.output_on = True
        self.events.append((t, "drive", frequency_hz, gamma))

    def wait_settled(self, criteria: SettleCriteria) -> SettleReport:
        w = self.world
        clock = w.clock
        target = w.drive.gamma_to
        if not w.output_on or target <= 0:
            raise ShakerFault("wait_settled called with the shaker off")
        start = clock.now()
        held = 0.0
        while True:
            clock.sleep(criteria.poll_s)
            r = self.accelerometers.read()
            ok = all(
                g > 0 and abs(20.0 * math.log10(g / target)) < criteria.tolerance_db for g in (r.gamma_a, r.gamma_b)
            )
            held = held + criteria.poll_s if ok else 0.0
            elapsed = clock.now() - start
            if held >= criteria.hold_s - 1e-9:
                return SettleReport(True, elapsed, r.gamma_a, r.gamma_b)
            if elapsed > criteria.timeout_s:
                self.stop()
                raise ShakerFault(
                    f"Γ did not settle within {criteria.tolerance_db:g} dB of {target:g} in {criteria.timeout_s:g} s "
                    f"(sensors read {r.gamma_a:.3g} and {r.gamma_b:.3g}); shaker switched off"
                )

    def _ramp_down(self) -> None:
        w = self.world
        t = w.clock.now()
        ramp = w.config.sim_shaker.ramp_down_s
        w.advance_to(t)
        w.drive = Drive(w.drive.frequency_hz, w.gamma_at(t), 0.0, t, ramp / 5.0 if ramp > 0 else 0.0)
        if ramp > 0:
            w.clock.sleep(ramp)
            w.advance_to(w.clock.now())
        w.drive = Drive(0.0, 0.0, 0.0, w.clock.now(), w.config.sim_shaker.response_time_s)

    def stop(self) -> None:
        w = self.world
        if not w.output_on:
            return
        self._ramp_down()
        w.output_on = False
        self.events.append((w.clock.now(), "off", 0.0, 0.0))


class SimOperator:
    """Operator steps done at once on the simulated rig."""

    def __init__(self, world: SimWorld):
        self.world = world

    def perform(self, step) -> None:
        w = self.world
        if step.kind in ("prepare", "change_setup"):
            s = step.setup
            w.fit_setup(s.hole_diameter_m, s.grain_diameter_m, s.bulk_density_kg_m3, s.particle_density_kg_m3)
        if step.kind == "empty_collector" or step.empty_collector:
            w.empty_collector()
        if step.fill_to_layers:
            w.fill_to_layers(step.fill_to_layers)
