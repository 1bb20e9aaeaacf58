"""Keysight InfiniiVision X-Series oscilloscopes (2000 X, 3000 X/T, 4000 X) as the
accelerometers' digitizer, using only commands of their programmer's guide.

Set up once (each write followed by ``:SYSTem:ERRor?`` until the queue is empty)::

    :ACQuire:TYPE NORMal
    :CHANnel<n>:DISPlay 1 / :COUPling DC / :SCALe <V/div> / :OFFSet 0     (n = 1, 2)
    :WAVeform:FORMat WORD / :BYTeorder MSBFirst / :UNSigned 0 / :POINts:MODE RAW

The scope has no sample-rate command: the record covers the screen, 10 divisions of
``:TIMebase:SCALe``, and ``:WAVeform:POINts`` points of it are transferred. So a window of
``points / rate`` seconds (whole cycles of the drive, as the loop asks) is
``:TIMebase:SCALe (points / rate) / 10`` with ``:WAVeform:POINts points``; the rate the
data really have is read back from the preamble's x increment. Each acquisition:
``:DIGitize CHANnel1,CHANnel2``, ``*OPC?``, then per channel ``:WAVeform:SOURce CHANnel<n>``,
``:WAVeform:PREamble?`` (format, type, points, count, xincrement, xorigin, xreference,
yincrement, yorigin, yreference) and ``:WAVeform:DATA?`` (an IEEE 488.2 definite-length block
of big-endian signed 16-bit words). volts = (code − yreference) · yincrement + yorigin.

DC coupling: the IEPE signal conditioner ahead of the scope powers the sensors and removes
their bias; the scope's own AC coupling (a few Hz high-pass) would cut Γ at 6 Hz.

Vertical scale: the ADC has 8 bits over ±4 divisions, so a small trace on a large scale is
a few codes tall and its fitted amplitude is off by up to a code. Each channel starts at
``volts_full_scale / 4`` per division and is re-ranged after every acquisition to put the
trace's peak at about 60 % of the screen (and taken again at once when the range shrank
more than twofold); a trace at the ADC's limits is clipped: it is
taken again at full scale once, and refused (never fitted) if it clips there too.
"""

from __future__ import annotations

import math

import numpy as np

from labflux.drivers.digitizer import Acquisition, ScpiDigitizer, decode_words, parse_preamble
from labflux.drivers.errors import DriverError
from labflux.drivers.link import LineTransport
from labflux.drivers.registry import DriverInfo
from labflux.drivers.scpi import ScpiParseError

#: *IDN? model prefixes of the InfiniiVision X-Series (DSO/MSO, 2000 X to 4000 X; "DSO-X" on older firmware).
MODELS = ("DSOX", "MSOX", "DSO-X", "MSO-X", "EDUX")

#: The fraction of ±4 divisions beyond which a sample counts as clipped (8-bit ADC: 127/128).
CLIP_FRACTION = 126.5 / 128
#: Re-range when the peak is outside this fraction of the screen, to ``TARGET_FRACTION``.
RANGE_LOW, TARGET_FRACTION = 0.35, 0.6
#: The guide's smallest vertical scale at 1 MΩ.
MIN_V_PER_DIV = 1e-3


