"""A two-channel SCPI digitizer (oscilloscope-style waveform transfer) reading the IEPE
accelerometers, and the ``Accelerometers`` role on top of it.

Wire subset: ``ACQ:SRAT <Hz>``, ``ACQ:POIN <n>``, ``DIG`` (start one acquisition),
``*OPC?`` (1 when done), ``WAV:SOUR CHAN<n>``, ``WAV:FORM WORD``, ``WAV:PRE?`` (format,
type, points, count, xincrement, xorigin, xreference, yincrement, yorigin, yreference),
``WAV:DATA?`` (IEEE 488.2 definite-length block of big-endian int16), ``SYST:ERR?``.
volts = (code − yreference) · yincrement + yorigin; g = volts / (S[mV/g] / 1000).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labflux.drivers.clock import or_wall
from labflux.drivers.errors import DriverError, LinkTimeout, require_text
from labflux.drivers.link import LineTransport
from labflux.drivers.registry import DriverInfo
from labflux.drivers.scpi import ScpiInstrument, ScpiParseError, parse_block_header, parse_nrf
from labflux.drivers.sinefit import HarmonicFit, fit_harmonics
from labflux.hal import VibrationReading


@dataclass(frozen=True)
class Preamble:
    format: int
    type: int
    points: int
    count: int
    x_increment_s: float
    x_origin_s: float
    x_reference: float
    y_increment_v: float
    y_origin_v: float
    y_reference: float


def parse_preamble(text: str) -> Preamble:
    require_text(text, ScpiParseError)
    fields = text.strip().split(",")
    if len(fields) != 10:
        raise ScpiParseError(f"WAV:PRE? reply has {len(fields)} fields, not 10: {text[:80]!r}")
    try:
        v = [parse_nrf(f) for f in fields]
    except ScpiParseError as exc:
        raise ScpiParseError(f"WAV:PRE? reply {text[:80]!r}: {exc}") from None
    for i in (0, 1, 2, 3):
        if v[i] != int(v[i]) or v[i] < 0:
            raise ScpiParseError(f"WAV:PRE? field {i + 1} is not a count: {fields[i]!r} in {text[:80]!r}")
    pre = Preamble(int(v[0]), int(v[1]), int(v[2]), int(v[3]), *v[4:])
    if pre.format != 1:
        raise ScpiParseError(f"WAV:PRE? format {pre.format}: only WORD (1) is supported ({text[:80]!r})")
    if pre.points < 1 or pre.points > 10_000_000:
        raise ScpiParseError(f"WAV:PRE? points {pre.points} out of range ({text[:80]!r})")
    if not pre.x_increment_s > 0 or not pre.y_increment_v > 0:
        raise ScpiParseError(f"WAV:PRE? increments must be > 0: {text[:80]!r}")
    return pre


def decode_words(payload: bytes, pre: Preamble) -> np.ndarray:
    if len(payload) != 2 * pre.points:
        raise ScpiParseError(f"block holds {len(payload)} bytes; preamble says {pre.points} words")
    codes = np.frombuffer(payload, dtype=">i2").astype(np.float64)
    return (codes - pre.y_reference) * pre.y_increment_v + pre.y_origin_v


@dataclass(frozen=True)
class Acquisition:
    sample_rate_hz: float
    x_origin_s: float
    volts: np.ndarray  #: (channels, samples)


class ScpiDigitizer(ScpiInstrument):
    kind = "digitizer"

    def __init__(self, transport: LineTransport, time_scale: float = 1.0, max_sample_rate_hz: float = 100_000.0):
        super().__init__(transport)
        self.time_scale = time_scale
        self.max_sample_rate_hz = max_sample_rate_hz
        self.sample_rate_hz = math.nan
        self.points = 0

    def configure(self, sample_rate_hz: float, points: int) -> None:
        if (sample_rate_hz, points) == (self.sample_rate_hz, self.points):
            return
        self.write(f"ACQ:SRAT {sample_rate_hz:.6g}")
        self.write(f"ACQ:POIN {int(points)}")
        self.write("WAV:FORM WORD")
        self.sample_rate_hz = self.query_number("ACQ:SRAT?")
        self.points = int(self.query_number("ACQ:POIN?"))

    def read_block(self, timeout_s: float | None = None) -> bytes:
        """Read one definite-length block and its line end off the link. On a malformed
        block the rest of the input is discarded, so the next exchange starts clean."""
        t = self.transport
        with t.exchange():
            try:
                head = t.read_exact(2, timeout_s)
                if head[:1] != b"#" or not 0x31 <= head[1] <= 0x39:
                    raise ScpiParseError(f"not a definite-length block: {head!r}")
                digits = t.read_exact(head[1] - 0x30, timeout_s)
                _, length = parse_block_header(head + digits)
                payload = t.read_exact(length, timeout_s)
                self._eat_line_end(timeout_s)
            except ScpiParseError:
                t.discard_input()
                raise
            return payload

    def _eat_line_end(self, timeout_s):
        end = self.transport.read_exact(1, timeout_s)
        if end == b"\r":
            end = self.transport.read_exact(1, timeout_s)
        if end != b"\n":
            raise ScpiParseError(f"block not followed by a line end: {end!r}")

    def acquire(self, channels=(1, 2)) -> Acquisition:
        """One acquisition of ``points`` samples on each channel."""
        duration_real_s = self.points / self.sample_rate_hz / self.time_scale
        with self.transport.exchange():
            self.write("DIG")
            done = self.query("*OPC?", timeout_s=duration_real_s + self.transport.timeout_s).strip()
            if done != "1":
                raise ScpiParseError(f"*OPC? reply {done!r}")
            volts = []
            x0 = math.nan
            for ch in channels:
                self.write(f"WAV:SOUR CHAN{ch}")
                pre = parse_preamble(self.query("WAV:PRE?"))
                self.transport.write_line("WAV:DATA?")
                volts.append(decode_words(self.read_block(), pre))
                x0 = pre.x_origin_s
                rate = 1.0 / pre.x_increment_s
        return Acquisition(rate, x0, np.vstack(volts))


@dataclass(frozen=True)
class SensorCalibration:
    """An accelerometer's certificate: sensitivity [mV/g], serial number, calibration date."""

    sensitivity_mv_per_g: float
    serial_number: str = ""
    calibrated: str = ""


