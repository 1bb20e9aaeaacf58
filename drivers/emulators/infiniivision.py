"""A Keysight InfiniiVision 3000T X-Series oscilloscope (DSOX3024T), the commands of its
programmer's guide that the accelerometer driver uses, parsed as the instrument does.

Mnemonics long or short in any case, enumerated arguments likewise (``NORMal``/``norm``),
each handler checking its range as the guide states it and queueing the instrument's error
otherwise (``-222`` data out of range, ``-224`` illegal parameter value, ``-114`` header
suffix out of range, ``-221`` settings conflict, ``-113`` undefined header: the generic
digitizer's ``ACQ:SRAT`` does not exist here). Analog channels 1-4.

Acquisition: the record covers the screen, 10 × ``:TIMebase:SCALe``; the raw sample rate is
the highest of the 1-2-5 series the memory allows (at most ``max_srate_hz``), and
``:WAVeform:POINts`` points are transferred, decimated from the raw record (RAW mode). Data
are 8-bit ADC codes; in WORD format they fill the upper byte (``code << 8``), as the real
instrument sends them; ``:WAVeform:UNSigned`` and ``:WAVeform:BYTeorder`` are honoured.
volts = (code − yreference) · yincrement + yorigin, yincrement = 8 · scale / 65536.
Sensors, noise and faults (``dead``, ``gain``, ``delay_s``) are ``DigitizerEmulator``'s.

``:WAVeform:DATA?`` answers an IEEE 488.2 definite-length block with the header the scopes
send: ``#8`` and eight digits of length (``#800001000``), whatever the format. Points modes:
``NORMal`` transfers the measurement record (the request rounded down to an even divisor of
1000: 100, 250, 500 or 1000 points), ``RAW`` and ``MAXimum`` (the scope is stopped after
``:DIGitize``) the raw record decimated to the request; ``:WAVeform:POINts NORMal|MAXimum|RAW``
sets the mode and asks for all its points. ``:MEASure:VPP?``, ``VRMS?``, ``VAMPlitude?`` and
``FREQuency?`` measure the last acquisition of a channel (``+9.9E+37`` when no measurement
can be made); ``:RUN``, ``:STOP``, ``:SINGle``, ``:AUToscale``, ``:ACQuire:COMPlete``,
``:TIMebase:RANGe``, the setup queries ``:TIMebase?`` and ``:CHANnel<n>?`` (a subset of the
fields, in the scope's ``HEADER;HEADER`` form) and the single preamble fields are answered.
"""

from __future__ import annotations

import math

import numpy as np

from labflux.drivers.emulators.digitizer import DigitizerEmulator
from labflux.drivers.emulators.scpi import mnemonic_matches

CHANNELS = 4
#: NORMal points mode: the measurement record, and the counts it transfers (even divisors of 1000)
NORMAL_RECORD = 1000
NORMAL_POINTS = (100, 250, 500, 1000)
#: what a measurement that cannot be made answers (the guides' infinity)
NO_MEASUREMENT = "+9.9E+37"


