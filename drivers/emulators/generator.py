"""A Keysight 33500B-series (or 33220A) signal generator: the commands the shaker drive uses,
and the common queries other clients send, answered as the 33500B user's guide shows them.

Channels: a 33522B has two independent channels: ``SOURce2:...``, ``OUTPut2 ...`` act on
channel 2 only; an unprefixed command means channel 1; a channel the model does not have is
``-114`` (header suffix out of range). Numbers come back as the instrument writes them:
sign, one digit, 15 decimals and a signed two-digit exponent (``+5.000000000000000E+01``),
infinity (a high-Z load) as ``+9.900000000000000E+37``; ``APPLy?`` a quoted string of the
function and three numbers with 13 decimals. An unknown header queues ``-113`` and sends
nothing.

``on_change(state)`` is called after every change of the coupled channel (``drive_channel``,
the SimWorld's amplifier input when coupled). ``hazards`` records unsafe commands received
(``*RST`` with an output on).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

from labflux.drivers.emulators.scpi import ScpiDevice

#: The channels each model has.
MODEL_CHANNELS = {"33522B": 2, "33512B": 2, "33622A": 2, "33521B": 1, "33511B": 1, "33220A": 1}
INF_OHM = 9.9e37


@dataclass(frozen=True)
class GeneratorState:
    function: str = "SIN"
    frequency_hz: float = 1000.0
    vpp: float = 0.1
    offset_v: float = 0.0
    output: bool = False
    load_ohm: float = 50.0
    range_auto: bool = True
    phase_deg: float = 0.0
    polarity: str = "NORM"
    sync: bool = True
    burst: bool = False
    burst_cycles: float = 1.0
    trigger_source: str = "IMM"
    trigger_slope: str = "POS"
    ramp_symmetry_pct: float = 100.0
    pulse_width_s: float = 1e-4

    @property
    def load(self) -> str:
        return "INF" if self.load_ohm >= INF_OHM else f"{self.load_ohm:g}"

    @property
    def drive_vpp(self) -> float:
        """What reaches the amplifier: 0 with the output off."""
        return self.vpp if self.output and self.function == "SIN" else 0.0


def nr3(value: float) -> str:
    """A number as the 33500B writes it in a query's answer (infinity: 9.9E37)."""
    return "+9.900000000000000E+37" if value >= INF_OHM else f"{value:+.15E}"


def _choice(arg: str, table: dict[str, str]) -> str | None:
    return table.get(arg.strip().upper())


