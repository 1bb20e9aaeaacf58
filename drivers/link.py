"""Instrument links: one line/block interface (``LineTransport``) and its pyserial
implementation (``Transport``, on ``serial.serial_for_url``: device paths, ``socket://HOST:PORT``,
``rfc2217://...``). The PyVISA one is ``labflux.drivers.visa.VisaTransport``; which of the two a
port string gets is ``labflux.drivers.transport.open_transport``'s choice, above both, so
drivers never know which they have.

One command is outstanding at a time (a lock covers each exchange), every read has a
timeout, and failures come back as typed errors: ``LinkTimeout`` (silence), ``LinkGarbage``
(bytes that are not a line), ``LinkDropped`` (the port or socket went away). ``reconnect``
reopens the port; ``traffic_log`` (a text file) records every byte each way for diagnosis.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import TextIO

import serial

try:  # a pty or tty gone under a write: pyserial's flush raises termios.error, not an OSError
    from termios import error as _TermiosError
except ImportError:  # pragma: no cover - not POSIX
    _TermiosError = OSError  # type: ignore[misc,assignment]

from labflux.drivers.errors import LinkDropped, LinkGarbage, LinkTimeout
from labflux.drivers.locks import PortLock, Unowned

_EOLS = {"CRLF": "\r\n", "CR": "\r", "LF": "\n"}
_PARITIES = {
    "N": serial.PARITY_NONE,
    "E": serial.PARITY_EVEN,
    "O": serial.PARITY_ODD,
    "M": serial.PARITY_MARK,
    "S": serial.PARITY_SPACE,
}


@dataclass(frozen=True)
class SerialSettings:
    """Line settings. Ignored by sockets and ptys; a real serial port uses them all.

    ``line_end`` is ``"CRLF"``, ``"CR"`` or ``"LF"``: what we send. On reading, any of CR LF,
    CR or LF ends a line, so a balance configured differently still parses.
    """

    baudrate: int = 9600
    bytesize: int = 8
    parity: str = "N"
    stopbits: float = 1
    xonxoff: bool = False
    rtscts: bool = False
    line_end: str = "CRLF"

    def __post_init__(self):
        if self.line_end not in _EOLS:
            raise ValueError(f"line_end must be one of {sorted(_EOLS)}, not {self.line_end!r}")
        if self.parity not in _PARITIES:
            raise ValueError(f"parity must be one of {sorted(_PARITIES)}, not {self.parity!r}")
        if self.bytesize not in (5, 6, 7, 8):
            raise ValueError(f"bytesize must be 5-8, not {self.bytesize}")
        if self.stopbits not in (1, 1.5, 2):
            raise ValueError(f"stopbits must be 1, 1.5 or 2, not {self.stopbits}")

    @property
    def eol(self) -> str:
        return _EOLS[self.line_end]


class LineTransport:
    """One instrument link, whatever carries it. Use ``with transport.exchange():`` to hold it
    for a multi-line exchange; ``query`` and ``write_line`` take the lock themselves.

    A subclass supplies the port: ``_open_port``, ``_close_port``, ``_write_bytes`` and
    ``_read_chunk`` (raising ``LinkTimeout``/``LinkDropped`` for its own library's errors),
    ``_reset_input``; lines, blocks, the lock and the traffic log are here, once.
    """

    def __init__(
        self,
        url: str,
        settings: SerialSettings = SerialSettings(),
        timeout_s: float = 1.0,
        max_line: int = 4096,
        traffic_log: TextIO | None = None,
        name: str = "",
        open_now: bool = True,
        take_lock: bool = True,
    ):
        self.url = url
        self.settings = settings
        self.timeout_s = float(timeout_s)
        self.max_line = max_line
        self.traffic_log = traffic_log
        self.name = name or url
        self._lock = threading.RLock()
        self._buf = bytearray()
        self._is_open = False
        #: this process owns the port while the link is open (``locks.PortLock``); only an
        #: emergency off past a holder that does not answer opens a port without it
        self.owner = PortLock(url) if take_lock else Unowned(url)
        if open_now:
            self.open()

    # -- what a subclass supplies --------------------------------------------------------------

    def _open_port(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _close_port(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _write_bytes(self, data: bytes) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _read_chunk(self, remaining_s: float, want: int | None = None) -> bytes:  # pragma: no cover
        """Whatever has arrived within ``remaining_s`` (b"" on none); ``want``: a binary block
        needs this many bytes more (a link may then read them without looking for line ends)."""
        raise NotImplementedError

    def _reset_input(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    # -- port life -----------------------------------------------------------------------------

    def open(self) -> None:
        """Take the port's lock (``PortInUse`` when another process has it), then open it."""
        first = not self.owner.held
        self.owner.acquire()
        try:
            self._open_port()
        except BaseException:
            if first:
                self.owner.release()
            raise
        self._is_open = True
        self._buf.clear()
        self._log("open", b"")

    def close(self) -> None:
        self._close()
        self.owner.release()

    def _close(self) -> None:
        if self._is_open:
            self._is_open = False
            try:
                self._close_port()
            except Exception:  # noqa: BLE001 - closing a dead port must not raise
                pass
            self._log("close", b"")

    @property
    def is_open(self) -> bool:
        return self._is_open

    def reconnect(self, attempts: int = 3, delay_s: float = 0.2) -> None:
        """Close and reopen the port, trying ``attempts`` times ``delay_s`` apart."""
        with self._lock:
            self._close()  # the port stays this process's while it reconnects
            last: Exception | None = None
            for i in range(attempts):
                try:
                    self.open()
                    return
                except LinkDropped as exc:
                    last = exc
                    if i + 1 < attempts:
                        time.sleep(delay_s)
            raise LinkDropped(f"{self.name}: reconnect failed after {attempts} attempts: {last}")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def exchange(self) -> threading.RLock:
        """The lock that keeps one command outstanding; hold it across a multi-line exchange."""
        return self._lock

    # -- bytes ---------------------------------------------------------------------------------

    def _need_open(self) -> None:
        if not self._is_open:
            raise LinkDropped(f"{self.name}: port is closed")

    def _log(self, direction: str, data: bytes) -> None:
        if self.traffic_log is not None:
            self.traffic_log.write(f"{time.monotonic():.6f} {self.name} {direction} {data!r}\n")
            self.traffic_log.flush()

    def write(self, data: bytes) -> None:
        with self._lock:
            self._need_open()
            self._log(">>", data)
            try:
                self._write_bytes(data)
            except LinkDropped:
                self.close()
                raise

    def _read_some(self, deadline: float, want: int | None = None) -> bytes:
        """What has arrived by ``deadline``. Past it, the port is still looked at once without
        waiting: a reader that a busy PC ran late finds the reply that came in time, instead of a
        timeout with the reply waiting in the port."""
        self._need_open()
        remaining = max(0.0, deadline - time.monotonic())
        try:
            chunk = self._read_chunk(remaining, want)
        except LinkDropped:
            self.close()
            raise
        if chunk:
            self._log("<<", chunk)
        return chunk

    def read_line(self, timeout_s: float | None = None) -> str:
        """The next line, without its terminator (CR LF, CR or LF)."""
        with self._lock:
            return self.read_line_unlocked(timeout_s)

    def read_line_unlocked(self, timeout_s: float | None = None) -> str:
        """``read_line`` for a helper thread reading on behalf of the thread that holds the
        exchange (a balance stream stamped on arrival); nobody else may read meanwhile."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while True:
            line = self._take_line()
            if line is not None:
                return line
            if len(self._buf) > self.max_line:
                junk = bytes(self._buf[:64])
                self._buf.clear()
                raise LinkGarbage(f"{self.name}: {self.max_line}+ bytes without a line end: {junk!r}...")
            chunk = self._read_some(deadline)
            if not chunk:
                if time.monotonic() >= deadline:
                    partial = bytes(self._buf)
                    self._buf.clear()
                    if partial:
                        raise LinkTimeout(f"{self.name}: line cut off after {partial!r} (no reply for {timeout:g} s)")
                    raise LinkTimeout(f"{self.name}: no reply within {timeout:g} s")
                continue
            self._buf += chunk

    def _take_line(self) -> str | None:
        """Split one line off the buffer. CR, LF and CR LF all end a line; a LF left over
        from a CR LF split across reads shows up as an empty line, which is skipped."""
        buf = self._buf
        while True:
            cut = next((i for i, b in enumerate(buf) if b in (0x0D, 0x0A)), None)
            if cut is None:
                return None
            raw = bytes(buf[:cut])
            end = cut + 1
            if buf[cut] == 0x0D and end < len(buf) and buf[end] == 0x0A:
                end += 1
            del buf[:end]
            if raw:
                return self._decode(raw)

    def _decode(self, raw: bytes) -> str:
        # Xon/Xoff bytes may show up in the data on a software-handshake link.
        raw = raw.replace(b"\x11", b"").replace(b"\x13", b"")
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError as exc:
            raise LinkGarbage(f"{self.name}: non-ASCII bytes {raw[:64]!r}") from exc
        if any(ord(c) < 0x20 and c != "\t" for c in text):
            raise LinkGarbage(f"{self.name}: control bytes in line {raw[:64]!r}")
        return text

    def read_exact(self, n: int, timeout_s: float | None = None) -> bytes:
        """Exactly ``n`` bytes (for binary block transfers)."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        with self._lock:
            while len(self._buf) < n:
                chunk = self._read_some(deadline, want=n - len(self._buf))
                if not chunk and time.monotonic() >= deadline:
                    got = len(self._buf)
                    self._buf.clear()
                    raise LinkTimeout(f"{self.name}: {got} of {n} bytes within {timeout:g} s")
                self._buf += chunk
            out = bytes(self._buf[:n])
            del self._buf[:n]
            return out

    def discard_input(self) -> None:
        """Drop whatever is buffered (stale replies before a fresh exchange)."""
        with self._lock:
            self._buf.clear()
            self._need_open()
            try:
                self._reset_input()
            except LinkDropped:
                self.close()
                raise

    # -- lines ---------------------------------------------------------------------------------

    def write_line(self, text: str) -> None:
        self.write(text.encode("ascii") + self.settings.eol.encode("ascii"))

    def write_line_now(self, text: str) -> None:
        """Send one line without waiting for the link's lock: the path a watchdog takes when the
        thread holding the link is stuck. The bytes go out between whatever else is on the
        wire; raises ``LinkError`` if the port is gone."""
        self._need_open()
        data = text.encode("ascii") + self.settings.eol.encode("ascii")
        self._log(">>!", data)
        self._write_bytes(data)

    def try_query(self, command: str, wait_s: float, timeout_s: float | None = None) -> str | None:
        """``query`` if the link's lock comes free within ``wait_s``; None when it does not."""
        if not self._lock.acquire(timeout=wait_s):
            return None
        try:
            return self.query(command, timeout_s)
        finally:
            self._lock.release()

    def query(self, command: str, timeout_s: float | None = None) -> str:
        """Send one command and return its one-line reply."""
        with self._lock:
            self.write_line(command)
            return self.read_line(timeout_s)


class Transport(LineTransport):
    """A link on ``serial.serial_for_url``: device paths, ``socket://HOST:PORT``."""

    _port: serial.SerialBase | None = None

    def _open_port(self) -> None:
        s = self.settings
        try:
            self._port = serial.serial_for_url(
                self.url,
                baudrate=s.baudrate,
                bytesize=s.bytesize,
                parity=_PARITIES[s.parity],
                stopbits=s.stopbits,
                xonxoff=s.xonxoff,
                rtscts=s.rtscts,
                timeout=self.timeout_s,
                write_timeout=self.timeout_s,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkDropped(f"{self.name}: cannot open: {exc}") from exc
        sock = getattr(self._port, "_socket", None)
        if sock is not None:  # socket://: no Nagle delay between a write and its SYST:ERR?
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            port.close()

    def _open_serial(self) -> serial.SerialBase:
        """The port; ``LinkDropped`` when a close (another thread's: an emergency off) took it."""
        port = self._port
        if port is None:
            raise LinkDropped(f"{self.name}: port is closed")
        return port

    def _write_bytes(self, data: bytes) -> None:
        port = self._open_serial()
        try:
            port.write(data)
            port.flush()
        except serial.SerialTimeoutException as exc:
            raise LinkTimeout(f"{self.name}: write timed out (handshake held?)") from exc
        except (serial.SerialException, OSError, _TermiosError) as exc:
            raise LinkDropped(f"{self.name}: write failed: {exc}") from exc

    def _read_chunk(self, remaining_s: float, want: int | None = None) -> bytes:
        port = self._open_serial()
        try:
            sock = getattr(port, "_socket", None)
            if sock is not None:
                # socket://: pyserial's in_waiting says only "something", so its reads come a
                # byte at a time; take whatever has arrived straight from the socket instead.
                ready, _, _ = select.select([sock], [], [], remaining_s)
                if not ready:
                    return b""
                chunk = sock.recv(65536)
                if not chunk:
                    raise serial.SerialException("socket disconnected")
                return chunk
            fd = getattr(port, "fd", None)
            if isinstance(fd, int):
                # a POSIX serial port: wait with select, not by setting the port's timeout (each
                # setting rewrites the port's termios, which a pty refuses at 7 bits or parity)
                ready, _, _ = select.select([fd], [], [], remaining_s)
                if not ready:
                    return b""
                return port.read(max(1, min(port.in_waiting, 65536)))
            port.timeout = remaining_s
            chunk = port.read(max(1, min(port.in_waiting, 65536)))
            if chunk and port.in_waiting:  # the rest of what arrived with the first byte
                chunk += port.read(min(port.in_waiting, 65536))
            return chunk
        except (serial.SerialException, OSError) as exc:
            raise LinkDropped(f"{self.name}: link dropped: {exc}") from exc

    def _reset_input(self) -> None:
        try:
            self._open_serial().reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise LinkDropped(f"{self.name}: link dropped: {exc}") from exc
