"""An MT-SICS balance (Excellence-like) speaking its real bytes.

The pan (mass, zero, tare, stability, over-/underload flags) is ``ScaleEmulator``'s. Faults:
``faults.silent``/``garble_lines``/``truncate_lines`` (see ``base.Faults``),
``overload``/``underload``/``busy`` flags, ``stream_stop_after`` (SIR goes quiet after that
many lines), ``server.drop()``.
"""

from __future__ import annotations

import time

import numpy as np

from labflux.drivers.emulators.scale import ScaleEmulator

#: (level, command) of every command this emulator implements, in the order ``I0`` lists them:
#: all of level 0, and the level-1 commands the driver and common clients use.
COMMANDS = (
    (0, "I0"),
    (0, "I1"),
    (0, "I2"),
    (0, "I3"),
    (0, "I4"),
    (0, "I5"),
    (0, "S"),
    (0, "SI"),
    (0, "SIR"),
    (0, "Z"),
    (0, "ZI"),
    (0, "@"),
    (1, "T"),
    (1, "TA"),
    (1, "TAC"),
    (1, "TI"),
    (1, "D"),
    (1, "DW"),
)


class MtSicsEmulator(ScaleEmulator):
    #: the Excellence balances' factory line settings (``uart.LineSettings.parse``)
    FACTORY_LINE = "9600,8N1,xonxoff"

    def __init__(
        self,
        *args,
        model: str = "MS6002S",
        serial_number: str = "B123456789",
        software: str = "2.10 10.28.0.493.142",
        software_id: str = "11671158C",
        **kw,
    ):
        # MS6002S: a 6200 g × 0.01 g precision balance
        super().__init__(*args, model=model, serial_number=serial_number, **kw)
        self.software = software  #: I3: the software version and type definition number
        self.software_id = software_id  #: I5: the software's material number
        self.display_text: str | None = None  #: D "text" (None: the weight is shown)

    def _fmt(self, ident: str, status: str, net_kg: float) -> bytes:
        grams = net_kg * 1e3
        decimals = max(0, int(round(-np.log10(self.readability_kg * 1e3))))
        return f"{ident} {status} {grams:>10.{decimals}f} g".encode() + self.line_end

    def _line(self, text: str) -> bytes:
        return text.encode() + self.line_end

    def _weight_reply(self, ident: str, need_stable: bool) -> bytes:
        if self.weight_error:
            return self._line(f"{ident} S Error {self.weight_error}")
        deadline = time.monotonic() + self.stable_timeout_s
        while True:
            status, net = self._weigh()
            if status in ("+", "-", "I"):
                return self._line(f"{ident} {status}")
            assert net is not None  # only + - I come without one
            if status == "S" or not need_stable:
                return self._fmt(ident, status, net)
            if time.monotonic() >= deadline:
                return self._line(f"{ident} I")
            time.sleep(self._real_per_world() / self.rate_hz)

    # -- commands --------------------------------------------------------------------------

    def handle(self, raw: bytes) -> bytes:
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            return self._line("ET")
        cmd = line.strip()
        self.commands.append(cmd)
        parts = cmd.split()
        if not parts:
            return b""
        head = parts[0]
        if head in self.refuse:
            return self._line("EL")
        if head in ("S", "SI", "SR", "@") and self._streaming:
            self._streaming = False
        if head == "@":
            self.tare_kg = 0.0
            self.display_text = None
            return self._line(f'I4 A "{self.serial_number}"')
        if head in ("I0", "I1", "I2", "I3", "I4", "I5") and len(parts) > 1:
            return self._line("ES")  # the identification commands take no parameter
        if head == "I0":  # one line a command: "B" while more follow, "A" on the last
            return b"".join(
                self._line(f'I0 {"A" if i == len(COMMANDS) - 1 else "B"} {level} "{name}"')
                for i, (level, name) in enumerate(COMMANDS)
            )
        if head == "I1":  # level 0 complete, level 1 in part (its version still given)
            return self._line('I1 A "0" "2.20" "2.20" "" ""')
        if head == "I2":
            return self._line(f'I2 A "{self.model} {self.capacity_kg * 1e3:.4f} g"')
        if head == "I3":
            return self._line(f'I3 A "{self.software}"')
        if head == "I4":
            return self._line(f'I4 A "{self.serial_number}"')
        if head == "I5":
            return self._line(f'I5 A "{self.software_id}"')
        if head == "TA" and len(parts) == 1:
            return self._fmt("TA", "A", self.tare_kg)
        if head == "TAC":
            self.tare_kg = 0.0
            return self._line("TAC A")
        if head == "D":
            text = cmd[1:].strip()
            if not (len(text) >= 2 and text[0] == text[-1] == '"'):
                return self._line("ES")
            self.display_text = text[1:-1]
            return self._line("D A")
        if head == "DW":
            self.display_text = None
            return self._line("DW A")

        if head == "S":
            return self._weight_reply("S", need_stable=True)
        if head == "SI":
            return self._weight_reply("S", need_stable=False)
        if head == "SIR":
            self.start_stream()
            return b""
        if head in ("T", "TI"):
            status, _ = self._weigh()
            if status in ("+", "-", "I"):
                return self._line(f"{head} {status}")
            if head == "T":
                reply = self._weight_reply("T", need_stable=True)
                if reply.split()[1] == b"I":
                    return reply
                status = "S"
            if self.on_tare is not None:
                self.on_tare()
            gross = self._last[1] if self._last else self.gross_kg()
            self.tare_kg = gross - self.zero_kg
            return self._fmt(head, status, self.tare_kg)
        if head in ("Z", "ZI"):
            status, _ = self._weigh()
            if status == "I":
                return self._line(f"{head} I")
            if status in ("+", "-"):
                return self._line(f"{head} {status}")
            if head == "Z" and self._weight_reply("Z", need_stable=True).split()[1] == b"I":
                return self._line("Z I")
            self.zero_kg = self._last[1] if self._last else self.gross_kg()
            self.tare_kg = 0.0
            return self._line(f"{head} {'A' if head == 'Z' else status}")
        return self._line("ES")

    # -- SIR ---------------------------------------------------------------------------------

    def stream_line(self) -> bytes:
        status, net = self._weigh(presample=False)
        if status in ("+", "-", "I"):
            return self._line(f"S {status}")
        assert net is not None  # only + - I come without one
        return self._fmt("S", status, net)
