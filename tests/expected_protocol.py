"""A link that is an ordered conversation, in the manner of PyMeasure's ``expected_protocol``:
``ExpectedProtocol([(command, reply), ...])`` is the real ``LineTransport`` (its line framing,
lock and timeouts) over a port that checks each write against the next expected command and
then offers its reply, so a test lists the exact bytes of an exchange in order.

- ``command``: bytes, compared as they are; or text, meaning that text and the link's line end
  (``SerialSettings.eol``: CR LF unless told otherwise), which is what ``write_line`` sends.
- ``reply``: bytes, sent as they are; text, sent with LF after it (a SCPI instrument's reply
  terminator); or None: the instrument sends nothing, so a read waits ``timeout_s`` and
  raises ``LinkTimeout`` (a silent instrument, or a command that has no reply).

A write that is not the next expected command, a write after the last pair, or a write while
the reply to the one before is still unread fails with an ``AssertionError`` naming its index,
what was expected and what came. ``with`` asserts on leaving that every pair was consumed and
every reply read; a failure is raised again there even if the code under test caught it.

Not a test module (pytest collects ``test_*.py`` only).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterable

from labflux.drivers.link import LineTransport, SerialSettings

_ids = itertools.count()

Pair = tuple[bytes | str, bytes | str | None]


class ExpectedProtocol(LineTransport):
    def __init__(self, pairs: Iterable[Pair], settings: SerialSettings = SerialSettings(),
                 timeout_s: float = 0.05, name: str = "expected"):
        eol = settings.eol.encode("ascii")
        self.pairs: list[tuple[bytes, bytes | None]] = [
            (c if isinstance(c, bytes) else c.encode("ascii") + eol,
             r if r is None or isinstance(r, bytes) else r.encode("ascii") + b"\n")
            for c, r in pairs
        ]
        self.done = 0  #: pairs consumed so far
        self.failures: list[str] = []
        self._reply = bytearray()  #: the instrument's bytes not yet read by the link
        super().__init__(f"expected://{next(_ids)}", settings, timeout_s=timeout_s, name=name, take_lock=False)

    # -- the port ------------------------------------------------------------------------------

    def _fail(self, message: str):
        self.failures.append(message)
        raise AssertionError(message)

    def _write_bytes(self, data: bytes) -> None:
        i = self.done
        if self._reply or self._buf:
            self._fail(f"command #{i} {data!r} sent while the reply to #{i - 1} is unread: "
                       f"{bytes(self._buf) + bytes(self._reply)!r}")
        if i >= len(self.pairs):
            self._fail(f"command #{i}: expected nothing more ({len(self.pairs)} pairs), got {data!r}")
        want, reply = self.pairs[i]
        if data != want:
            self._fail(f"command #{i}: expected {want!r}, got {data!r}")
        self.done = i + 1
        if reply is not None:
            self._reply += reply

    def _read_chunk(self, remaining_s: float, want: int | None = None) -> bytes:
        if self._reply:
            chunk = bytes(self._reply)
            self._reply.clear()
            return chunk
        time.sleep(remaining_s)  # nothing to send: silence until the link's deadline
        return b""

    def _open_port(self) -> None:
        pass

    def _close_port(self) -> None:
        pass

    def _reset_input(self) -> None:
        self._reply.clear()

    # -- the check -----------------------------------------------------------------------------

    def assert_all_consumed(self) -> None:
        """Every pair consumed and every reply read (and no failure on the way)."""
        if self.failures:
            raise AssertionError(self.failures[0])
        if self.done < len(self.pairs):
            raise AssertionError(f"{len(self.pairs) - self.done} expected pair(s) not consumed; the first is "
                                 f"#{self.done}: {self.pairs[self.done][0]!r}")
        unread = bytes(self._buf) + bytes(self._reply)
        if unread:
            raise AssertionError(f"the reply to #{self.done - 1} was never read: {unread!r}")

    def __exit__(self, exc_type, exc, tb):
        try:
            # a failure is raised again even when the code under test caught it
            if exc_type is None or self.failures:
                self.assert_all_consumed()
        finally:
            self.close()
        return False
