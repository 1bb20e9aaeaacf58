"""SCPI command parsing for the emulators: long or short mnemonics in any case, optional
leading colon, numeric channel suffixes, ``;``-separated commands, NRf numbers, an error
queue, ``*IDN?``/``*CLS``/``*ESR?``/``*OPC``/``*OPC?``/``*RST``/``SYST:ERR?``.

``*ESR?`` answers the standard event status register as a signed integer and clears it: bit 0
operation complete (``*OPC``), bit 2 query error (-4xx), bit 3 device-specific error (-3xx),
bit 4 execution error (-2xx), bit 5 command error (-1xx)."""

from __future__ import annotations

import re
from collections.abc import Callable

from labflux.drivers.emulators.base import Device, Faults

_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def mnemonic_matches(node: str, spec: str) -> bool:
    """``spec`` is written SCPI style, short form in capitals: ``FREQuency``."""
    short = "".join(c for c in spec if c.isupper() or c.isdigit() or c in "*?")
    node = node.upper()
    return node == short or node == spec.upper()


class ScpiDevice(Device):
    """Subclasses extend ``self.table``: a list of (pattern, handler). A pattern is a tuple
    of mnemonic specs, with ``[...]`` marking an optional node; the handler gets
    (suffixes, argument text, is_query) and returns a reply string, bytes (a binary block,
    ``#...``) or None."""

    idn = "labflux,EMULATOR,0,1.0"

    def __init__(self, seed: int = 0):
        self.faults = Faults(seed)
        self.errors: list[tuple[int, str]] = []
        self.esr = 0  #: the standard event status register
        self.log: list[str] = []
        self.table: list[tuple[tuple[str, ...], Callable]] = [
            (("*IDN?",), lambda s, a, q: self.idn),
            (("*CLS",), self._cls),
            (("*OPC?",), lambda s, a, q: self.opc()),
            (("*OPC",), self._opc_set),
            (("*ESR?",), self._esr),
            (("*RST",), lambda s, a, q: self.rst()),
            (("SYSTem", "ERRor"), self._syst_err),
        ]

    def push_error(self, code: int, msg: str) -> None:
        if len(self.errors) < 20:
            self.errors.append((code, msg))
        self.esr |= {1: 0x20, 2: 0x10, 3: 0x08, 4: 0x04}.get(-code // 100, 0)

    def _cls(self, s, a, q):
        self.errors.clear()
        self.esr = 0

    def _opc_set(self, s, a, q):
        self.opc()
        self.esr |= 0x01

    def _esr(self, s, a, q):
        value, self.esr = self.esr, 0
        return f"{value:+d}"

    def _syst_err(self, s, a, q):
        if not q:
            self.push_error(-113, "Undefined header")
            return None
        code, msg = self.errors.pop(0) if self.errors else (0, "No error")
        return f'{code:+d},"{msg}"'

    def opc(self) -> str:
        return "1"

    def rst(self) -> None:
        self.errors.clear()

    def number(self, arg: str, lo: float, hi: float) -> float | None:
        a = arg.strip().upper()
        if a in ("MIN", "MINIMUM"):
            return lo
        if a in ("MAX", "MAXIMUM"):
            return hi
        if not _NUM.match(a):
            self.push_error(-104, "Data type error")
            return None
        v = float(a)
        if not lo <= v <= hi:
            self.push_error(-222, "Data out of range")
            return None
        return v

    def boolean(self, arg: str) -> bool | None:
        a = arg.strip().upper()
        if a in ("1", "ON"):
            return True
        if a in ("0", "OFF"):
            return False
        self.push_error(-224, "Illegal parameter value")
        return None

    def _match(self, nodes: list[str], pattern: tuple[str, ...]) -> list[int] | None:
        suffixes: list[int] = []
        i = 0
        for spec in pattern:
            optional = spec.startswith("[")
            spec = spec.strip("[]")
            if i < len(nodes):
                m = re.fullmatch(r"([A-Za-z*]+\??)(\d*)", nodes[i])
                if m and mnemonic_matches(m.group(1), spec):
                    suffixes.append(int(m.group(2)) if m.group(2) else 1)
                    i += 1
                    continue
            if optional:
                suffixes.append(1)
                continue
            return None
        return suffixes if i == len(nodes) else None

    def execute(self, command: str) -> str | None:
        command = command.strip()
        if not command:
            return None
        header, _, arg = command.partition(" ")
        is_query = header.endswith("?")
        nodes = [n for n in header.lstrip(":").rstrip("?").split(":")]
        if header.startswith("*"):
            nodes = [header]
        for pattern, handler in self.table:
            pat = pattern if header.startswith("*") else tuple(p.rstrip("?") for p in pattern)
            s = self._match(nodes, pat)
            if s is not None:
                return handler(s, arg, is_query)
        self.push_error(-113, "Undefined header")
        return None

    def handle(self, raw: bytes) -> bytes:
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            self.push_error(-101, "Invalid character")
            return b""
        self.log.append(text)
        replies = []
        for part in text.split(";"):
            r = self.execute(part)
            if r is not None:
                replies.append(r.encode() if isinstance(r, str) else r)
        if not replies:
            return b""
        return b";".join(replies) + b"\n"  # a lone binary block (``#...``) goes out as it is