class InfiniiVisionEmulator(DigitizerEmulator):
    def __init__(
        self,
        *args,
        model: str = "DSOX3024T",
        max_srate_hz: float = 5e9,
        memory_points: int = 4_000_000,
        y_reference_shift: int = 0,
        **kw,
    ):
        super().__init__(*args, **kw)
        #: codes the reported y reference sits away from the format's own (the y origin moved
        #: with it, so the volts are the same): a driver must use both, not assume them 0
        self.y_reference_shift = y_reference_shift
        self.idn = f"KEYSIGHT TECHNOLOGIES,{model},MY{kw.get('seed', 0):08d},07.50.2021102830"
        self.max_srate_hz = max_srate_hz
        self.memory_points = memory_points
        self.coupling = ["DC"] * CHANNELS
        self.v_per_div = [1.0] * CHANNELS
        self.offset_v = [0.0] * CHANNELS
        self.display = [True, True, False, False]
        self.timebase_s_per_div = 1e-3
        self.acq_type = "NORM"
        self.wave_format = "BYTE"  # the instrument's default after *RST
        self.byte_order = "MSBF"
        self.unsigned = True
        self.points_mode = "NORM"
        self.points_requested = 1000
        self.acquired: tuple[int, ...] = ()
        self.running = True  #: acquiring continuously (:RUN), or stopped (:STOP, after :DIGitize)
        self.acq_complete_pct = 100
        self.measure_source = 1

    def _commands(self) -> list:
        return [
            (("CHANnel", "COUPling"), self._coupling),
            (("CHANnel", "SCALe"), self._vscale),
            (("CHANnel", "OFFSet"), self._offset),
            (("CHANnel", "DISPlay"), self._display),
            (("TIMebase", "SCALe"), self._tscale),
            (("ACQuire", "TYPE"), self._acq_type),
            (("DIGitize",), self._digitize),
            (("WAVeform", "SOURce"), self._wsour),
            (("WAVeform", "FORMat"), self._wform),
            (("WAVeform", "BYTeorder"), self._byteorder),
            (("WAVeform", "UNSigned"), self._unsigned),
            (("WAVeform", "POINts", "MODE"), self._points_mode),
            (("WAVeform", "POINts"), self._points),
            (("WAVeform", "PREamble"), self._wpre),
            (("WAVeform", "DATA"), self._wdata),
            (("WAVeform", "XINCrement"), self._pre_field(4)),
            (("WAVeform", "XORigin"), self._pre_field(5)),
            (("WAVeform", "XREFerence"), self._pre_field(6)),
            (("WAVeform", "YINCrement"), self._pre_field(7)),
            (("WAVeform", "YORigin"), self._pre_field(8)),
            (("WAVeform", "YREFerence"), self._pre_field(9)),
            (("WAVeform", "COUNt"), self._pre_field(3)),
            (("WAVeform", "TYPE"), self._wtype),
            (("TIMebase", "RANGe"), self._trange),
            (("TIMebase",), self._timebase_setup),
            (("CHANnel",), self._channel_setup),
            (("ACQuire", "COMPlete"), self._acq_complete),
            (("RUN",), self._run_state("RUN")),
            (("STOP",), self._run_state("STOP")),
            (("SINGle",), self._single),
            (("AUToscale",), self._autoscale),
            (("MEASure", "SOURce"), self._meas_source),
            (("MEASure", "VPP"), self._measure("VPP")),
            (("MEASure", "VRMS"), self._measure("VRMS")),
            (("MEASure", "VAMPlitude"), self._measure("VAMP")),
            (("MEASure", "FREQuency"), self._measure("FREQ")),
        ]

    # -- helpers -------------------------------------------------------------------------------

    def _choice(self, arg: str, specs: tuple[str, ...]) -> str | None:
        """The short form of the enumerated argument ``arg`` (long or short, any case)."""
        for spec in specs:
            if mnemonic_matches(arg.strip(), spec):
                return "".join(c for c in spec if c.isupper() or c.isdigit())
        self.push_error(-224, "Illegal parameter value")
        return None

    def _channel(self, s) -> int | None:
        ch = s[0]
        if not 1 <= ch <= CHANNELS:
            self.push_error(-114, "Header suffix out of range")
            return None
        return ch - 1

    def _source_arg(self, text: str) -> int | None:
        m = text.strip().upper()
        for prefix in ("CHANNEL", "CHAN"):
            if m.startswith(prefix) and m[len(prefix) :].isdigit():
                ch = int(m[len(prefix) :])
                if 1 <= ch <= CHANNELS:
                    return ch - 1
                break
        self.push_error(-224, "Illegal parameter value")
        return None

    # -- channels, time base, acquisition ------------------------------------------------------

    def _coupling(self, s, a, q):
        ch = self._channel(s)
        if ch is None:
            return None
        if q:
            return self.coupling[ch]
        v = self._choice(a, ("AC", "DC"))
        if v:
            self.coupling[ch] = v

    def _vscale(self, s, a, q):
        ch = self._channel(s)
        if ch is None:
            return None
        if q:
            return f"{self.v_per_div[ch]:+.5E}"
        v = self.number(a, 1e-3, 5.0)  # 1 mV/div to 5 V/div at 1 MΩ
        if v is not None:
            self.v_per_div[ch] = v

    def _offset(self, s, a, q):
        ch = self._channel(s)
        if ch is None:
            return None
        if q:
            return f"{self.offset_v[ch]:+.5E}"
        limit = 2.0 if self.v_per_div[ch] < 0.2 else 40.0  # the guide's offset ranges at 1 MΩ
        v = self.number(a, -limit, limit)
        if v is not None:
            self.offset_v[ch] = v

    def _display(self, s, a, q):
        ch = self._channel(s)
        if ch is None:
            return None
        if q:
            return "1" if self.display[ch] else "0"
        v = self.boolean(a)
        if v is not None:
            self.display[ch] = v

    def _tscale(self, s, a, q):
        if q:
            return f"{self.timebase_s_per_div:+.6E}"
        v = self.number(a, 2e-9, 50.0)
        if v is not None:
            self.timebase_s_per_div = v

    def _acq_type(self, s, a, q):
        if q:
            return self.acq_type
        v = self._choice(a, ("NORMal", "AVERage", "HRESolution", "PEAK"))
        if v:
            self.acq_type = v

    def raw_rate_hz(self) -> float:
        """The highest 1-2-5 sample rate whose record of the screen fits the memory."""
        span_s = 10 * self.timebase_s_per_div
        best = self.max_srate_hz
        while best * span_s > self.memory_points:
            mant = round(best / 10 ** math.floor(math.log10(best)), 6)
            best = best / 2.5 if mant == 5 else best / 2
        return best

    def raw_points(self) -> int:
        return max(1, int(round(self.raw_rate_hz() * 10 * self.timebase_s_per_div)))

    def transfer_points(self) -> int:
        """The points ``:WAVeform:DATA?`` sends in the current points mode."""
        if self.points_mode == "NORM" or (self.points_mode == "MAX" and self.running):
            record = min(NORMAL_RECORD, self.raw_points())
            allowed = [n for n in NORMAL_POINTS if n <= min(self.points_requested, record)]
            return allowed[-1] if allowed else min(NORMAL_POINTS[0], record)
        return min(self.points_requested, self.raw_points())

    def _digitize(self, s, a, q):
        chans = []
        for part in (p for p in a.split(",") if p.strip()) if a.strip() else []:
            ch = self._source_arg(part)
            if ch is None:
                return None
            chans.append(ch)
        if not chans:
            chans = [i for i in range(CHANNELS) if self.display[i]]
        for i in range(CHANNELS):  # the listed channels are turned on, the others off
            self.display[i] = i in chans
        self.acquired = tuple(chans)
        self.running = False  # :DIGitize leaves the scope stopped
        self.points = self.transfer_points()
        span_s = 10 * self.timebase_s_per_div
        self.rate_hz = self.points / span_s
        self._pending = (self._now(), self._now() + span_s)  # (start, end) in rig seconds
        self._data = None

    def _capture(self) -> None:
        assert self._pending is not None, "a capture without an acquisition"
        t0, _ = self._pending
        self._pending = None
        volts = self.sensor_volts(t0, self.points, self.rate_hz)
        codes = np.zeros((CHANNELS, self.points), dtype=np.int64)
        for ch in self.acquired:
            v = volts[ch] if ch < 2 else self.rng.normal(0.0, self.noise_v, self.points)
            step = 8 * self.v_per_div[ch] / 256
            codes[ch] = np.clip(np.round((v - self.offset_v[ch]) / step), -128, 127)
        self._data = codes
        self._t0 = t0
        self.acquisitions += 1

    # -- waveform transfer ---------------------------------------------------------------------

    def _wsour(self, s, a, q):
        if q:
            return f"CHAN{self.wave_source}"
        ch = self._source_arg(a)
        if ch is None:
            return None
        if not self.display[ch]:
            self.push_error(-221, "Settings conflict")  # a channel that is off cannot be the source
            return None
        self.wave_source = ch + 1

    def _wform(self, s, a, q):
        if q:
            return self.wave_format
        v = self._choice(a, ("WORD", "BYTE", "ASCii"))
        if v:
            self.wave_format = v

    def _byteorder(self, s, a, q):
        if q:
            return self.byte_order
        v = self._choice(a, ("MSBFirst", "LSBFirst"))
        if v:
            self.byte_order = v

    def _unsigned(self, s, a, q):
        if q:
            return "1" if self.unsigned else "0"
        v = self.boolean(a)
        if v is not None:
            self.unsigned = v

    def _points_mode(self, s, a, q):
        if q:
            return self.points_mode
        v = self._choice(a, ("NORMal", "MAXimum", "RAW"))
        if v:
            self.points_mode = v

    def _points(self, s, a, q):
        if q:
            return f"{self.points if self._data is not None else self.transfer_points()}"
        mode = next((m for m in ("NORMal", "MAXimum", "RAW") if mnemonic_matches(a.strip(), m)), None)
        if mode is not None:  # a points mode: that mode, all its points
            self.points_mode = "".join(c for c in mode if c.isupper())
            self.points_requested = 8_000_000
            return None
        v = self.number(a, 100, 8_000_000)
        if v is not None:
            if v != int(v):
                self.push_error(-224, "Illegal parameter value")
                return None
            self.points_requested = int(v)

    def _ready(self) -> bool:
        if self._pending is not None:
            self.opc()
        if self._data is None or self.wave_source - 1 not in self.acquired:
            self.push_error(-222, "Data out of range")  # no acquired data on the source
            return False
        return True

    def _y(self) -> tuple[float, float, float]:
        """(yincrement, yorigin, yreference) of the source in the current format."""
        ch = self.wave_source - 1
        word = self.wave_format == "WORD"
        yinc = 8 * self.v_per_div[ch] / (65536 if word else 256)
        yref = ((32768 if word else 128) if self.unsigned else 0) + self.y_reference_shift
        return yinc, self.offset_v[ch] + self.y_reference_shift * yinc, float(yref)

    def _wpre(self, s, a, q):
        if not q:
            self.push_error(-113, "Undefined header")
            return None
        if not self._ready():
            return None
        fmt = {"BYTE": 0, "WORD": 1, "ASC": 4}[self.wave_format]
        typ = {"NORM": 0, "PEAK": 1, "AVER": 2, "HRES": 3}[self.acq_type]
        yinc, yorg, yref = self._y()
        xinc = 1.0 / self.rate_hz
        xorg = -5 * self.timebase_s_per_div  # the first point's time from the trigger (centre)
        return f"{fmt:+d},{typ:+d},{self.points:+d},+1,{xinc:+.6E},{xorg:+.6E},+0,{yinc:+.6E},{yorg:+.6E},{yref:+.0f}"

    def _wdata(self, s, a, q):
        if not q:
            self.push_error(-113, "Undefined header")
            return None
        if not self._ready():
            return None
        assert self._data is not None  # _ready says so
        code8 = self._data[self.wave_source - 1]
        if self.wave_format == "ASC":
            yorg = self.offset_v[self.wave_source - 1]  # ASCii data are volts
            step = 8 * self.v_per_div[self.wave_source - 1] / 256
            payload = ",".join(f"{c * step + yorg:+.6E}" for c in code8).encode()
        else:
            word = self.wave_format == "WORD"
            codes = code8 * 256 if word else code8
            if self.unsigned:
                codes = codes + (32768 if word else 128)
            kind = ("u" if self.unsigned else "i") + ("2" if word else "1")
            order = ">" if self.byte_order == "MSBF" else "<"
            payload = codes.astype(order + kind).tobytes()
        return b"#8" + f"{len(payload):08d}".encode() + payload

    # -- the preamble's fields one by one ------------------------------------------------------

    def _pre_field(self, index: int):
        def handler(s, a, q):
            if not q:
                self.push_error(-113, "Undefined header")
                return None
            pre = self._wpre(s, a, q)
            return None if pre is None else pre.split(",")[index]

        return handler

    def _wtype(self, s, a, q):
        if not q:
            self.push_error(-113, "Undefined header")
            return None
        return {"NORM": "NORM", "PEAK": "PEAK", "AVER": "AVER", "HRES": "HRES"}[self.acq_type]

    # -- setup queries, run control ------------------------------------------------------------

    def _trange(self, s, a, q):
        if q:
            return f"{10 * self.timebase_s_per_div:+.6E}"
        v = self.number(a, 20e-9, 500.0)
        if v is not None:
            self.timebase_s_per_div = v / 10

    def _timebase_setup(self, s, a, q):
        if not q:
            self.push_error(-113, "Undefined header")
            return None
        return f":TIM:MODE MAIN;REF CENT;MAIN:RANG {10 * self.timebase_s_per_div:+.6E};POS +0.0E+00"

    def _channel_setup(self, s, a, q):
        ch = self._channel(s)
        if ch is None:
            return None
        if not q:
            self.push_error(-113, "Undefined header")
            return None
        return (
            f":CHAN{ch + 1}:RANG {8 * self.v_per_div[ch]:+.5E};OFFS {self.offset_v[ch]:+.5E};"
            f"COUP {self.coupling[ch]};IMP ONEM;DISP {int(self.display[ch])};BWL 0;INV 0"
        )

    def _acq_complete(self, s, a, q):
        if q:
            return f"{self.acq_complete_pct}"
        v = self.number(a, 0, 100)
        if v is not None:
            self.acq_complete_pct = int(v)

    def _run_state(self, state: str):
        def handler(s, a, q):
            if q:
                self.push_error(-113, "Undefined header")
                return None
            self.running = state == "RUN"

        return handler

    def _single(self, s, a, q):
        """One acquisition of the displayed channels, then stopped (as :DIGitize without a list)."""
        if q:
            self.push_error(-113, "Undefined header")
            return None
        self._digitize(s, "", False)

    def _autoscale(self, s, a, q):
        """Every channel with a signal on, its scale putting the peak near 3 divisions; the
        others off. (The real one also sets the time base and the trigger: not emulated.)"""
        if q:
            self.push_error(-113, "Undefined header")
            return None
        n = 1000
        volts = self.sensor_volts(self._now(), n, n / (10 * self.timebase_s_per_div))
        for ch in range(CHANNELS):
            peak = float(np.max(np.abs(volts[ch]))) if ch < 2 else 0.0
            self.display[ch] = peak > 10 * self.noise_v
            if self.display[ch]:
                self.v_per_div[ch] = min(5.0, max(1e-3, _one_two_five(peak / 3)))
                self.offset_v[ch] = 0.0
        self.running = True

    # -- measurements ------------------------------------------------------------------------------

    def _meas_source(self, s, a, q):
        if q:
            return f"CHAN{self.measure_source}"
        ch = self._source_arg(a)
        if ch is not None:
            self.measure_source = ch + 1

    def _measure(self, what: str):
        def handler(s, a, q):
            if not q:
                self.push_error(-113, "Undefined header")
                return None
            args = [p.strip() for p in a.split(",") if p.strip()]
            source = args[-1] if args and args[-1].upper().startswith("CHAN") else None
            ch = self._source_arg(source) if source else self.measure_source - 1
            if ch is None:
                return None
            if self._pending is not None:
                self.opc()
            if self._data is None or ch not in self.acquired:
                return NO_MEASUREMENT
            step = 8 * self.v_per_div[ch] / 256
            v = self._data[ch] * step + self.offset_v[ch]
            if what == "VPP":
                return f"{float(v.max() - v.min()):+.5E}"
            if what == "VRMS":
                ac = any(x.upper() == "AC" for x in args)
                return f"{float(np.sqrt(np.mean((v - v.mean()) ** 2 if ac else v**2))):+.5E}"
            if what == "VAMP":  # top − base: the levels the trace spends most time near
                lo, hi = np.percentile(v, [5, 95])
                return f"{float(hi - lo):+.5E}"
            crossings = np.flatnonzero((v[:-1] < v.mean()) & (v[1:] >= v.mean()))
            if len(crossings) < 2:
                return NO_MEASUREMENT
            period_s = (crossings[-1] - crossings[0]) / (len(crossings) - 1) / self.rate_hz
            return f"{1.0 / period_s:+.5E}"

        return handler


def _one_two_five(x: float) -> float:
    """The least value of the 1-2-5 series not below ``x``."""
    exp = math.floor(math.log10(x)) if x > 0 else -3
    for m in (1, 2, 5, 10):
        if m * 10**exp >= x:
            return m * 10**exp
    return 10 ** (exp + 1)
