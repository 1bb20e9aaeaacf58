"""Sartorius SBI balance driver: ``ESC P`` print, ``ESC T`` tare, ``ESC x1_``/``x2_``/``x3_``
identification, and streaming by the balance's autoprint, every line mapped to a reading or
a typed error.

Commands are ESC (0x1b) and a letter; the CR LF after them is optional (sent here). A reply is
16 bytes (sign, space, 8 characters of value with its decimal point, space, 3 characters of
unit, CR LF: ``+   123.56 g  ``) or 22 bytes (the same after a 6-character identifier such
as ``N     `` net or ``Stat  ``). A blank unit marks an unstable reading; ``High``/``H`` and
``Low``/``L`` overload and underload; ``Err ###`` an error; ``C`` a calibration under way.

The line is checked by its length and characters, then parsed by fields (white space), never
by column alone. The balance stamps nothing: each line is stamped with the rig clock on
arrival, as MT-SICS ``SIR`` lines are.

Print mode: the balance's menu chooses manual print (each ``ESC P`` answered with one line)
or automatic print (``ESC P`` starts and stops the stream, as the print key does).
``identify`` finds out which: after ``ESC P``, a second line within a few line periods is a
stream (stopped again at once), silence is manual print; it also notes the line length (16,
or 22 with ID codes). The rig file's ``autoprint`` is what is used until then. With autoprint,
``lines`` is the stream; with manual print, one ``ESC P`` at ``rate_hz`` per line.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field

from labflux.drivers.balance_stream import StampedBalance, WeightReply, line_rate_limit_hz
from labflux.drivers.errors import (
    DriverError,
    LinkGarbage,
    LinkTimeout,
    ProtocolError,
    SbiBalanceError,
    SbiBusy,
    SbiOverload,
    SbiUnderload,
    WrongInstrument,
    require_text,
)
from labflux.drivers.link import LineTransport
from labflux.drivers.mtsics import UNITS_KG, BalanceIdentity
from labflux.drivers.registry import DriverInfo

ESC = "\x1b"
PRINT, TARE = ESC + "P", ESC + "T"
IDENTIFY = {"model": ESC + "x1_", "serial_number": ESC + "x2_", "software": ESC + "x3_"}

#: Lengths of a reply without its CR LF: 14 (16-byte reply), 20 (22-byte, with identifier).
BODY_LEN, ID_LEN = 14, 6
_VALUE = re.compile(r"^(\d+\.?\d*|\.\d+)$")
_ERROR = re.compile(r"^Err\s*(\d{1,4})$")


class SbiParseError(ProtocolError, LinkGarbage):
    """A line that is not an SBI reply of the expected shape."""


def parse_reading(line: str, blank_unit: str = "g") -> WeightReply:
    """A 16- or 22-byte SBI reply (without its CR LF) → ``WeightReply`` or the driver's error.
    An unstable reading has no unit: it is taken to be ``blank_unit`` (the last one shown).

    ``High``/``H`` → ``SbiOverload``, ``Low``/``L`` → ``SbiUnderload``, ``Err ###`` →
    ``SbiBalanceError``, ``C`` → ``SbiBusy``; anything else that is not a reading →
    ``SbiParseError``.
    """
    require_text(line, SbiParseError)
    if len(line) not in (BODY_LEN, ID_LEN + BODY_LEN):
        raise SbiParseError(
            f"an SBI reply is {BODY_LEN} or {ID_LEN + BODY_LEN} characters before CR LF, not {len(line)}: {line!r}"
        )
    if not all(0x20 <= ord(c) < 0x7F for c in line):
        raise SbiParseError(f"non-printing characters in {line!r}")
    ident = line[:-BODY_LEN].strip()
    if ident and not ident.isalpha():
        raise SbiParseError(f"identifier {line[:-BODY_LEN]!r} is not a word in {line!r}")
    body = line[-BODY_LEN:]
    sign, rest = body[0], body[1:]
    if sign not in "+- ":
        raise SbiParseError(f"sign {sign!r} is not '+', '-' or ' ' in {line!r}")
    tokens = rest.split()
    if not tokens:
        raise SbiParseError(f"no value in {line!r}")
    word = " ".join(tokens)
    if word in ("High", "H") or tokens[0] in ("High", "H"):
        raise SbiOverload("balance overload (High): above capacity")
    if word in ("Low", "L") or tokens[0] in ("Low", "L"):
        raise SbiUnderload("balance underload (Low): below the zero range; is the collector on the pan?")
    err = _ERROR.match(word)
    if err:
        raise SbiBalanceError(f"balance reports Err {err.group(1)}")
    if word == "C":
        raise SbiBusy("balance busy (C: calibration or adjustment under way)")
    if len(tokens) > 2 or not _VALUE.match(tokens[0]):
        raise SbiParseError(f"expected '<value> [unit]' in {line!r}")
    unit = tokens[1] if len(tokens) == 2 else ""
    if unit and unit not in UNITS_KG:
        raise SbiParseError(f"unknown unit {unit!r} in {line!r}")
    value = float(tokens[0])
    if not math.isfinite(value):  # pragma: no cover - the pattern allows digits only
        raise SbiParseError(f"not a finite number in {line!r}")
    if sign == "-":
        value = -value
    # a blank unit field marks an unstable reading; its unit is the one the balance shows
    factor = UNITS_KG[unit or blank_unit]
    return WeightReply(value * factor, bool(unit), unit, line)


def format_reading(value: float, unit: str, stable: bool, decimals: int, ident: str | None = None) -> str:
    """The reply a balance prints for ``value`` in ``unit`` (without CR LF); the inverse of
    ``parse_reading``, for the emulator and the tests."""
    sign = "-" if value < 0 else "+"
    text = f"{sign} {abs(value):>8.{decimals}f} {(unit if stable else ''):<3}"
    return text if ident is None else f"{ident:<6}{text}"


@dataclass(frozen=True)
class SbiIdentity(BalanceIdentity):
    software: str = ""
    #: what ``identify`` found the print menu set to: "manual" or "auto" ("" not known)
    print_mode: str = ""
    #: the length of the balance's lines with CR LF: 16, or 22 (ID codes); None not known
    line_chars: int | None = None
    #: (print mode, line length) the rig file says, when told: a difference is said
    configured: tuple | None = field(default=None, compare=False, repr=False)
    #: (the rate asked, the most lines a second the serial line carries), when it is too few
    too_fast: tuple | None = field(default=None, compare=False, repr=False)

    def describe(self) -> str:
        found = f"serial {self.serial_number}, software {self.software}"
        if not self.print_mode:
            found += "; print mode not found (no line to ESC P in time: printing only a stable weight?)"
        if self.print_mode:
            found += f"; prints {'automatically (autoprint)' if self.print_mode == 'auto' else 'manually (one line an ESC P)'}"
        if self.line_chars:
            found += f", {self.line_chars}-character lines{' (ID codes)' if self.line_chars == 22 else ''}"
        if self.configured is not None:
            mode, chars = self.configured
            differ = (
                [f"autoprint = {str(mode == 'auto').lower()}"] if self.print_mode and mode != self.print_mode else []
            )
            differ += [f"line_chars = {chars}"] if chars and self.line_chars and chars != self.line_chars else []
            if differ:
                found += f"; the rig file says {', '.join(differ)}: it works with what the balance sends"
        if self.too_fast is not None:
            rate, limit = self.too_fast
            found += (
                f"; at these line settings it can send at most {limit:.1f} lines a second, fewer than "
                f"rate_hz = {rate:g}: raise the baud rate (balance and rig file)"
            )
        return f"{self.model} ({found})"


class SbiBalance(StampedBalance):
    """The ``Balance`` role over Sartorius SBI (see the module's docstring)."""

    def __init__(
        self,
        transport: LineTransport,
        clock=None,
        rate_hz: float = 10.0,
        capacity_kg: float | None = None,
        readability_kg: float = 1e-5,
        autoprint: bool = True,
        stream_gap_s: float | None = None,
        stable_timeout_s: float = 5.0,
        line_chars: int | None = None,
    ):
        super().__init__(transport, clock, rate_hz, capacity_kg, readability_kg, stream_gap_s)
        self.autoprint = autoprint
        self.stable_timeout_s = stable_timeout_s
        #: what the rig file says the balance's menu is set to (told apart from what is found)
        self.configured = ("auto" if autoprint else "manual", line_chars)
        self.identity: SbiIdentity | None = None
        self._unit = "g"  # the unit of the last stable reading: an unstable one shows none

    def _parse(self, line: str) -> WeightReply:
        reply = parse_reading(line, self._unit)
        if reply.unit:
            self._unit = reply.unit
        return reply

    def _text(self, command: str) -> str:
        line = self.transport.query(command).strip()
        if not line or not all(0x20 <= ord(c) < 0x7F for c in line):
            raise SbiParseError(f"unreadable reply to {command!r}: {line!r}")
        return line

    def identify(self) -> SbiIdentity:
        """``ESC x1_``/``x2_``/``x3_``: model, serial number, software; then ``ESC P`` once to
        find the print mode and the line length (``detect_print_mode``). ``WrongInstrument``
        when what answers is not an SBI balance (an MT-SICS balance answers ``ES``)."""
        self.transport.discard_input()  # a stream left running by an earlier session
        try:
            found = {key: self._text(cmd) for key, cmd in IDENTIFY.items()}
        except ProtocolError as exc:
            raise WrongInstrument(f"{self.transport.name}: not an SBI balance ({exc})") from exc
        if found["model"].split()[:1] in (["ES"], ["ET"], ["EL"]):
            raise WrongInstrument(
                f"{self.transport.name}: not an SBI balance: it answers {found['model']!r} "
                "to ESC x1_ (an MT-SICS balance?)"
            )
        mode, chars = self.detect_print_mode()
        limit = line_rate_limit_hz(self.transport, chars or self.configured[1] or 16)
        too_fast = (self.rate_hz, limit) if limit is not None and limit < self.rate_hz else None
        self.identity = SbiIdentity(
            found["model"], None, found["serial_number"], found["software"], mode, chars, self.configured, too_fast
        )
        return self.identity

    def detect_print_mode(self) -> tuple[str, int | None]:
        """``ESC P`` once: a second line within three line periods (``quiet_s``) is the
        automatic print, stopped again; silence is manual print. Returns ("auto" or "manual",
        the line's length with CR LF) and uses what it found from then on; ("", None) when no
        line came in time (a balance set to print only a stable weight, not settled yet): the
        rig file's ``autoprint`` is kept."""
        with self.transport.exchange():
            self.transport.write_line(PRINT)
            try:
                line = self.transport.read_line(max(self.transport.timeout_s, 2.0 / self.rate_hz))
            except LinkTimeout:  # manual print "at stability" on a pan not yet settled: not found out
                return "", None
            try:
                self.transport.read_line(self.quiet_s())
                streaming = True
            except LinkTimeout:
                streaming = False
            if streaming:
                self._stop_autoprint(quiet=False)
        self.autoprint = streaming
        return ("auto" if streaming else "manual"), len(line) + 2

    # -- weighing ------------------------------------------------------------------------------

    def weigh_now(self) -> tuple[float, WeightReply]:
        """One reading, stamped on arrival (``ESC P``; with autoprint: the stream's first line,
        and the stream stopped again)."""
        with self.transport.exchange():
            if not self.autoprint:
                line = self.transport.query(PRINT)
                return self._now(), self._parse(line)
            self.transport.write_line(PRINT)
            try:
                line = self.transport.read_line(max(self.transport.timeout_s, 2.0 / self.rate_hz))
                t = self._now()
            finally:
                self._stop_autoprint(quiet=True)
        return t, self._parse(line)

    def read_at_rest(self) -> tuple[float, WeightReply]:
        """The first stable reading within ``stable_timeout_s`` (a balance that has just started
        printing sends unstable lines first), or the last unstable one when none came in time."""
        t_end = self._now() + self.stable_timeout_s
        if self.autoprint:
            last = None
            for t, reply in self.lines(self.stable_timeout_s):
                last = (t, reply)
                if reply.stable:
                    break
            assert last is not None  # a stream yields a line or raises
            return last
        while True:
            t, reply = self.weigh_now()
            if reply.stable or t >= t_end:
                return t, reply
            self.clock.sleep(1.0 / self.rate_hz)

    def tare(self) -> None:
        """``ESC T``: tare (SBI does not acknowledge it)."""
        self.transport.write_line(TARE)

    # -- streaming -----------------------------------------------------------------------------

    def lines(self, duration_s: float) -> Iterator[tuple[float, WeightReply]]:
        """(arrival time, reply) per line for ``duration_s`` of rig time: the autoprint stream
        (``StampedBalance.lines``), or with manual print one ``ESC P`` at ``rate_hz``."""
        if self.autoprint:
            yield from super().lines(duration_s)
        else:
            yield from self._polled(duration_s)

    @property
    def cadenced(self) -> bool:  # type: ignore[override]
        """Autoprint streams at the balance's rate; manual print is polled (each line asked)."""
        return self.autoprint

    def start_stream(self) -> None:
        self.transport.write_line(PRINT)  # as the print key: autoprint starts

    def parse_line(self, line: str) -> WeightReply:
        return self._parse(line)

    def stop_stream(self, quiet: bool) -> None:
        self._stop_autoprint(quiet)

    def _polled(self, duration_s: float) -> Iterator[tuple[float, WeightReply]]:
        t_end = self._now() + duration_s
        period_s = 1.0 / self.rate_hz
        while True:
            t, reply = self.weigh_now()
            yield t, reply
            if t >= t_end:
                return
            self.clock.sleep(period_s - (self._now() - t))

    def _stop_autoprint(self, quiet: bool) -> None:
        """``ESC P`` again stops the autoprint; the lines still in flight are drained: the
        stream is over when the balance stays quiet for three line periods."""
        try:
            self.transport.write_line(PRINT)
            quiet_s = self.quiet_s()
            for _ in range(int(10 * self.rate_hz) + 10):
                try:
                    self.transport.read_line(quiet_s)
                except LinkTimeout:
                    return
                except LinkGarbage:
                    continue
            raise ProtocolError(
                f"{self.transport.name}: autoprint did not stop on ESC P "
                "(is the balance's print menu set to autoprint?)"
            )
        except DriverError:
            if not quiet:
                raise


def _open(transport, section, clock) -> SbiBalance:
    return SbiBalance(
        transport,
        clock=clock,
        rate_hz=section.rate_hz,
        capacity_kg=section.capacity_g * 1e-3,
        readability_kg=section.readability_g * 1e-3,
        autoprint=section.autoprint,
        stable_timeout_s=section.stable_timeout_s,
        line_chars=section.line_chars,
    )


def probe(transport) -> str:
    """``ESC x1_``-``x3_`` and one ``ESC P`` on a bare port: model, serial number, software,
    print mode and line length, or a ``DriverError``."""
    return f"SBI balance: {SbiBalance(transport).identify().describe()}"


DRIVER = DriverInfo(
    "balance",
    "sbi",
    _open,
    "Sartorius SBI (ESC P print/autoprint, ESC T tare, ESC x1_-x3_)",
    instrument="an SBI balance",
    probe=probe,
    probe_sends="SBI ESC x1_",
    errors=(
        (SbiOverload, "balance overloaded (H): take load off the pan"),
        (SbiUnderload, "balance underloaded (L, below its zero range): is the collector on the pan?"),
        (SbiBusy, "balance busy: calibration or adjustment under way (C); try again when it is done"),
    ),
)
