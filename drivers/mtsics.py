"""Mettler Toledo MT-SICS balance driver (level 0/1 subset): I1/I2/I4, S, SI, SIR, T/TI,
Z/ZI and @, with every reply and error mapped to a typed error.

Replies are ``ID Status [params]``, split on white space (never by column): a sign may be
separated from its digits, units are converted to kg. The balance stamps nothing, so each
line is stamped on arrival with the rig's clock.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass

from labflux.drivers.balance_stream import StampedBalance, WeightReply
from labflux.drivers.errors import (
    BalanceBusy,
    BalanceWeightError,
    DriverError,
    LinkGarbage,
    LinkTimeout,
    MtSicsLogicError,
    MtSicsOverload,
    MtSicsSyntaxError,
    MtSicsTransmissionError,
    MtSicsUnderload,
    ProtocolError,
    WrongInstrument,
    require_text,
)
from labflux.drivers.link import LineTransport
from labflux.drivers.registry import DriverInfo

#: Units a balance may report, in kg.
UNITS_KG = {
    "g": 1e-3,
    "kg": 1.0,
    "mg": 1e-6,
    "ug": 1e-9,
    "ct": 2e-4,
    "lb": 0.45359237,
    "oz": 0.028349523125,
}


class MtSicsParseError(ProtocolError, LinkGarbage):
    """A line that is not an MT-SICS reply of the expected shape."""


def _split(line: str) -> list[str]:
    require_text(line, MtSicsParseError)
    tokens = line.split()
    if not tokens:
        raise MtSicsParseError("empty reply")
    return tokens


def _raise_general_error(tokens: list[str]) -> None:
    head = tokens[0]
    if len(tokens) == 1:
        if head == "ES":
            raise MtSicsSyntaxError("balance: syntax error (ES): command not recognised")
        if head == "ET":
            raise MtSicsTransmissionError("balance: transmission error (ET)")
        if head == "EL":
            raise MtSicsLogicError("balance: logic error (EL): cannot execute the command now")


def parse_weight(line: str, ids: tuple[str, ...] = ("S", "SI")) -> WeightReply:
    """Parse a weight reply (``S S 100.00 g``, ``S D - 1.5 g``) or raise the driver's error.

    ``S I`` → ``BalanceBusy``, ``S +`` → ``MtSicsOverload``, ``S -`` → ``MtSicsUnderload``,
    ``ES``/``ET``/``EL`` → their errors, ``S S Error 3t`` → ``BalanceWeightError``; anything
    else that is not a weight line → ``MtSicsParseError``.
    """
    tokens = _split(line)
    _raise_general_error(tokens)
    if tokens[0] not in ids:
        raise MtSicsParseError(f"expected a weight reply ({'/'.join(ids)}), got {line!r}")
    if len(tokens) < 2:
        raise MtSicsParseError(f"weight reply without status: {line!r}")
    status = tokens[1]
    if status == "I" and len(tokens) == 2:
        raise BalanceBusy("balance busy or not stable in time (S I)")
    if status == "+" and len(tokens) == 2:
        raise MtSicsOverload("the balance is overloaded (above its capacity; it answered S +): take load off the pan")
    if status == "-" and len(tokens) == 2:
        raise MtSicsUnderload(
            "the balance is underloaded (below its zero range; it answered S -): is the collector on the pan?"
        )
    if status not in ("S", "D"):
        raise MtSicsParseError(f"unknown weight status {status!r} in {line!r}")
    rest = tokens[2:]
    if rest and rest[0].lower() == "error":
        raise BalanceWeightError(f"balance weight error: {' '.join(rest[1:]) or '?'}")
    if rest and rest[0] in ("+", "-") and len(rest) >= 2:
        rest = [rest[0] + rest[1]] + rest[2:]
    if len(rest) != 2:
        raise MtSicsParseError(f"expected '<value> <unit>' in {line!r}")
    value_text, unit = rest
    if not all(c in "+-.0123456789" for c in value_text):
        raise MtSicsParseError(f"not a number: {value_text!r} in {line!r}")
    try:
        value = float(value_text)
    except ValueError:
        raise MtSicsParseError(f"not a number: {value_text!r} in {line!r}") from None
    if not math.isfinite(value):
        raise MtSicsParseError(f"not a finite number: {value_text!r}")
    factor = UNITS_KG.get(unit)
    if factor is None:
        raise MtSicsParseError(f"unknown unit {unit!r} in {line!r}")
    return WeightReply(value * factor, status == "S", unit, line)


def parse_quoted(line: str, ident: str) -> str:
    """``I2 A "WXS205SDU 220.0000 g"`` → the quoted text (``I2``/``I4``/``I1`` replies)."""
    tokens = _split(line)
    _raise_general_error(tokens)
    if tokens[0] != ident or len(tokens) < 2:
        raise MtSicsParseError(f"expected an {ident} reply, got {line!r}")
    if tokens[1] == "I":
        raise BalanceBusy(f"balance cannot answer {ident} now ({ident} I)")
    if tokens[1] not in ("A", "B"):
        raise MtSicsParseError(f"unknown {ident} status {tokens[1]!r}")
    first, last = line.find('"'), line.rfind('"')
    if first < 0 or last <= first:
        raise MtSicsParseError(f"{ident} reply without quoted text: {line!r}")
    return line[first + 1 : last]


def parse_quoted_all(line: str, ident: str) -> list[str]:
    """Every quoted field of an ``I1``-style reply: ``I1 A "01" "2.20" "2.20" "" ""``."""
    parse_quoted(line, ident)  # the shape and the status
    return re.findall(r'"([^"]*)"', line)


def parse_capacity_kg(i2_text: str) -> float | None:
    """Capacity from the I2 text (``WXS205SDU 220.0000 g``), or None when not stated."""
    tokens = i2_text.split()
    for value, unit in zip(tokens, tokens[1:]):
        if unit in UNITS_KG:
            try:
                v = float(value)
            except ValueError:
                continue
            if math.isfinite(v) and v > 0:
                return v * UNITS_KG[unit]
    return None


#: what each acknowledged command does, for messages
_ACTS = {"T": "tare", "TI": "tare", "Z": "zero", "ZI": "zero"}


def parse_ack(line: str, ident: str) -> WeightReply | None:
    """Tare/zero replies: ``T S 12.3 g``/``TI D ..`` (a weight), ``Z A``/``ZI D`` (None).

    ``<id> I`` → ``BalanceBusy``, ``<id> +``/``<id> -`` → over-/underload.
    """
    tokens = _split(line)
    _raise_general_error(tokens)
    if tokens[0] != ident or len(tokens) < 2:
        raise MtSicsParseError(f"expected a {ident} reply, got {line!r}")
    status = tokens[1]
    if len(tokens) == 2:
        if status == "I":
            raise BalanceBusy(
                f"the balance could not {_ACTS.get(ident, ident)}: busy, or not stable in time (it answered {ident} I)"
            )
        if status == "+":
            raise MtSicsOverload(
                f"the balance is overloaded (above its capacity; it answered {ident} +) and could "
                f"not {_ACTS.get(ident, ident)}: take load off the pan"
            )
        if status == "-":
            raise MtSicsUnderload(
                f"the balance is underloaded (below its zero range; it answered {ident} -) and "
                f"could not {_ACTS.get(ident, ident)}: is the collector on the pan?"
            )
        if status in ("A", "D", "S"):
            return None
        raise MtSicsParseError(f"unknown {ident} status {status!r}")
    return parse_weight(line, ids=(ident,))


@dataclass(frozen=True)
class BalanceIdentity:
    model: str
    capacity_kg: float | None
    serial_number: str


#: how many link timeouts the answer to ``TA`` is waited for (``TA`` is sent once, so a late
#: answer is never taken for another command's)
TA_ANSWER_TIMEOUTS = 4


class MtSicsBalance(StampedBalance):
    """The ``Balance`` role over MT-SICS.

    ``clock`` stamps each line on arrival (the rig clock: monotonic on hardware).
    ``rate_hz`` is the balance's configured output rate (Excellence: 2, 5, 6 or 10 lines/s).
    """

    def __init__(
        self,
        transport: LineTransport,
        clock=None,
        rate_hz: float = 10.0,
        capacity_kg: float | None = None,
        readability_kg: float = 1e-5,
        stable_timeout_s: float = 5.0,
        stream_gap_s: float | None = None,
    ):
        super().__init__(transport, clock, rate_hz, capacity_kg, readability_kg, stream_gap_s)
        self.stable_timeout_s = stable_timeout_s
        self.identity: BalanceIdentity | None = None

    # -- identify and reset --------------------------------------------------------------------

    def identify(self) -> BalanceIdentity:
        """I2 and I4; ``WrongInstrument`` when the device does not speak MT-SICS."""
        try:
            i2 = _identification(self.transport, "I2")
            i4 = _identification(self.transport, "I4")
        except (ProtocolError, MtSicsSyntaxError) as exc:
            raise WrongInstrument(f"{self.transport.name}: not an MT-SICS balance ({exc})") from exc
        model = i2.split()[0] if i2.split() else i2
        cap = parse_capacity_kg(i2)
        if cap is not None and math.isnan(self.capacity_kg):
            self.capacity_kg = cap
        self.identity = BalanceIdentity(model, cap, i4)
        return self.identity

    def levels(self) -> list[str]:
        """``I1``: the MT-SICS level and the versions of each level."""
        return parse_quoted_all(self.transport.query("I1"), "I1")

    def reset(self) -> str:
        """``@``: reset and cancel a running SIR; returns the serial number. Lines still in
        flight from a stream are read and dropped until the ``I4`` answer arrives."""
        with self.transport.exchange():
            self.transport.write_line("@")
            deadline = time.monotonic() + max(self.transport.timeout_s, 2.0 / self.rate_hz)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeout(f"{self.transport.name}: no I4 reply to @")
                line = self.transport.read_line(left)
                if line.split()[:1] == ["I4"]:
                    return parse_quoted(line, "I4")

    # -- weighing ------------------------------------------------------------------------------

    def weigh_now(self) -> tuple[float, WeightReply]:
        """``SI``: the weight now, stable or dynamic, stamped on arrival."""
        with self.transport.exchange():
            line = self.transport.query("SI")
            t = self._now()
        return t, parse_weight(line)

    def weigh_stable(self) -> tuple[float, WeightReply]:
        """``S``: the next stable weight (``BalanceBusy`` when none in time)."""
        with self.transport.exchange():
            line = self.transport.query("S", timeout_s=max(self.stable_timeout_s, self.transport.timeout_s))
            t = self._now()
        return t, parse_weight(line)

    def tare(self) -> None:
        """``TI``: tare now (grains keep landing, so no wait for stability)."""
        parse_ack(self.transport.query("TI"), "TI")

    def tare_stable(self) -> float:
        """``T``: tare on the next stable weight; returns the tare weight in kg."""
        w = parse_ack(self.transport.query("T", timeout_s=max(self.stable_timeout_s, self.transport.timeout_s)), "T")
        return w.mass_kg if w is not None else math.nan

    def tare_weight_kg(self) -> float:
        """``TA``: the tare weight the balance holds now [kg] (``TA A 250.00 g``): the raw reading
        is the net one plus it (the resume's world check compares like with like). Its one answer
        is waited for up to ``TA_ANSWER_TIMEOUTS`` link timeouts: a busy PC runs the reader late,
        and a tare not read leaves the repeat's raw reading out of the journal."""
        line = self.transport.query("TA", timeout_s=TA_ANSWER_TIMEOUTS * self.transport.timeout_s)
        tokens = _split(line)
        _raise_general_error(tokens)
        if tokens[:2] != ["TA", "A"]:
            raise MtSicsParseError(f"expected a tare weight reply (TA A <value> <unit>), got {line!r}")
        return parse_weight(" ".join(["TA", "S", *tokens[2:]]), ids=("TA",)).mass_kg

    def zero(self) -> None:
        """``Z``: zero on the next stable weight."""
        parse_ack(self.transport.query("Z", timeout_s=max(self.stable_timeout_s, self.transport.timeout_s)), "Z")

    def zero_now(self) -> None:
        """``ZI``: zero now."""
        parse_ack(self.transport.query("ZI"), "ZI")

    # -- streaming -----------------------------------------------------------------------------

    def start_stream(self) -> None:
        """``SIR``: the weight, stable or not, at the balance's rate (``lines``); ``S D`` lines
        are normal while grains land."""
        self.transport.write_line("SIR")

    parse_line = staticmethod(parse_weight)

    def stop_stream(self, quiet: bool) -> None:
        self._cancel_stream(quiet)

    def _cancel_stream(self, quiet: bool) -> None:
        """Stop SIR with ``SI`` (``@`` would also clear the tare) and drain the lines still
        in flight: the stream is over when the balance stays quiet for three line periods."""
        try:
            self.transport.write_line("SI")
            quiet_s = self.quiet_s()
            # a balance that swallowed the SI (silent for a while) streams on: SI once more after
            # 5 s of lines (50 at least), and give up after twice that (not an endless drain)
            resend_at = max(50, int(5 * self.rate_hz))
            got = 0
            while True:
                try:
                    self.transport.read_line(quiet_s if got else self.transport.timeout_s)
                    got += 1
                except LinkTimeout:
                    if got:
                        return
                    raise
                if got == resend_at:
                    self.transport.write_line("SI")
                elif got >= 2 * resend_at:
                    raise LinkTimeout(f"{self.transport.name}: the balance did not stop streaming after SI (twice)")
        except DriverError:
            if not quiet:
                raise


def _open(transport, section, clock) -> MtSicsBalance:
    return MtSicsBalance(
        transport,
        clock=clock,
        rate_hz=section.rate_hz,
        capacity_kg=section.capacity_g * 1e-3,
        readability_kg=section.readability_g * 1e-3,
        stable_timeout_s=section.stable_timeout_s,
    )


def probe(transport) -> str:
    """``I2`` and ``I4`` on a bare port: the model and serial number, or a ``DriverError``
    (an SBI balance ignores both; a SCPI instrument queues an error, cleared by its probe)."""
    i2 = _identification(transport, "I2")
    i4 = _identification(transport, "I4")
    return f"MT-SICS balance: {i2} (serial {i4})"


def _identification(transport, ident: str) -> str:
    """An ``I2``/``I4`` answer; asked again once after ``ET``: bytes left in the balance's buffer
    (a host that talked to it with other line settings) garble the first command after them."""
    try:
        return parse_quoted(transport.query(ident), ident)
    except MtSicsTransmissionError:
        return parse_quoted(transport.query(ident), ident)


DRIVER = DriverInfo(
    "balance",
    "mtsics",
    _open,
    "Mettler Toledo MT-SICS (level 0/1: S, SI, SIR, T, Z, I2, I4)",
    instrument="an MT-SICS balance",
    probe=probe,
    probe_sends="MT-SICS I2",
    errors=(
        (MtSicsOverload, "balance overloaded: take load off the pan"),
        (MtSicsUnderload, "balance underloaded (below its zero range): is the collector on the pan?"),
        (BalanceBusy, "balance busy or not stable in time; try again, or read without waiting"),
        (BalanceWeightError, "the balance reports a weight error"),
        (MtSicsSyntaxError, "not an MT-SICS balance: it does not know the command (ES)"),
        (MtSicsLogicError, "the balance cannot do that now (EL)"),
        (MtSicsTransmissionError, "the balance received garbled bytes (ET): check the line settings"),
    ),
)
