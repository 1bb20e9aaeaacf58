"""A link whose instrument is a script: the real ``LineTransport`` (line framing, timeouts,
locks) over a function that answers each command with lines, for replies no emulator gives
(an empty I2 text, a balance that streams through @, an instrument that answers garbage).

Not a test module (pytest collects ``test_*.py`` only).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable, Iterator

from labflux.drivers.transport import LineTransport

_ids = itertools.count()


class ScriptedLink(LineTransport):
    """``answer(command)`` gives the lines the instrument sends back (none: silent), after
    ``delay_s(command)`` seconds (asked after ``answer``). ``stream``: lines it sends unasked,
    one per read (a running SIR)."""

    def __init__(self, answer: Callable[[str], Iterable[str]], timeout_s: float = 0.2,
                 stream: Iterator[str] | None = None, delay_s: Callable[[str], float] = lambda command: 0.0):
        self.answer = answer
        self.stream = stream
        self.delay_s = delay_s
        self._ready_at = 0.0
        self.commands: list[str] = []
        self._pending = bytearray()
        super().__init__(f"scripted://{next(_ids)}", timeout_s=timeout_s, name="scripted")

    def _open_port(self) -> None:
        pass

    def _close_port(self) -> None:
        pass

    def _reset_input(self) -> None:
        self._pending.clear()

    def _write_bytes(self, data: bytes) -> None:
        command = data.decode("ascii").strip()
        self.commands.append(command)
        for line in self.answer(command):
            self._pending += line.encode("ascii") + b"\r\n"
        self._ready_at = time.monotonic() + self.delay_s(command)

    def _read_chunk(self, remaining_s: float, want: int | None = None) -> bytes:
        if self._pending and time.monotonic() >= self._ready_at:
            chunk = bytes(self._pending)
            self._pending.clear()
            return chunk
        if self.stream is not None and not self._pending:
            line = next(self.stream, None)
            if line is not None:
                time.sleep(0.001)  # a line period, short
                return line.encode("ascii") + b"\r\n"
        time.sleep(min(remaining_s, 0.01))
        return b""