@dataclass(frozen=True)
class VibrationMeasurement:
    """Both sensors' harmonic fits at the drive frequency, in g (Γ of the fundamental = |c|)."""

    t_s: float
    frequency_hz: float
    a: HarmonicFit
    b: HarmonicFit

    @property
    def gamma_a(self) -> float:
        return self.a.amplitude

    @property
    def gamma_b(self) -> float:
        return self.b.amplitude

    @property
    def phase_deg_b(self) -> float:
        """Phase of b relative to a, in (−180, 180]."""
        if self.a.amplitude == 0 or self.b.amplitude == 0:
            return 0.0
        return math.degrees(np.angle(self.b.fundamental / self.a.fundamental))

    def diagnostics(self) -> dict:
        """Per sensor: 2f/3f distortion, true peak and RMS [g], residual noise [g]."""
        return {
            name: {"distortion": fit.distortion, "peak_g": fit.peak, "rms_g": fit.rms, "noise_g": fit.residual_rms}
            for name, fit in (("a", self.a), ("b", self.b))
        }

    @property
    def complex_a(self) -> complex:
        return self.a.fundamental

    @property
    def complex_b(self) -> complex:
        return self.b.fundamental

    @property
    def mean_fundamental(self) -> complex:
        """Mean of the complex fundamentals: a flipped sensor shows as a collapse."""
        return 0.5 * (self.a.fundamental + self.b.fundamental)


class DigitizerAccelerometers:
    """The ``Accelerometers`` role: two IEPE sensors through a digitizer.

    ``frequency_hz`` is the drive frequency to fit at (the control loop sets it).
    Each measurement covers at least ``cycles`` whole cycles and ``min_window_s``.
    """

    def __init__(
        self,
        digitizer: ScpiDigitizer,
        sensors: tuple[SensorCalibration, SensorCalibration],
        clock=None,
        cycles: int = 2,
        min_window_s: float = 0.02,
        samples_per_cycle: int = 64,
        conditioner_gain: float = 1.0,
    ):
        self.digitizer = digitizer
        #: V/V of the IEPE signal conditioner between the sensors and the digitizer
        self.conditioner_gain = conditioner_gain
        self.sensors = sensors
        self.clock = or_wall(clock)
        self.cycles = cycles
        self.min_window_s = min_window_s
        self.samples_per_cycle = samples_per_cycle
        self.frequency_hz: float | None = None

    def plan(self, frequency_hz: float) -> tuple[float, int]:
        """(sample rate, points) for a whole-cycle window at ``frequency_hz``."""
        cycles = max(self.cycles, math.ceil(self.min_window_s * frequency_hz))
        rate = min(self.digitizer.max_sample_rate_hz, self.samples_per_cycle * frequency_hz)
        rate = max(rate, 10.0 * frequency_hz)
        return rate, int(math.ceil(cycles * rate / frequency_hz))

    def window_s(self, frequency_hz: float) -> float:
        rate, n = self.plan(frequency_hz)
        return n / rate

    def measure(self, frequency_hz: float) -> VibrationMeasurement:
        rate, n = self.plan(frequency_hz)
        self.digitizer.configure(rate, n)
        acq = self.digitizer.acquire((1, 2))
        t = self.clock.now()
        fits = []
        for volts, cal in zip(acq.volts, self.sensors):
            g = volts / (cal.sensitivity_mv_per_g / 1000.0 * self.conditioner_gain)
            try:
                fits.append(fit_harmonics(g, acq.sample_rate_hz, frequency_hz, min_cycles=1))
            except ValueError as exc:
                raise DriverError(f"digitizer: cannot fit {frequency_hz:g} Hz: {exc}") from exc
        return VibrationMeasurement(t, frequency_hz, fits[0], fits[1])

    def read(self) -> VibrationReading:
        f = self.frequency_hz
        if not f:
            t = self.clock.now()
            return VibrationReading(t, 0.0, 0.0, 0.0, 0.0)
        m = self.measure(f)
        return VibrationReading(m.t_s, f, m.gamma_a, m.gamma_b, m.phase_deg_b)


__all__ = [
    "Acquisition",
    "DigitizerAccelerometers",
    "LinkTimeout",
    "Preamble",
    "ScpiDigitizer",
    "SensorCalibration",
    "VibrationMeasurement",
    "decode_words",
    "parse_preamble",
]


def _open(transport, section, clock) -> ScpiDigitizer:
    return ScpiDigitizer(transport, time_scale=or_wall(clock).time_scale, max_sample_rate_hz=section.max_sample_rate_hz)


DRIVER = DriverInfo(
    "digitizer", "scpi", _open, "generic two-channel SCPI digitizer (ACQ:SRAT, ACQ:POIN, DIG, WAV:PRE?, WAV:DATA?)"
)
