"""The closed Γ loop: a signal generator and two accelerometers made into a ``Shaker``.

The practice it follows, in the project's own words, is docs/hardware.md, "The closed Γ loop":

- the set-point is checked against the envelope before anything is driven;
- loop check: the drive starts 20 dB below the level the nominal gain predicts, and both
  sensors must answer with the expected level and with each other (an open sensor reads
  about 0 g, and a naive loop would then drive to the maximum);
- the drive is then ramped up to the level the measured gain predicts, and each update sets
  V ← V · 10^(clip(k · err_dB, ±0.5 dB)/20), clamped to V_max(f), the drive at which the
  measured gain would reach the envelope's Γ limit at f (stroke, velocity, Γ_max);
- the control measure is the mean of the two complex fundamentals (a flipped sensor shows as
  a collapse, not a hidden error); settled when under 0.1 dB for several updates;
- abort checks (Γ far off target) are armed after settling; sensor disagreement in
  magnitude or phase warns, and aborts when it persists past the abort threshold;
- ``stop`` ramps down to the minimum before the output goes off; any fault or exception
  inside the loop switches the output off at once.

The loop needs a ``DriveOutput`` (``labflux.drivers.generator.ScpiGenerator`` on hardware,
``labflux.sim.plant.SimDriveOutput`` on the simulated rig) and ``VibrationSensors``
(``labflux.drivers.digitizer.DigitizerAccelerometers`` or ``labflux.sim.plant.SimVibrationSensors``).
"""

from __future__ import annotations

import cmath
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from labflux.errors import EnvelopeError, LinkLost, SensorFault, ShakerFault, ShakerLinkLost
from labflux.hal import Clock, SettleCriteria, SettleReport, VibrationReading

log = logging.getLogger("labflux.control")


class DriveOutput(Protocol):
    min_vpp: float
    max_vpp: float

    @property
    def output_on(self) -> bool: ...

    def prepare(self, frequency_hz: float, range_vpp: float) -> None:
        """Output off, sine at f, amplitude range fixed for up to ``range_vpp``, minimum level."""

    def set_frequency(self, frequency_hz: float) -> None: ...

    def set_vpp(self, vpp: float) -> None: ...

    def output(self, on: bool) -> None: ...

    def output_off_now(self) -> None:
        """Output off at once, whatever state the link is in."""


class Fundamentals(Protocol):
    """A measurement: complex peak fundamentals in g of sensors a and b (read-only members, as
    a frozen dataclass has them)."""

    @property
    def t_s(self) -> float: ...

    @property
    def frequency_hz(self) -> float: ...

    @property
    def complex_a(self) -> complex: ...

    @property
    def complex_b(self) -> complex: ...


class VibrationSensors(Protocol):
    frequency_hz: float | None

    def measure(self, frequency_hz: float) -> Fundamentals:
        """Fit the fundamental over whole cycles (lets the measurement's time pass)."""

    def window_s(self, frequency_hz: float) -> float: ...


@dataclass(frozen=True)
class LoopSettings:
    gain_k: float = 0.6  #: fraction of the dB error corrected per update
    max_step_db: float = 0.5  #: largest drive change per update
    settled_db: float = 0.1  #: |error| below which an update counts as settled
    settled_updates: int = 3  #: consecutive settled updates to call it settled
    loop_check_db: float = -20.0  #: first drive level, relative to the nominal prediction
    loop_check_tolerance_db: float = 12.0  #: allowed gap between expected and measured at the check
    plant_settle_s: float = 0.06  #: wait after a drive change before measuring
    loop_check_settle_s: float = 0.15  #: wait before the loop-check measurement (it sets the gain)
    ramp_up_steps: int = 4
    ramp_up_step_s: float = 0.02
    ramp_down_s: float = 0.3
    ramp_down_steps: int = 10
    mismatch_warn_fraction: float = 0.05  #: |a|/|b| − 1 that warns
    mismatch_abort_fraction: float = 0.10  #: … that aborts when it persists
    phase_warn_deg: float = 5.0
    phase_abort_deg: float = 10.0
    disagree_updates: int = 2  #: consecutive updates past the abort threshold before aborting
    abort_deviation_db: float = 3.0  #: after settling, |error| that aborts (lost control, silent sensor)
    #: V_max(f) puts the measured Γ at this fraction of the envelope's Γ limit: 0.5 % of room
    #: for measurement noise, so the true Γ stays inside while a set-point on the boundary
    #: still settles (0.5 % is 0.04 dB, inside the 0.1 dB band)
    envelope_margin: float = 0.995


