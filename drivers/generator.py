"""SCPI signal generator driving the shaker amplifier (Keysight 33220A/33500B subset).

Sine only, amplitude in Vpp, zero offset, high-Z load; the amplitude range is fixed before
closed-loop control (``VOLT:RANG:AUTO OFF``) so no relay switches under the loop; ``*RST``
is refused while the output is on (it can briefly put out 5 Vpp at 1 kHz); the output is
ramped down before it is switched off.
"""

from __future__ import annotations

import threading
import time

from labflux.drivers.errors import DriverError, LinkError, UnsafeCommand
from labflux.drivers.link import LineTransport
from labflux.drivers.registry import DriverInfo
from labflux.drivers.scpi import ScpiInstrument, ScpiParseError

#: how many of the link's timeouts the answer to ``OUTP?`` after an off is waited for (4 s at a
#: rig file's default ``timeout_s = 1.0``): a generator answers in milliseconds, but a busy PC
#: can run the reading thread late; the off is said only on that answer, so it is waited for
#: before the state is given up as unknown (a generator that never answers still ends unknown)
OFF_CONFIRM_TIMEOUTS = 4


class ScpiGenerator(ScpiInstrument):
    expected_models = ("33",)
    kind = "signal generator"

    def __init__(
        self, transport: LineTransport, channel: int | None = None, min_vpp: float = 0.01, max_vpp: float = 10.0
    ):
        super().__init__(transport)
        self.channel = channel
        self.min_vpp = min_vpp
        self.max_vpp = max_vpp
        self.vpp = 0.0
        self.frequency_hz = 0.0
        #: the output as last confirmed: True, False, or None (unknown: a command or its check failed)
        self._output: bool | None = False
        #: ``OUTP?`` answered off and no ON was sent since (the start's False is not a confirmation)
        self._off_confirmed = False
        #: the two above change together (an emergency off's thread reads them beside the run's)
        self._state_lock = threading.Lock()

    def _src(self, cmd: str) -> str:
        return f"SOUR{self.channel}:{cmd}" if self.channel else cmd

    def _outp(self, rest: str = "") -> str:
        return f"OUTP{self.channel or ''}{rest}"

    @property
    def output_on(self) -> bool:
        """True unless the output is known to be off (an unknown state counts as on)."""
        return self._output is not False

    @property
    def output_state(self) -> str:
        """ "on", "off" or "unknown" (not confirmed since a command to it failed)."""
        return {True: "on", False: "off", None: "unknown"}[self._output]

    def read_output(self, patience: int = 1) -> bool:
        """``OUTP?``: True when the output is on. ``patience``: its one answer is waited for up to
        this many link timeouts (``OUTP?`` is sent once, so a late answer is never taken for
        another query's)."""
        reply = self.query(self._outp("?"), timeout_s=max(1, patience) * self.transport.timeout_s).strip()
        if reply not in ("0", "1", "ON", "OFF"):
            raise ScpiParseError(f"OUTP? reply {reply!r}")
        on = reply in ("1", "ON")
        self._set_state(on, confirmed=True)
        return on

    def _set_state(self, output: bool | None, confirmed: bool = False) -> None:
        """The output's state: ``confirmed`` when ``OUTP?`` answered it (only an answered off
        counts as a confirmed off)."""
        with self._state_lock:
            self._output, self._off_confirmed = output, confirmed and output is False

    def read_vpp(self) -> float:
        """The amplitude the generator is set to now [Vpp] (``VOLT?``)."""
        self.vpp = self.query_number(self._src("VOLT?"))
        return self.vpp

    def ramp_off_if_on(self) -> float | None:
        """If the output is on, ramp it down from the amplitude it is at and switch it off.

        Returns that amplitude [Vpp], or None when the output was already off.
        """
        if not self.read_output():
            return None
        vpp = self.read_vpp()
        self.ramp_off()
        return vpp

    def prepare(self, frequency_hz: float, range_vpp: float) -> None:
        """Output off (ramped down if it was on), sine, high-Z, Vpp, no offset, the range
        fixed for amplitudes up to ``range_vpp``, amplitude at its minimum."""
        self.ramp_off_if_on()
        self.write("*CLS")
        self.write(self._outp(":LOAD INF"))
        self.write(self._src("FUNC SIN"))
        self.write(self._src("VOLT:UNIT VPP"))
        self.write(self._src("VOLT:OFFS 0"))
        self.set_frequency(frequency_hz)
        self.set_vpp(max(self.min_vpp, min(range_vpp, self.max_vpp)))
        self.write(self._src("VOLT:RANG:AUTO OFF"))
        self.set_vpp(self.min_vpp)

    def set_frequency(self, frequency_hz: float) -> None:
        self.write(self._src(f"FREQ {frequency_hz:.6f}"))
        self.frequency_hz = frequency_hz

    def set_vpp(self, vpp: float) -> None:
        if not self.min_vpp <= vpp <= self.max_vpp:
            raise UnsafeCommand(f"amplitude {vpp:g} Vpp outside {self.min_vpp:g}-{self.max_vpp:g} Vpp")
        self._write_vpp(vpp)

    def _write_vpp(self, vpp: float) -> None:
        self.write(self._src(f"VOLT {vpp:.6g}"))
        self.vpp = vpp

    def output(self, on: bool) -> None:
        """Switch the output; off is confirmed by ``OUTP?`` (until then the state is unknown),
        its answer waited for up to ``OFF_CONFIRM_TIMEOUTS`` link timeouts."""
        self._set_state(None)
        self.write(self._outp(" ON" if on else " OFF"))
        if on:
            self._set_state(True)
            return
        if self.read_output(patience=OFF_CONFIRM_TIMEOUTS):  # OUTP? answered on: the state is known, and wrong
            raise DriverError(f"{self.kind}: output still on after {self._outp(' OFF')} (OUTP? says on)")

    def output_off_now(self) -> None:
        """Output off at once (hard fault path): no ramp, then ``OUTP?`` to confirm. Until it
        answers off the state stays unknown; a failure here is not raised (the command may be out)."""
        self._set_state(None)
        try:
            self.transport.write_line(self._outp(" OFF"))
            self.read_output(patience=OFF_CONFIRM_TIMEOUTS)
        except DriverError:
            self._set_state(None)

    def emergency_off(self, confirm_wait_s: float = 2.0) -> str:
        """Output off from outside whatever holds the link (a stalled exchange): ``OUTP OFF``
        sent at once, then confirmed by ``OUTP?`` if the link comes free within
        ``confirm_wait_s``. Returns "off" only when the generator answered so, else "unknown".

        It runs beside the thread that holds the link (a run's shutdown): an off that thread has
        confirmed stays confirmed (an ``OUTP OFF`` cannot switch an output on), so an emergency
        off whose own ``OUTP?`` is not answered in time never turns it into "unknown"."""
        with self._state_lock:
            if not self._off_confirmed:
                self._output = None  # unknown until the generator answers
        try:
            self.transport.write_line_now(self._outp(" OFF"))
        except LinkError:
            return "unknown"
        try:
            reply = self.transport.try_query(self._outp("?"), wait_s=confirm_wait_s, timeout_s=confirm_wait_s)
        except DriverError:
            return "unknown"
        if reply is not None and reply.strip() in ("0", "OFF"):
            self._set_state(False, confirmed=True)
            return "off"
        if reply is not None:  # an answer, and not off: nothing confirms the off any more
            self._set_state(None)
        return "unknown"

    def ramp_off(self, steps: int = 10, step_s: float = 0.02) -> None:
        """Ramp the amplitude down to the minimum, then switch the output off.

        Every step is below the amplitude the generator is at, so none is refused for being
        above ``max_vpp``: an output found set higher than the rig file allows (by hand, from
        the front panel) comes down in steps too. A step that fails (an error in the queue, a
        link that stops answering) ends the ramp: the output goes off at once
        (``output_off_now``, confirmed by ``OUTP?`` if it answers) and the error is raised."""
        v = self.vpp
        try:
            for i in range(steps, 0, -1):
                target = max(self.min_vpp, v * (i - 1) / steps)
                if target < self.vpp:
                    self._write_vpp(target)
                time.sleep(step_s)
        except DriverError:
            self.output_off_now()
            raise
        self.output(False)

    def reset(self) -> None:
        """``*RST`` — only with the output confirmed off."""
        if self.read_output():
            raise UnsafeCommand("refusing *RST with the output on (it can put out 5 Vpp at 1 kHz)")
        self.write("*RST")
        self.write("*CLS")


__all__ = ["DriverError", "ScpiGenerator"]


def _open(transport, section, clock) -> ScpiGenerator:
    return ScpiGenerator(transport, channel=section.channel or None, min_vpp=section.min_vpp, max_vpp=section.max_vpp)


DRIVER = DriverInfo(
    "generator",
    "keysight-33500",
    _open,
    "Keysight 33500B/33220A function generator (SCPI: FUNC SIN, FREQ, VOLT Vpp, OUTP)",
)
