"""A Sartorius SBI balance speaking its real bytes, as the CP/LE/Combics operating
instructions describe them.

Commands (``command_ends``): ESC and a letter (``ESC P``, ``ESC T``...) is complete as it is;
ESC, a letter, a digit and ``_`` (``ESC x1_``) likewise; CR and LF after them are optional
and ignored, and several commands may follow one another with nothing between them. ``ESC P``
prints one reading in ``print_mode = "manual"``; in ``"auto"`` it starts and stops the
automatic print (the menu setting that lets the print key stop it). ``ESC T`` tares (no
reply); ``ESC U`` tare and ``ESC V`` zero where the model has them (``has_uv``);
``ESC x1_``/``x2_``/``x3_`` model, serial number, software. Anything else is ignored, as a
real balance ignores what it does not know (an MT-SICS ``I2`` gets silence).

Lines are 16 characters (``line_chars = 16``) or 22 with an ID code first (``N     `` net;
``Stat  `` for a special code or an error). A reading: sign or space, space, 8 characters of
value with its decimal point, space, 3 of unit (blank while not stable), CR LF. Special
codes stand alone in position 7 of the 16-character body, no sign: ``H`` overload, ``L``
underload, ``C`` calibration/adjustment; an error is ``Err`` and its number (``   Err  003   ``).
``weight_error`` prints one. The pan is ``ScaleEmulator``'s.
"""

from __future__ import annotations

import numpy as np

from labflux.drivers.emulators.scale import ScaleEmulator

ESC = 0x1B
#: Format-1 commands: ESC and one of these letters is a whole command.
SINGLE_LETTER = frozenset(b"KLMNOPRSTUVZ")
PRINT_MODES = ("manual", "auto")
LINE_CHARS = (16, 22)


class SbiEmulator(ScaleEmulator):
    #: the CP series' factory line settings (``uart.LineSettings.parse``); its print menu's
    #: factory setting is manual print
    FACTORY_LINE = "1200,7O1,rtscts"

    def __init__(
        self,
        *args,
        model: str = "CP3202S",
        serial_number: str = "0012345678",
        software: str = "00-20-07",
        print_mode: str = "manual",
        line_chars: int = 16,
        has_uv: bool = False,
        **kw,
    ):
        # the model string of a CP-series precision balance (the series' factory settings: 1200
        # baud, 7 data bits, odd parity, 1 stop bit, hardware handshake, manual print); SBI does
        # not report a capacity, and the pan's is the one given (the simulated rig's)
        super().__init__(*args, model=model, serial_number=serial_number, **kw)
        if print_mode not in PRINT_MODES:
            raise ValueError(f"print_mode must be one of {PRINT_MODES}, not {print_mode!r}")
        if line_chars not in LINE_CHARS:
            raise ValueError(f"line_chars must be 16 or 22, not {line_chars!r}")
        self.software = software
        self.print_mode = print_mode
        self.line_chars = line_chars
        self.has_uv = has_uv

    # -- bytes -----------------------------------------------------------------------------

    def _decimals(self) -> int:
        return max(0, int(round(-np.log10(self.readability_kg * 1e3))))

    def _line(self, body: str, ident: str = "N") -> bytes:
        """``body`` (14 characters) with the ID code before it in the 22-character format."""
        assert len(body) == 14, body
        if self.line_chars == 22:
            body = f"{ident:<6}{body}"
        return body.encode("ascii") + self.line_end

    def _special(self, code: str) -> bytes:
        return self._line(f"{'':6}{code:<8}", ident="Stat")

    def reading(self, presample: bool = True) -> bytes:
        if self.weight_error:
            return self._line(f"   Err  {int(self.weight_error):03d}   ", ident="Stat")
        status, net = self._weigh(presample=presample)
        if status == "+":
            return self._special("H")
        if status == "-":
            return self._special("L")
        if status == "I":
            return self._special("C")
        assert net is not None  # only + - I come without one
        d = self._decimals()
        grams = round(net * 1e3, d)
        sign = "-" if grams < 0 else "+"
        return self._line(f"{sign} {abs(grams):>8.{d}f} {('g' if status == 'S' else ''):<3}")

    def _text(self, text: str) -> bytes:
        return text.encode("ascii") + self.line_end

    # -- commands --------------------------------------------------------------------------

    def command_ends(self, buf: bytearray) -> list[bytes]:
        """Whole commands at the front of ``buf`` (taken out of it); an incomplete one waits.
        Bytes before an ESC (CR, LF, anything) are dropped, as the balance ignores them."""
        out: list[bytes] = []
        while True:
            start = buf.find(ESC)
            if start < 0:
                buf.clear()
                return out
            del buf[:start]
            if len(buf) < 2:
                return out
            letter = buf[1]
            if letter in SINGLE_LETTER:
                out.append(bytes(buf[:2]))
                del buf[:2]
                continue
            end = buf.find(b"_", 1)
            nxt = buf.find(ESC, 1)
            if 0 <= nxt and (end < 0 or nxt < end):  # an unknown command cut short by the next one
                out.append(bytes(buf[:nxt]))
                del buf[:nxt]
                continue
            if end < 0:
                if len(buf) > 32:  # no command is this long: noise
                    buf.clear()
                return out
            out.append(bytes(buf[: end + 1]))
            del buf[: end + 1]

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
            if self.print_mode == "manual":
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