@dataclass
class LoopState:
    frequency_hz: float = 0.0
    target_gamma: float = 0.0
    vpp: float = 0.0
    gain_gamma_per_vpp: float = math.nan  #: measured |Γ|/V at f
    settled: bool = False
    armed: bool = False
    in_tolerance: int = 0
    disagree: int = 0
    updates: int = 0
    drive_started_s: float = math.nan  #: when ``drive`` was called (settling time counts from here)
    plant_settled: bool = True  #: the plant had its full settling wait since the last drive change
    last: VibrationReading | None = None
    #: the last measurement's diagnostics where the sensors give them (distortion, peak, RMS)
    diagnostics: dict | None = None
    warnings: list[str] = field(default_factory=list)


class GammaLoop:
    """The ``Shaker`` role by closed-loop control of Γ.

    ``nominal_gain`` (Γ per Vpp at f, a number or a function of f) only sets the loop-check
    level; the loop measures the real gain. ``trace`` (if given) is called with
    (t_s, what, vpp, reading) after each measurement, for diagnosis and tests.
    """

    def __init__(
        self,
        output: DriveOutput,
        sensors: VibrationSensors,
        clock: Clock,
        envelope,
        nominal_gain: float | Callable[[float], float] = 1.0,
        settings: LoopSettings = LoopSettings(),
        trace: Callable | None = None,
    ):
        self.output = output
        self.sensors = sensors
        self.clock = clock
        self.envelope = envelope
        self.nominal_gain = nominal_gain if callable(nominal_gain) else (lambda f, g=float(nominal_gain): g)
        self.settings = settings
        self.trace = trace
        self.state = LoopState()
        #: (envelope, f, its Γ limit at f): the last ``max_gamma_at`` asked (every update asks it)
        self._gamma_limit: tuple = (None, math.nan, math.nan)

    # -- Shaker role -------------------------------------------------------------------------

    @property
    def driven(self) -> bool:
        return bool(self.output.output_on)

    def drive(self, frequency_hz: float, gamma: float) -> None:
        problems = self.envelope.drive_problems(frequency_hz, gamma)
        if problems:
            raise EnvelopeError(f"shaker refused f = {frequency_hz:g} Hz, Γ = {gamma:g}: " + "; ".join(problems))
        st = self.state
        if self.driven and st.frequency_hz == frequency_hz and st.target_gamma == gamma:
            return
        with self._fault_guard():
            if self.driven and st.frequency_hz != frequency_hz:
                self.stop()
            self.sensors.frequency_hz = frequency_hz
            st.frequency_hz, st.target_gamma = frequency_hz, gamma
            st.settled = st.armed = False
            st.in_tolerance = st.disagree = 0
            st.drive_started_s = self.clock.now()
            if not self.driven:
                self.output.prepare(frequency_hz, range_vpp=self.output.max_vpp)
                self._loop_check()
            self._ramp_to(min(self._vmax(), gamma / st.gain_gamma_per_vpp))

    def wait_settled(self, criteria: SettleCriteria) -> SettleReport:
        st = self.state
        if not self.driven or st.target_gamma <= 0:
            raise ShakerFault("wait_settled called with the shaker off")
        # settling time counts from the drive() that set this target; a repeat at the same
        # set-point (drive() had nothing to do) counts from now
        start = st.drive_started_s if math.isfinite(st.drive_started_s) else self.clock.now()
        st.drive_started_s = math.nan
        held_since = None
        updates = 0
        with self._fault_guard():
            while True:
                r = self.update()
                updates += 1
                err = self._error_db(r)
                now = self.clock.now()
                ok = st.in_tolerance >= self.settings.settled_updates and abs(err) < criteria.tolerance_db
                if ok and held_since is None:
                    held_since = now
                elif not ok:
                    held_since = None
                if held_since is not None and now - held_since >= criteria.hold_s - 1e-9:
                    st.settled = st.armed = True
                    return SettleReport(True, now - start, r.gamma_a, r.gamma_b)
                if now - start > criteria.timeout_s and updates >= criteria.min_updates:
                    raise ShakerFault(
                        f"Γ did not settle within {criteria.tolerance_db:g} dB of {st.target_gamma:g} at "
                        f"{st.frequency_hz:g} Hz in {criteria.timeout_s:g} s (sensors read {r.gamma_a:.3g} and "
                        f"{r.gamma_b:.3g} at {st.vpp:.3g} Vpp); output switched off"
                    )

    def stop(self) -> None:
        """Ramp down to the minimum, then switch the output off. Safe to call at any time."""
        out = self.output
        st = self.state
        try:
            if out.output_on:
                s = self.settings
                v0 = max(st.vpp, out.min_vpp)
                n = max(1, s.ramp_down_steps)
                for i in range(1, n + 1):
                    v = max(out.min_vpp, v0 * (1.0 - i / n))
                    if v < st.vpp:
                        out.set_vpp(v)
                        st.vpp = v
                    self.clock.sleep(s.ramp_down_s / n)
                out.output(False)
        except Exception:
            self._off_now()
            raise
        finally:
            st.settled = st.armed = False
            st.vpp = 0.0 if not out.output_on else st.vpp

    # -- the loop ----------------------------------------------------------------------------

    def read(self) -> VibrationReading:
        """A reading for the ``Accelerometers`` role. While driven and settled this is also a
        loop update with the abort checks armed, so Γ is held during acquisitions."""
        if self.driven and self.state.target_gamma > 0:
            with self._fault_guard():
                return self.update()
        f = self.sensors.frequency_hz or 0.0
        if not f:
            return VibrationReading(self.clock.now(), 0.0, 0.0, 0.0, 0.0)
        m = self.sensors.measure(f)
        return self._reading(m)

    def update(self) -> VibrationReading:
        """Measure, check, and correct the drive once."""
        st, s = self.state, self.settings
        m = self.sensors.measure(st.frequency_hz)
        r = self._reading(m)
        st.last = r
        st.updates += 1
        diag = getattr(m, "diagnostics", None)
        if callable(diag):
            st.diagnostics = diag()
            log.debug("f = %g Hz, Γ a/b = %.4g/%.4g, %s", st.frequency_hz, r.gamma_a, r.gamma_b, st.diagnostics)
        self._check_agreement(m, reading=r)
        mean = abs(0.5 * (m.complex_a + m.complex_b))
        err = self._error_db(r, mean)
        if st.armed and abs(err) > s.abort_deviation_db:
            self._fault(
                f"Γ {mean:.3g} is {err:+.1f} dB from the set-point {st.target_gamma:g} after settling "
                f"(sensors {r.gamma_a:.3g}, {r.gamma_b:.3g}): lost control or a silent sensor",
                SensorFault if st.disagree else ShakerFault,
            )
        if mean > 0 and st.vpp > 0 and st.plant_settled:
            # only a measurement the plant had time to settle for gives the gain (a lagging
            # one underestimates it, and V_max(f) would then let Γ past the envelope)
            st.gain_gamma_per_vpp = mean / st.vpp
        st.in_tolerance = st.in_tolerance + 1 if abs(err) < s.settled_db else 0
        step = max(-s.max_step_db, min(s.max_step_db, s.gain_k * err))
        if self.trace:
            self.trace(r.t_s, "update", st.vpp, r)
        new = min(self._vmax(), max(self.output.min_vpp, st.vpp * 10.0 ** (step / 20.0)))
        st.plant_settled = True
        if new != st.vpp:
            self.output.set_vpp(new)
            st.vpp = new
            # the plant's transient is in proportion to the step: a full wait after a big one,
            # half after a small one (the next gain estimate is skipped then)
            big = abs(step) >= s.settled_db
            self.clock.sleep(s.plant_settle_s if big else 0.5 * s.plant_settle_s)
            st.plant_settled = big
        return r

    # -- pieces ------------------------------------------------------------------------------

    def _reading(self, m: Fundamentals) -> VibrationReading:
        a, b = m.complex_a, m.complex_b
        phase = math.degrees(cmath.phase(b / a)) if abs(a) > 0 and abs(b) > 0 else 0.0
        return VibrationReading(m.t_s, m.frequency_hz, abs(a), abs(b), phase)

    def _error_db(self, r: VibrationReading, mean: float | None = None) -> float:
        """Set-point over measured, in dB (positive: drive more). A collapsed mean reads as
        the largest error the loop could act on."""
        if mean is None:
            mean = r.gamma_mean
        if mean <= 0:
            return 60.0
        return 20.0 * math.log10(self.state.target_gamma / mean)

    def _vmax(self) -> float:
        """V_max(f): the output limit, and the drive at which the measured gain reaches the
        envelope's Γ limit at f."""
        st = self.state
        limit = self.output.max_vpp
        g = st.gain_gamma_per_vpp
        if g > 0 and math.isfinite(g):
            limit = min(limit, self.settings.envelope_margin * self._max_gamma_at(st.frequency_hz) / g)
        return max(self.output.min_vpp, limit)

    def _max_gamma_at(self, frequency_hz: float) -> float:
        """The envelope's Γ limit at f, worked out once a frequency (a pure function of the two)."""
        envelope, f, limit = self._gamma_limit
        if envelope is not self.envelope or f != frequency_hz:
            limit = self.envelope.max_gamma_at(frequency_hz)
            self._gamma_limit = (self.envelope, frequency_hz, limit)
        return limit

    def _loop_check(self) -> None:
        st, s = self.state, self.settings
        f = st.frequency_hz
        expected = st.target_gamma * 10.0 ** (s.loop_check_db / 20.0)
        g_nom = float(self.nominal_gain(f))
        v0 = min(self.output.max_vpp, max(self.output.min_vpp, expected / g_nom))
        expected = v0 * g_nom
        self.output.set_vpp(v0)
        st.vpp = v0
        self.output.output(True)
        self.clock.sleep(s.loop_check_settle_s)
        m = self.sensors.measure(f)
        r = self._reading(m)
        if self.trace:
            self.trace(r.t_s, "loop_check", v0, r)
        tol = 10.0 ** (s.loop_check_tolerance_db / 20.0)
        for name, g in (("a", r.gamma_a), ("b", r.gamma_b)):
            if g < expected / tol:
                self._fault(
                    f"loop check at {f:g} Hz: sensor {name} reads Γ {g:.3g} at {v0:.3g} Vpp where about "
                    f"{expected:.3g} was expected (open or unplugged sensor, amplifier off?); output switched off",
                    SensorFault,
                )
            if g > expected * tol:
                self._fault(
                    f"loop check at {f:g} Hz: sensor {name} reads Γ {g:.3g} at {v0:.3g} Vpp, over "
                    f"{s.loop_check_tolerance_db:g} dB above the {expected:.3g} expected (wrong gain or sensitivity "
                    f"in the rig file?); output switched off",
                    SensorFault,
                )
        self._check_agreement(m, strict=True)
        mean = abs(0.5 * (m.complex_a + m.complex_b))
        st.gain_gamma_per_vpp = mean / v0

    def _ramp_to(self, v: float) -> None:
        st, s = self.state, self.settings
        v = min(self._vmax(), max(self.output.min_vpp, v))
        v0 = max(st.vpp, self.output.min_vpp)
        n = max(1, s.ramp_up_steps)
        for i in range(1, n + 1):
            vi = v0 * (v / v0) ** (i / n)
            self.output.set_vpp(vi)
            st.vpp = vi
            self.clock.sleep(s.ramp_up_step_s if i < n else s.plant_settle_s)

    def _check_agreement(self, m: Fundamentals, strict: bool = False, reading: VibrationReading | None = None) -> None:
        """The sensors' agreement in magnitude and phase; ``reading``: ``_reading(m)``, whose
        magnitudes and phase are the ones compared (every update has it: not worked out twice)."""
        st, s = self.state, self.settings
        if reading is None:
            reading = self._reading(m)
        abs_a, abs_b = reading.gamma_a, reading.gamma_b
        if abs_a == 0 or abs_b == 0:
            mismatch, phase = math.inf, 180.0
        else:
            mismatch = abs(abs_a / abs_b - 1.0)
            phase = abs(reading.phase_deg_b)
        bad = mismatch > s.mismatch_abort_fraction or phase > s.phase_abort_deg
        if bad:
            st.disagree += 1
            if strict or st.disagree >= s.disagree_updates:
                self._fault(
                    _disagreement(m, mismatch, phase) + " (rocking or a loose sensor); output switched off", SensorFault
                )
        else:
            st.disagree = 0
        if bad or mismatch > s.mismatch_warn_fraction or phase > s.phase_warn_deg:
            what = _disagreement(m, mismatch, phase)
            st.warnings.append(what)
            log.warning(what)

    def _off_now(self) -> None:
        try:
            self.output.output_off_now()
        except Exception as exc:  # noqa: BLE001 - nothing more can be done from here
            log.error("could not switch the output off: %s", exc)
        self.state.vpp = 0.0
        self.state.settled = self.state.armed = False

    def _fault(self, message: str, kind: type[ShakerFault] = ShakerFault) -> None:
        self._off_now()
        raise kind(message)

    def _fault_guard(self) -> _FaultGuard:
        return _FaultGuard(self)


