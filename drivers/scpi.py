"""SCPI basics shared by the generator and the digitizer: NRf numbers, ``SYST:ERR?``
replies, ``*IDN?`` replies, IEEE 488.2 definite-length blocks, and an instrument base class
that reads the error queue after every write."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from labflux.drivers.errors import DriverError, LinkGarbage, ProtocolError, ScpiError, WrongInstrument, require_text
from labflux.drivers.link import LineTransport

_NRF = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


class ScpiParseError(ProtocolError, LinkGarbage):
    """A reply that is not the SCPI form expected."""


def parse_nrf(text: str) -> float:
    """An NR1/NR2/NR3 number (``+1.000000000000000E+03``, ``12``, ``.5``) → float."""
    require_text(text, ScpiParseError)
    s = text.strip()
    if not _NRF.match(s):
        raise ScpiParseError(f"not a number: {text!r}")
    value = float(s)
    if not math.isfinite(value):
        raise ScpiParseError(f"not a finite number: {text!r}")
    return value


def parse_error_reply(text: str) -> tuple[int, str]:
    """``+0,"No error"`` / ``-222,"Data out of range"`` → (code, message)."""
    require_text(text, ScpiParseError)
    head, sep, msg = text.strip().partition(",")
    if not sep or not re.fullmatch(r"[+-]?\d{1,6}", head.strip()):
        raise ScpiParseError(f"not a SYST:ERR? reply: {text!r}")
    msg = msg.strip()
    if len(msg) >= 2 and msg[0] == '"' and msg[-1] == '"':
        msg = msg[1:-1]
    return int(head), msg


@dataclass(frozen=True)
class Identity:
    manufacturer: str
    model: str
    serial_number: str
    firmware: str


def parse_idn(text: str) -> Identity:
    """``*IDN?`` → its four comma-separated fields."""
    require_text(text, ScpiParseError)
    fields = [f.strip() for f in text.strip().split(",")]
    if len(fields) != 4 or not fields[0] or not fields[1]:
        raise ScpiParseError(f"not an *IDN? reply: {text!r}")
    return Identity(*fields)


def parse_block_header(head: bytes) -> tuple[int, int]:
    """``#<n><len>`` at the start of ``head`` → (header length, data length).

    Raises ``ScpiParseError`` if the bytes are not a definite-length block header; an
    indefinite block (``#0``) is refused.
    """
    if len(head) < 2 or head[:1] != b"#":
        raise ScpiParseError(f"not a block: {bytes(head[:16])!r}")
    n = head[1] - 0x30
    if not 1 <= n <= 9:
        raise ScpiParseError(f"not a definite-length block header: {bytes(head[:16])!r}")
    digits = head[2 : 2 + n]
    if len(digits) < n:
        raise ScpiParseError(f"block header cut off: {bytes(head[:16])!r}")
    if not all(0x30 <= b <= 0x39 for b in digits):
        raise ScpiParseError(f"bad block length digits: {bytes(digits)!r}")
    return 2 + n, int(digits.decode())


def parse_block(data: bytes) -> bytes:
    """A whole definite-length block (header, payload, optional line end) → the payload."""
    hlen, dlen = parse_block_header(data)
    payload = data[hlen : hlen + dlen]
    if len(payload) != dlen:
        raise ScpiParseError(f"block cut off: {len(payload)} of {dlen} bytes")
    tail = data[hlen + dlen :]
    if tail not in (b"", b"\n", b"\r\n"):
        raise ScpiParseError(f"bytes after the block: {bytes(tail[:16])!r}")
    return bytes(payload)


def probe(transport) -> str:
    """``*IDN?`` on a bare port: what SCPI instrument answers, in one line (the errors an
    earlier probe's bytes left in its queue are cleared); a ``DriverError`` otherwise."""
    ident = parse_idn(transport.query("*IDN?"))
    for _ in range(5):  # clear the errors a balance probe's I2 and ESC x1_ left in its queue
        if transport.query("SYST:ERR?").strip().split(",")[0].lstrip("+") in ("0", ""):
            break
    transport.discard_input()
    return (
        f"SCPI instrument: {ident.manufacturer} {ident.model} (serial {ident.serial_number}, firmware {ident.firmware})"
    )


class ScpiInstrument:
    """An SCPI instrument on a transport: every write is followed by ``SYST:ERR?`` reads
    until the queue is empty, and errors are raised as ``ScpiError``."""

    expected_models: tuple[str, ...] = ()
    kind = "instrument"

    def __init__(self, transport: LineTransport):
        self.transport = transport
        self.identity: Identity | None = None

    def query(self, command: str, timeout_s: float | None = None) -> str:
        return self.transport.query(command, timeout_s)

    def query_number(self, command: str) -> float:
        return parse_nrf(self.query(command))

    def errors(self, limit: int = 32) -> list[tuple[int, str]]:
        out: list[tuple[int, str]] = []
        with self.transport.exchange():
            for _ in range(limit):
                code, msg = parse_error_reply(self.query("SYST:ERR?"))
                if code == 0:
                    return out
                out.append((code, msg))
        raise ProtocolError(f"{self.transport.name}: error queue did not empty after {limit} reads: {out[-3:]}")

    def write(self, command: str) -> None:
        with self.transport.exchange():
            self.transport.write_line(command)
            errs = self.errors()
        if errs:
            raise ScpiError(command, errs)

    def identify(self) -> Identity:
        try:
            ident = parse_idn(self.query("*IDN?"))
        except ProtocolError as exc:
            raise WrongInstrument(f"{self.transport.name}: not an SCPI {self.kind} ({exc})") from exc
        if self.expected_models and not any(ident.model.upper().startswith(m.upper()) for m in self.expected_models):
            raise WrongInstrument(
                f"{self.transport.name}: {ident.manufacturer} {ident.model} is not a {self.kind} "
                f"(expected a model starting {'/'.join(self.expected_models)})"
            )
        self.identity = ident
        return ident


__all__ = [
    "DriverError",
    "Identity",
    "ScpiInstrument",
    "ScpiParseError",
    "parse_block",
    "parse_block_header",
    "parse_error_reply",
    "parse_idn",
    "parse_nrf",
]