class GeneratorEmulator(ScpiDevice):
    def _choice_or_error(self, arg: str, table: dict[str, str]) -> str | None:
        """``arg``'s name in ``table``, or None with -224 in the error queue."""
        choice = _choice(arg, table)
        if not choice:
            self.push_error(-224, "Illegal parameter value")
            return None
        return choice

    def __init__(
        self,
        model: str = "33522B",
        on_change: Callable[[GeneratorState], None] | None = None,
        seed: int = 0,
        drive_channel: int = 1,
    ):
        super().__init__(seed)
        self.model = model
        self.idn = f"Agilent Technologies,{model},MY{seed:08d},5.02-emulated"
        self.n_channels = MODEL_CHANNELS.get(model, 1)
        self.channels = [GeneratorState() for _ in range(self.n_channels)]
        self.drive_channel = drive_channel
        self.on_change = on_change
        self.hazards: list[str] = []
        self.table += [
            (("[SOURce]", "FUNCtion", "RAMP", "SYMMetry"), self._symmetry),
            (("[SOURce]", "FUNCtion", "PULSe", "WIDTh"), self._pulse_width),
            (("[SOURce]", "FUNCtion"), self._func),
            (("[SOURce]", "FREQuency", "MODE"), self._freq_mode),
            (("[SOURce]", "FREQuency"), self._freq),
            (("[SOURce]", "VOLTage", "UNIT"), self._unit),
            (("[SOURce]", "VOLTage", "OFFSet"), self._offs),
            (("[SOURce]", "VOLTage", "RANGe", "AUTO"), self._range_auto),
            (("[SOURce]", "VOLTage", "HIGH"), self._high),
            (("[SOURce]", "VOLTage", "LOW"), self._low),
            (("[SOURce]", "VOLTage"), self._volt),
            (("[SOURce]", "PHASe"), self._phase),
            (("[SOURce]", "BURSt", "STATe"), self._burst_state),
            (("[SOURce]", "BURSt", "MODE"), self._burst_mode),
            (("[SOURce]", "BURSt", "NCYCles"), self._burst_cycles),
            (("[SOURce]", "APPLy", "SINusoid"), self._apply),
            (("[SOURce]", "APPLy"), self._apply_query),
            (("OUTPut", "LOAD"), self._load),
            (("OUTPut", "POLarity"), self._polarity),
            (("OUTPut", "SYNC"), self._sync),
            (("OUTPut",), self._outp),
            (("TRIGger", "SOURce"), self._trig_source),
            (("TRIGger", "SLOPe"), self._trig_slope),
            (("SYSTem", "VERSion"), lambda s, a, q: "1999.0" if q else self._no_command()),
        ]

    # -- channels ------------------------------------------------------------------------------

    @property
    def state(self) -> GeneratorState:
        """The coupled channel's state (the shaker's)."""
        return self.channels[self.drive_channel - 1]

    def _ch(self, s) -> int | None:
        ch = s[0]
        if not 1 <= ch <= self.n_channels:
            self.push_error(-114, "Header suffix out of range")
            return None
        return ch - 1

    def _get(self, s) -> GeneratorState | None:
        ch = self._ch(s)
        return None if ch is None else self.channels[ch]

    def _set(self, ch: int, **kw) -> None:
        self.channels[ch] = replace(self.channels[ch], **kw)
        if self.on_change is not None and ch == self.drive_channel - 1:
            self.on_change(self.channels[ch])

    def _no_command(self):
        self.push_error(-113, "Undefined header")

    def rst(self) -> None:
        if any(c.output for c in self.channels):
            self.hazards.append("*RST with output on")
        self.errors.clear()
        for ch in range(self.n_channels):
            self._set(ch, **GeneratorState().__dict__)

    def _setter(self, s, a, q, field: str, query, parse):
        """The common shape: a query answers ``query(state)``; a setting parses ``a``."""
        ch = self._ch(s)
        if ch is None:
            return None
        if q:
            return query(self.channels[ch])
        v = parse(a, self.channels[ch])
        if v is not None:
            self._set(ch, **{field: v})

    # -- waveform ------------------------------------------------------------------------------

    def _func(self, s, a, q):
        names = {
            "SIN": "SIN",
            "SINUSOID": "SIN",
            "SQU": "SQU",
            "SQUARE": "SQU",
            "RAMP": "RAMP",
            "PULS": "PULS",
            "PULSE": "PULS",
            "NOIS": "NOIS",
            "NOISE": "NOIS",
            "DC": "DC",
            "TRI": "TRI",
            "TRIANGLE": "TRI",
            "PRBS": "PRBS",
            "ARB": "ARB",
        }

        def parse(a, st):
            f = _choice(a, names)
            if f is None:
                self.push_error(-224, "Illegal parameter value")
            return f

        return self._setter(s, a, q, "function", lambda st: st.function, parse)

    def _symmetry(self, s, a, q):
        return self._setter(
            s, a, q, "ramp_symmetry_pct", lambda st: nr3(st.ramp_symmetry_pct), lambda a, st: self.number(a, 0.0, 100.0)
        )

    def _pulse_width(self, s, a, q):
        return self._setter(
            s, a, q, "pulse_width_s", lambda st: nr3(st.pulse_width_s), lambda a, st: self.number(a, 16e-9, 1e6)
        )

    def _freq(self, s, a, q):
        return self._setter(
            s, a, q, "frequency_hz", lambda st: nr3(st.frequency_hz), lambda a, st: self.number(a, 1e-6, 20e6)
        )

    def _freq_mode(self, s, a, q):
        if q:
            return "CW" if self._get(s) is not None else None
        if a.strip().upper() not in ("CW", "FIX", "FIXED"):
            self.push_error(-221, "Settings conflict; only CW emulated")

    def _vmax(self, st: GeneratorState) -> float:
        return 20.0 if st.load_ohm >= INF_OHM else 10.0

    def _volt(self, s, a, q):
        return self._setter(
            s, a, q, "vpp", lambda st: nr3(st.vpp), lambda a, st: self.number(a, self._vmax(st) / 10000, self._vmax(st))
        )

    def _high(self, s, a, q):
        return self._setter(s, a, q, "vpp", lambda st: nr3(st.offset_v + st.vpp / 2), self._read_only)

    def _low(self, s, a, q):
        return self._setter(s, a, q, "vpp", lambda st: nr3(st.offset_v - st.vpp / 2), self._read_only)

    def _read_only(self, a, st):
        self.push_error(-221, "Settings conflict; set VOLT and VOLT:OFFS here")
        return None

    def _unit(self, s, a, q):
        if q:
            return "VPP"
        if a.strip().upper() != "VPP":
            self.push_error(-221, "Settings conflict; only VPP emulated")

    def _offs(self, s, a, q):
        return self._setter(s, a, q, "offset_v", lambda st: nr3(st.offset_v), lambda a, st: self.number(a, -5.0, 5.0))

    def _range_auto(self, s, a, q):
        return self._setter(
            s, a, q, "range_auto", lambda st: "1" if st.range_auto else "0", lambda a, st: self.boolean(a)
        )

    def _phase(self, s, a, q):
        return self._setter(
            s, a, q, "phase_deg", lambda st: nr3(st.phase_deg), lambda a, st: self.number(a, -360.0, 360.0)
        )

    # -- burst and trigger (states only: no burst is generated) --------------------------------

    def _burst_state(self, s, a, q):
        return self._setter(s, a, q, "burst", lambda st: "1" if st.burst else "0", lambda a, st: self.boolean(a))

    def _burst_mode(self, s, a, q):
        if q:
            return "TRIG" if self._get(s) is not None else None
        if a.strip().upper() not in ("TRIG", "TRIGGERED"):
            self.push_error(-221, "Settings conflict; only TRIGgered bursts emulated")

    def _burst_cycles(self, s, a, q):
        return self._setter(
            s, a, q, "burst_cycles", lambda st: nr3(st.burst_cycles), lambda a, st: self.number(a, 1, 1e8)
        )

    def _trig_source(self, s, a, q):
        names = {
            "IMM": "IMM",
            "IMMEDIATE": "IMM",
            "EXT": "EXT",
            "EXTERNAL": "EXT",
            "TIM": "TIM",
            "TIMER": "TIM",
            "BUS": "BUS",
        }
        return self._setter(
            s, a, q, "trigger_source", lambda st: st.trigger_source, lambda a, st: self._choice_or_error(a, names)
        )

    def _trig_slope(self, s, a, q):
        names = {"POS": "POS", "POSITIVE": "POS", "NEG": "NEG", "NEGATIVE": "NEG"}
        return self._setter(
            s, a, q, "trigger_slope", lambda st: st.trigger_slope, lambda a, st: self._choice_or_error(a, names)
        )

    # -- output ------------------------------------------------------------------------------

    def _load(self, s, a, q):
        def parse(a, st):
            v = a.strip().upper()
            if v in ("INF", "INFINITY"):
                return INF_OHM
            return self.number(v, 1, 10000)

        return self._setter(s, a, q, "load_ohm", lambda st: nr3(st.load_ohm), parse)

    def _polarity(self, s, a, q):
        names = {"NORM": "NORM", "NORMAL": "NORM", "INV": "INV", "INVERTED": "INV"}
        return self._setter(s, a, q, "polarity", lambda st: st.polarity, lambda a, st: self._choice_or_error(a, names))

    def _sync(self, s, a, q):
        return self._setter(s, a, q, "sync", lambda st: "1" if st.sync else "0", lambda a, st: self.boolean(a))

    def _outp(self, s, a, q):
        return self._setter(s, a, q, "output", lambda st: "1" if st.output else "0", lambda a, st: self.boolean(a))

    def _apply_query(self, s, a, q):
        st = self._get(s)
        if st is None:
            return None
        if not q:
            self.push_error(-113, "Undefined header")
            return None
        return f'"{st.function} {st.frequency_hz:+.13E},{st.vpp:+.13E},{st.offset_v:+.13E}"'

    def _apply(self, s, a, q):
        ch = self._ch(s)
        if ch is None:
            return None
        st = self.channels[ch]
        parts = [p for p in a.split(",") if p.strip()]
        if parts:
            v = self.number(parts[0], 1e-6, 20e6)
            if v is not None:
                self._set(ch, frequency_hz=v)
        if len(parts) > 1:
            v = self.number(parts[1], self._vmax(st) / 10000, self._vmax(st))
            if v is not None:
                self._set(ch, vpp=v)
        if len(parts) > 2:
            v = self.number(parts[2], -5.0, 5.0)
            if v is not None:
                self._set(ch, offset_v=v)
        self._set(ch, function="SIN", output=True)  # APPLy switches the output on, as the guide says