class InfiniiVisionScope(ScpiDigitizer):
    """The digitizer interface of ``ScpiDigitizer`` (``configure(rate, points)``,
    ``acquire(channels)``) over an InfiniiVision X-Series scope."""

    kind = "InfiniiVision X-Series oscilloscope"
    expected_models = MODELS

    def __init__(
        self,
        transport: LineTransport,
        time_scale: float = 1.0,
        max_sample_rate_hz: float = 1e6,
        volts_full_scale: float = 2.0,
        channels: tuple[int, ...] = (1, 2),
    ):
        super().__init__(transport, time_scale=time_scale, max_sample_rate_hz=max_sample_rate_hz)
        if not (math.isfinite(volts_full_scale) and volts_full_scale > 0):
            raise ValueError(f"volts_full_scale must be > 0, not {volts_full_scale}")
        self.volts_full_scale = volts_full_scale
        self.channels = channels
        self.v_per_div = {ch: volts_full_scale / 4 for ch in channels}
        self._set_up = False

    def set_up(self) -> None:
        """Acquisition type, channels and waveform format (once per connection)."""
        self.write(":ACQuire:TYPE NORMal")
        for ch in self.channels:
            self.write(f":CHANnel{ch}:DISPlay 1")
            self.write(f":CHANnel{ch}:COUPling DC")
            self.write(f":CHANnel{ch}:SCALe {self.v_per_div[ch]:.6g}")
            self.write(f":CHANnel{ch}:OFFSet 0")
        self.write(":WAVeform:FORMat WORD")
        self.write(":WAVeform:BYTeorder MSBFirst")
        self.write(":WAVeform:UNSigned 0")
        self.write(":WAVeform:POINts:MODE RAW")
        self._set_up = True

    def configure(self, sample_rate_hz: float, points: int) -> None:
        """A window of ``points / sample_rate_hz`` seconds sampled ``points`` times."""
        if not self._set_up:
            self.set_up()
        if (sample_rate_hz, points) == (self.sample_rate_hz, self.points):
            return
        points = max(100, int(points))  # the guide's smallest transfer
        self.write(f":TIMebase:SCALe {points / sample_rate_hz / 10:.9g}")
        self.write(f":WAVeform:POINts {points}")
        self.sample_rate_hz, self.points = sample_rate_hz, points

    def acquire(self, channels=(1, 2)) -> Acquisition:
        """One acquisition of both channels; the sample rate is the preamble's. A clipped
        channel is taken again at full scale once."""
        try:
            before = dict(self.v_per_div)
            acq = self._acquire(channels)
            if any(self.v_per_div[ch] < before[ch] / 2 for ch in channels):
                acq = self._acquire(channels)  # a trace a few codes tall: again on its own range
            return acq
        except _Clipped as clip:
            if self.v_per_div[clip.channel] >= self.volts_full_scale / 4:
                raise DriverError(str(clip)) from None
            for ch in channels:
                self._set_scale(ch, self.volts_full_scale / 4)
            try:
                return self._acquire(channels)
            except _Clipped as again:
                raise DriverError(str(again)) from None

    def _set_scale(self, ch: int, v_per_div: float) -> None:
        v_per_div = float(f"{min(self.volts_full_scale / 4, max(MIN_V_PER_DIV, v_per_div)):.3g}")
        if v_per_div != self.v_per_div[ch]:
            self.write(f":CHANnel{ch}:SCALe {v_per_div:.6g}")
            self.v_per_div[ch] = v_per_div

    def _acquire(self, channels) -> Acquisition:
        window_real_s = self.points / self.sample_rate_hz / self.time_scale
        with self.transport.exchange():
            sources = ",".join(f"CHANnel{ch}" for ch in channels)
            self.write(f":DIGitize {sources}")
            done = self.query("*OPC?", timeout_s=window_real_s + self.transport.timeout_s).strip()
            if done not in ("1", "+1"):
                raise ScpiParseError(f"*OPC? reply {done!r}")
            volts = []
            rate = x0 = math.nan
            for ch in channels:
                self.write(f":WAVeform:SOURce CHANnel{ch}")
                pre = parse_preamble(self.query(":WAVeform:PREamble?"))
                self.transport.write_line(":WAVeform:DATA?")
                volts.append(decode_words(self.read_block(), pre))
                rate, x0 = 1.0 / pre.x_increment_s, pre.x_origin_s
            if len({len(v) for v in volts}) != 1:
                raise ScpiParseError(f"channels returned {[len(v) for v in volts]} points")
            for ch, v in zip(channels, volts):
                screen_v = 4 * self.v_per_div[ch]
                peak = float(np.max(np.abs(v))) if len(v) else 0.0
                if peak >= screen_v * CLIP_FRACTION:
                    raise _Clipped(
                        ch,
                        f"{self.transport.name}: channel {ch} clipped at ±{screen_v:.3g} V (raise "
                        "[digitizer] volts_full_scale, or lower the conditioner's gain)",
                    )
                if peak < RANGE_LOW * screen_v:
                    self._set_scale(ch, peak / TARGET_FRACTION / 4)
        return Acquisition(rate, x0, np.vstack(volts))


class _Clipped(DriverError):
    def __init__(self, channel: int, message: str):
        super().__init__(message)
        self.channel = channel


def _open(transport, section, clock) -> InfiniiVisionScope:
    return InfiniiVisionScope(
        transport,
        time_scale=getattr(clock, "time_scale", 1.0),
        max_sample_rate_hz=section.max_sample_rate_hz,
        volts_full_scale=section.volts_full_scale,
    )


DRIVER = DriverInfo(
    "digitizer",
    "infiniivision",
    _open,
    "Keysight InfiniiVision 2000/3000/4000 X-Series oscilloscope (the guide's :WAVeform subsystem)",
)
