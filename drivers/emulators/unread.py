"""Which stream lines an emulated balance wrote to its pty that the host has not read yet.

The emulator's server thread writes each stream line to the pty's master when it falls due in
rig time; the run's reader thread reads them from the slave. A governed world
(``rigclock.GovernedClock``) already waits for a process held up and for a stream thread that
cannot send at its rate; ``UnreadLines`` lets it wait for the reader too: on a busy machine the
reader may not run for tens of milliseconds while the world's other threads do (at × 25–50 a
40 ms starvation is 10–20 line periods), and it would then read the lines sent meanwhile late,
in a burst, which the run's timing gate flags as on a real host that did not read its port.

It keeps (end byte offset, due rig time) of each stream line written and asks the tty how many
bytes are still unread (``FIONREAD`` on a slave fd the server holds). The kernel moves bytes
written to a pty's master on to the slave's input queue in a worker, later, and ``FIONREAD``
does not count those in flight: read as "consumed", the line the reader has not seen would let
the world run on. A poll of the slave waits for that worker, but only when no byte waits in the
queue; so bytes count as read only once they reached the queue for sure: when the queue is
empty, after a poll; else of the bytes written before the last such poll, those no longer in
the queue (a reader behind is then taken a little further behind than it is, until it has
read the queue empty: the world waits a little longer, never too little). The oldest line not read
yet is the one the world waits for (``scale.ScaleEmulator.paced_until_rig_s``), told with how
long the reader has read nothing while lines waited: one idle for long is no reader (a port
nobody reads, e.g. SBI's autoprint left running), and the world does not wait for it.
"""

from __future__ import annotations

import collections
import fcntl
import select
import struct
import termios
import threading
import time

#: the most lines kept: older ones are of a port nobody reads (far past any wait)
MAX_LINES = 4096


class UnreadLines:
    """A pty's stream lines the client has not read (see the module's docstring). The server's
    thread calls ``attach``/``detach`` with its pty and ``wrote`` after each write; any thread
    calls ``oldest``."""

    def __init__(self):
        self._lock = threading.Lock()
        self._fd: int | None = None
        self._written = 0  #: bytes written to the pty since it was attached
        self._consumed = 0  #: of them, read by the client (or discarded) for sure, when last asked
        self._flushed = 0  #: of them, those sure to have reached the tty (a poll waited for them)
        self._lines: collections.deque[tuple[int, float]] = collections.deque(maxlen=MAX_LINES)
        self._progress_wall_s = time.monotonic()  #: when a byte was last read, or none waited

    def attach(self, fd: int) -> None:
        """A fresh pty: ``fd`` is its slave, held open by the server (counts start again)."""
        with self._lock:
            self._fd = fd
            self._written = self._consumed = self._flushed = 0
            self._lines.clear()
            self._progress_wall_s = time.monotonic()

    def detach(self) -> None:
        """The pty is about to close: nothing to wait for (before its fd is closed, never after)."""
        with self._lock:
            self._fd = None
            self._lines.clear()

    def wrote(self, n_bytes: int, due_s: float | None = None) -> None:
        """``n_bytes`` were written to the master: a stream line due at rig time ``due_s``, or
        other bytes (a reply, noise: ``None``)."""
        with self._lock:
            if self._fd is None:
                return
            self._written += n_bytes
            if due_s is not None:
                if not self._lines:  # the first to wait: the reader's time runs from now
                    self._progress_wall_s = time.monotonic()
                self._lines.append((self._written, due_s))

    def oldest(self) -> tuple[float, float] | None:
        """(due rig s, idle wall s): the due time of the oldest stream line written and not yet
        read, and the wall time since the client last read a byte while lines waited; None when
        every line was read (or the pty cannot be asked)."""
        with self._lock:
            now = time.monotonic()
            if self._fd is None or not self._lines:
                self._progress_wall_s = now
                return None
            written = self._written
            try:
                unread = _unread_bytes(self._fd)
                if unread == 0:  # nothing waits in the tty: a poll first waits for the bytes in flight
                    select.select([self._fd], [], [], 0)
                    unread = _unread_bytes(self._fd)
                    self._flushed = written
                    consumed = written - unread
                else:  # a poll would not wait for them: only the bytes flushed before count as there
                    consumed = self._flushed - unread
            except (OSError, ValueError):
                return None
            if consumed > self._consumed:
                self._consumed = consumed
                self._progress_wall_s = now
            lines = self._lines
            while lines and lines[0][0] <= consumed:
                lines.popleft()
            if not lines:
                self._progress_wall_s = now
                return None
            return lines[0][1], now - self._progress_wall_s


def _unread_bytes(fd: int) -> int:
    """Bytes in the tty's input queue (``FIONREAD``): not those still in flight to it."""
    return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