def _disagreement(m: Fundamentals, mismatch: float, phase: float) -> str:
    """The sensors' disagreement in words (made only when it is told: every update checks it)."""
    a, b = m.complex_a, m.complex_b
    return (
        f"sensors disagree at {m.frequency_hz:g} Hz: Γ {abs(a):.3g} vs {abs(b):.3g} "
        f"({mismatch * 100:.1f} %), phase {phase:.1f}°"
    )


class _FaultGuard:
    """Inside the loop: any exception switches the output off at once; one that is not already
    a ``ShakerFault`` or ``EnvelopeError`` is raised as a ``ShakerFault`` saying so."""

    __slots__ = ("loop",)

    def __init__(self, loop: GammaLoop):
        self.loop = loop

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if exc is not None and isinstance(exc, Exception):
            self.loop._off_now()
            if isinstance(exc, LinkLost) and not isinstance(exc, ShakerFault):
                raise ShakerLinkLost(
                    f"shaker loop lost a link ({type(exc).__name__}: {exc}); output switched off "
                    f"(unconfirmed until the generator answers)"
                ) from exc
            if not isinstance(exc, (ShakerFault, EnvelopeError)):
                raise ShakerFault(f"shaker loop failed ({type(exc).__name__}: {exc}); output switched off") from exc
        return False
