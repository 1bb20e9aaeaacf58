"""A Keysight 33500B/33220A-like signal generator: the subset the shaker drive uses.

``on_change(state)`` is called after every change (the SimWorld's amplifier input when
coupled). ``hazards`` records unsafe commands received (``*RST`` with the output on).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

from labflux.drivers.emulators.scpi import ScpiDevice


@dataclass(frozen=True)
class GeneratorState:
    function: str = "SIN"
    frequency_hz: float = 1000.0
    vpp: float = 0.1
    offset_v: float = 0.0
    output: bool = False
    load: str = "50"
    range_auto: bool = True

    @property
    def drive_vpp(self) -> float:
        """What reaches the amplifier: 0 with the output off."""
        return self.vpp if self.output and self.function == "SIN" else 0.0


class GeneratorEmulator(ScpiDevice):
    def __init__(self, model: str = "33522B", on_change: Callable[[GeneratorState], None] | None = None, seed: int = 0):
        super().__init__(seed)
        self.idn = f"Agilent Technologies,{model},MY{seed:08d},5.02-emulated"
        self.state = GeneratorState()
        self.on_change = on_change
        self.hazards: list[str] = []
        self.table += [
            (("[SOURce]", "FUNCtion"), self._func),
            (("[SOURce]", "FREQuency"), self._freq),
            (("[SOURce]", "VOLTage", "UNIT"), self._unit),
            (("[SOURce]", "VOLTage", "OFFSet"), self._offs),
            (("[SOURce]", "VOLTage", "RANGe", "AUTO"), self._range_auto),
            (("[SOURce]", "VOLTage"), self._volt),
            (("OUTPut", "LOAD"), self._load),
            (("OUTPut",), self._outp),
            (("APPLy", "SINusoid"), self._apply),
        ]

    def _set(self, **kw) -> None:
        self.state = replace(self.state, **kw)
        if self.on_change is not None:
            self.on_change(self.state)

    def rst(self) -> None:
        if self.state.output:
            self.hazards.append("*RST with output on")
        self.errors.clear()
        self._set(**GeneratorState().__dict__)

    def _func(self, s, a, q):
        if q:
            return self.state.function
        f = a.strip().upper()
        if f in ("SIN", "SINUSOID"):
            self._set(function="SIN")
        elif f in ("SQU", "SQUARE", "RAMP", "PULS", "PULSE", "NOIS", "NOISE", "DC"):
            self._set(function=f[:4])
        else:
            self.push_error(-224, "Illegal parameter value")

    def _freq(self, s, a, q):
        if q:
            return f"{self.state.frequency_hz:+.15E}"
        v = self.number(a, 1e-6, 20e6)
        if v is not None:
            self._set(frequency_hz=v)

    def _vmax(self) -> float:
        return 20.0 if self.state.load == "INF" else 10.0

    def _volt(self, s, a, q):
        if q:
            return f"{self.state.vpp:+.15E}"
        v = self.number(a, self._vmax() / 10000, self._vmax())
        if v is not None:
            self._set(vpp=v)

    def _unit(self, s, a, q):
        if q:
            return "VPP"
        if a.strip().upper() != "VPP":
            self.push_error(-221, "Settings conflict; only VPP emulated")

    def _offs(self, s, a, q):
        if q:
            return f"{self.state.offset_v:+.15E}"
        v = self.number(a, -5.0, 5.0)
        if v is not None:
            self._set(offset_v=v)

    def _range_auto(self, s, a, q):
        if q:
            return "1" if self.state.range_auto else "0"
        b = self.boolean(a)
        if b is not None:
            self._set(range_auto=b)

    def _load(self, s, a, q):
        if q:
            return "+9.9E+37" if self.state.load == "INF" else "+5.0E+01"
        v = a.strip().upper()
        if v in ("INF", "INFINITY"):
            self._set(load="INF")
        elif self.number(v, 1, 10000) is not None:
            self._set(load="50")

    def _outp(self, s, a, q):
        if q:
            return "1" if self.state.output else "0"
        b = self.boolean(a)
        if b is not None:
            self._set(output=b)

    def _apply(self, s, a, q):
        parts = [p for p in a.split(",") if p.strip()]
        if parts:
            v = self.number(parts[0], 1e-6, 20e6)
            if v is not None:
                self._set(frequency_hz=v)
        if len(parts) > 1:
            v = self.number(parts[1], self._vmax() / 10000, self._vmax())
            if v is not None:
                self._set(vpp=v)
        self._set(function="SIN", output=True)  # as the real one does (unverified)
