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


class MtSicsEmulator(ScaleEmulator):
    def __init__(self, *args, model: str = "MS6002S", serial_number: str = "B123456789", **kw):
        # MS6002S: a 6200 g × 0.01 g precision balance
        super().__init__(*args, model=model, serial_number=serial_number, **kw)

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
            return self._line(f'I4 A "{self.serial_number}"')
        if head == "I1":
            return self._line('I1 A "01" "2.20" "2.20" "" ""')
        if head == "I2":
            return self._line(f'I2 A "{self.model} {self.capacity_kg * 1e3:.4f} g"')
        if head == "I4":
            return self._line(f'I4 A "{self.serial_number}"')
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
        return self._fmt("S", status, net)
