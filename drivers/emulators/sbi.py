"""A Sartorius SBI balance speaking its real bytes.

ESC commands (CR LF after them optional; several may share a line): ``ESC P`` prints one
reading, or starts and stops the stream when the print menu is set to ``autoprint`` (as the
print key does); ``ESC T`` tares (no reply); ``ESC U`` tare and ``ESC V`` zero where the model
has them (``has_uv``); ``ESC x1_``/``x2_``/``x3_`` model, serial number, software. Anything else
is ignored, as a real balance ignores what it does not know (an MT-SICS ``I2`` gets silence).

Replies are 16 bytes, or 22 with ``with_id`` (``N     `` net; ``Stat  `` on an error line);
an unstable reading has a blank unit; over- and underload print ``High``/``Low`` (``H``/``L``
with ``short_flags``); ``weight_error`` prints ``Err ###``. The pan is ``ScaleEmulator``'s.
"""

from __future__ import annotations

import numpy as np

from labflux.drivers.emulators.scale import ScaleEmulator

ESC = 0x1B


class SbiEmulator(ScaleEmulator):
    def __init__(self, *args, model: str = "BCE6202S-1S", serial_number: str = "0037512345",
                 software: str = "00-37-08", autoprint: bool = True, with_id: bool = False,
                 short_flags: bool = False, has_uv: bool = False, **kw):
        # BCE6202S: a 6200 g × 0.01 g precision balance
        super().__init__(*args, model=model, serial_number=serial_number, **kw)
        self.software = software
        self.autoprint = autoprint
        self.with_id = with_id
        self.short_flags = short_flags
        self.has_uv = has_uv

    # -- bytes -----------------------------------------------------------------------------

    def _decimals(self) -> int:
        return max(0, int(round(-np.log10(self.readability_kg * 1e3))))

    def _frame(self, sign: str, value_field: str, unit: str, ident: str = "N") -> bytes:
        body = f"{sign} {value_field:>8} {unit:<3}"
        if self.with_id:
            body = f"{ident:<6}{body}"
        return body.encode("ascii") + self.line_end

    def reading(self, presample: bool = True) -> bytes:
        if self.weight_error:
            return self._frame(" ", f"Err {self.weight_error}", "", ident="Stat")
        status, net = self._weigh(presample=presample)
        if status == "+":
            return self._frame("+", "H" if self.short_flags else "High", "", ident="Stat")
        if status == "-":
            return self._frame("-", "L" if self.short_flags else "Low", "", ident="Stat")
        if status == "I":
            return self._frame(" ", "C", "", ident="Stat")
        grams = round(net * 1e3, self._decimals())
        return self._frame("-" if grams < 0 else "+", f"{abs(grams):.{self._decimals()}f}",
                           "g" if status == "S" else "")

    def _text(self, text: str) -> bytes:
        return text.encode("ascii") + self.line_end

    # -- commands --------------------------------------------------------------------------

    def handle(self, raw: bytes) -> bytes:
        out = b""
        for part in raw.split(bytes([ESC]))[1:]:  # text before the first ESC is ignored
            cmd = part.decode("ascii", "replace").strip()
            self.commands.append(cmd)
            out += self._command(cmd)
        return out

    def _command(self, cmd: str) -> bytes:
        if cmd in self.refuse:
            return b""
        if cmd == "P":
            if not self.autoprint:
                return self.reading()
            if self._streaming:
                self._streaming = False
            else:
                self.start_stream()
            return b""
        if cmd == "T" or (cmd in ("U", "V") and self.has_uv):
            if self.on_tare is not None and cmd != "V":
                self.on_tare()
            self._weigh(presample=False)
            gross = self._last[1] if self._last else self.gross_kg()
            if cmd == "V":
                self.zero_kg, self.tare_kg = gross, 0.0
            else:
                self.tare_kg = gross - self.zero_kg
            return b""
        if cmd == "x1_":
            return self._text(self.model)
        if cmd == "x2_":
            return self._text(self.serial_number)
        if cmd == "x3_":
            return self._text(self.software)
        return b""

    def stream_line(self) -> bytes:
        return self.reading(presample=False)
