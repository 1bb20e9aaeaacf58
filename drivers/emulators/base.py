"""Serving an emulated device on a pty pair or a loopback TCP socket.

A device implements ``handle(line) -> bytes`` (the framed reply, possibly empty),
optionally ``tick() -> bytes`` with ``next_tick_s()`` for unsolicited output (MT-SICS SIR),
``tick_due_s`` the world time that output was due. A pty's server keeps which of those lines its
client has not read yet (``unread``, an ``unread.UnreadLines``: a governed world waits for them).
The server thread owns the I/O; faults (``silent``, ``garble_lines``, ``drop``) apply to
every device, and ``burst`` (bytes sent once, unasked: noise on the line). A server's
``drop(down_s)`` takes the port away for ``down_s`` real seconds (a socket refuses its
clients meanwhile; a pty behind a ``link_path`` comes back on a fresh pty the link then
points at).
"""

from __future__ import annotations

import os
import pty
import random
import select
import socket
import threading
import time
import tty

from labflux.drivers.emulators.uart import ClientSettings, mismatch
from labflux.drivers.emulators.unread import UnreadLines


class Faults:
    """Fault injection shared by an emulator and its server (thread-safe enough: flags)."""

    def __init__(self, seed: int = 0):
        self.silent = False  #: swallow commands, answer nothing
        self.garble_lines = 0  #: garble this many of the next replies
        self.truncate_lines = 0  #: send only the first half (no line end) of the next replies
        self.burst = b""  #: bytes the server sends once, unasked (a burst of noise on the line)
        self.rng = random.Random(seed)

    def garbage(self, n_bytes: int) -> bytes:
        """``n_bytes`` of line noise (high bytes, no line end)."""
        return bytes(self.rng.choice(range(0x80, 0x100)) for _ in range(n_bytes))

    def take_burst(self) -> bytes:
        data, self.burst = self.burst, b""
        return data

    def mangle(self, data: bytes) -> bytes:
        if not data:
            return data
        if self.garble_lines > 0:
            self.garble_lines -= 1
            n = max(4, len(data))
            return bytes(self.rng.choice(range(0x80, 0x100)) for _ in range(n)) + b"\r\n"
        if self.truncate_lines > 0:
            self.truncate_lines -= 1
            return data[: max(1, len(data) // 2)].rstrip(b"\r\n")
        return data


class Device:
    """What a server needs from an emulated instrument."""

    faults: Faults
    #: the world time (rig s) the last ``tick``'s output was due; None: the device does not say
    tick_due_s: float | None = None

    def handle(self, line: bytes) -> bytes:  # pragma: no cover - interface
        raise NotImplementedError

    def command_ends(self, buf: bytearray) -> list[bytes]:
        """The whole commands at the front of ``buf``, taken out of it (what is left waits for
        more bytes). Line-framed protocols: one a line (CR or LF ends it); a protocol whose
        commands end otherwise (SBI's ESC commands) overrides this."""
        return _split_lines(buf)

    def next_tick_s(self) -> float | None:
        """Real seconds until ``tick`` has output, or None."""
        return None

    def tick(self) -> bytes:
        return b""

    def on_disconnect(self) -> None:
        """The client went away (stop streaming)."""


def _split_lines(buf: bytearray) -> list[bytes]:
    out: list[bytes] = []
    while True:
        cut = next((i for i, b in enumerate(buf) if b in (0x0D, 0x0A)), None)
        if cut is None:
            return out
        raw = bytes(buf[:cut])
        del buf[: cut + 1]
        if raw:
            out.append(raw)


class _Server:
    url: str  #: where a driver connects (the subclass's port)

    def __init__(self, device: Device):
        self.device = device
        self._stop = threading.Event()
        self._drop = threading.Event()
        self._down_until = 0.0  #: time.monotonic() before which the port stays away
        self._thread = threading.Thread(target=self._run, name=f"emulator-{type(device).__name__}", daemon=True)
        self._wake_r, self._wake_w = os.pipe()

    def _run(self) -> None:  # pragma: no cover - interface
        """Serve the device until stopped (the subclass's port)."""
        raise NotImplementedError

    def start(self):
        self._thread.start()
        return self

    def drop(self, down_s: float = 0.0) -> None:
        """Drop the connection (pty: close the master; socket: close the client), and keep
        the port away for ``down_s`` real seconds."""
        self._down_until = time.monotonic() + max(0.0, down_s)
        self._drop.set()
        os.write(self._wake_w, b"x")

    def come_back(self) -> None:
        """End a drop now: the port answers again (its device kept its state meanwhile)."""
        self._down_until = 0.0
        self.wake()

    def wake(self) -> None:
        """Make the server look at its device's faults now (a burst to send)."""
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    @property
    def down(self) -> bool:
        return time.monotonic() < self._down_until

    def _wait_up(self) -> None:
        while self.down and not self._stop.is_set():
            self._stop.wait(min(0.05, max(0.0, self._down_until - time.monotonic())))

    def close(self) -> None:
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def idle(self) -> None:
        """Called every turn of the serving loop (a pty reads its client's settings)."""

    def line_in(self, data: bytes) -> bytes:
        """What the device receives of ``data`` (a serial line's settings: ``PtyServer``)."""
        return data

    def line_out(self, data: bytes) -> bytes:
        """What the client receives of the device's ``data``."""
        return data

    def sent(self, n_bytes: int, due_s: float | None) -> None:
        """``n_bytes`` were written to the client: the device's tick due at world time ``due_s``,
        or (None) a reply or noise (a pty keeps which lines are not read yet: ``PtyServer``)."""

    def _serve_fd(self, read, write, fileno) -> str:
        """Serve one connection until it closes, a drop or a stop. Returns why it ended."""
        buf = bytearray()
        dev = self.device
        while not self._stop.is_set():
            if self._drop.is_set():
                self._drop.clear()
                return "drop"
            tick_in = dev.next_tick_s()
            timeout = 0.5 if tick_in is None else max(0.0, min(tick_in, 0.5))
            r, _, _ = select.select([fileno, self._wake_r], [], [], timeout)
            self.idle()
            if self._wake_r in r:
                os.read(self._wake_r, 64)
            burst = dev.faults.take_burst()
            if burst:
                try:
                    write(burst)
                except OSError:
                    return "eof"
                self.sent(len(burst), None)
            if fileno in r:
                try:
                    data = read()
                except OSError:
                    data = b""
                if not data:
                    return "eof"
                buf += self.line_in(data)
                if len(buf) > 4096:  # noise with no command end in it
                    buf.clear()
                for line in dev.command_ends(buf):
                    if dev.faults.silent:
                        continue
                    reply = self.line_out(dev.faults.mangle(dev.handle(line)))
                    if reply:
                        try:
                            write(reply)
                        except OSError:
                            return "eof"
                        self.sent(len(reply), None)
            tick_in = dev.next_tick_s()
            if tick_in is not None and tick_in <= 0:
                out = self.line_out(dev.tick())
                if out and not dev.faults.silent:
                    out = dev.faults.mangle(out)
                    try:
                        write(out)
                    except OSError:
                        return "eof"
                    self.sent(len(out), dev.tick_due_s)
        return "stop"


class PtyServer(_Server):
    """The device on a pty pair; the driver opens ``url`` (the slave's path).

    A drop closes the master (the slave then errors). Without ``link_path`` that is for good;
    with it, ``url`` is that path, a symbolic link to the pty's slave, and after the drop's
    down time the device comes back on a fresh pty the link is pointed at (a USB serial
    adapter unplugged and plugged in again), so a driver can reconnect.
    """

    def __init__(self, device: Device, link_path: str | os.PathLike | None = None, line=None):
        super().__init__(device)
        #: the serial line settings the device is set to (``uart.LineSettings``), or None: any
        self.line = line
        self.link_path = os.fspath(link_path) if link_path is not None else None
        #: the device's stream lines written to the pty and not read yet by its client
        self.unread = UnreadLines()
        self._closed = True
        self._open_pty()
        self.url = self.link_path or os.ttyname(self.slave)

    def _open_pty(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self._client = ClientSettings(self.slave)
        self.unread.attach(self.slave)
        self._closed = False
        if self.link_path is not None:
            tmp = self.link_path + ".new"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(os.ttyname(self.slave), tmp)
            os.replace(tmp, self.link_path)

    def _line_state(self) -> str | None:
        if self._closed:
            return None
        client = self._client.now()  # read (and the pty parked) whether or not line settings are checked
        return None if self.line is None else mismatch(self.line, client)

    def idle(self) -> None:
        self._line_state()

    def sent(self, n_bytes: int, due_s: float | None) -> None:
        self.unread.wrote(n_bytes, due_s)

    def line_in(self, data: bytes) -> bytes:
        state = self._line_state()
        if state == "silent":
            return b""
        return self.device.faults.garbage(len(data)) if state == "garbled" else data

    def line_out(self, data: bytes) -> bytes:
        state = self._line_state() if data else None
        if state == "silent":
            return b""
        return self.device.faults.garbage(len(data)) if state == "garbled" else data

    def _run(self):
        while True:
            m = self.master

            def write(data: bytes, m=m):
                view = memoryview(data)
                while view:
                    n = os.write(m, view)
                    view = view[n:]

            why = self._serve_fd(lambda: os.read(m, 4096), write, m)  # noqa: B023 - served within this iteration
            self.device.on_disconnect()
            self._close_fds()
            if why != "drop" or self.link_path is None:
                return
            try:
                os.unlink(self.link_path)  # the port is gone while it is down
            except OSError:
                pass
            self._wait_up()
            if self._stop.is_set():
                return
            self._open_pty()

    def _close_fds(self):
        if not self._closed:
            self._closed = True
            self.unread.detach()  # before the fds close: nobody asks a closed (or reused) fd
            for fd in (self.master, self.slave):
                try:
                    os.close(fd)
                except OSError:
                    pass

    def close(self):
        super().close()
        self._close_fds()
        if self.link_path is not None and os.path.islink(self.link_path):
            os.unlink(self.link_path)


class TcpServer(_Server):
    """The device on ``socket://127.0.0.1:<port>``, one client at a time; a dropped client
    may connect again."""

    def __init__(self, device: Device, port: int = 0):
        super().__init__(device)
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", port))
        self.listener.listen(1)
        self.port = self.listener.getsockname()[1]
        self.url = f"socket://127.0.0.1:{self.port}"
        self.connections = 0

    def _run(self):
        try:
            while not self._stop.is_set():
                waits: list[socket.socket | int] = [self.listener, self._wake_r]
                r, _, _ = select.select(waits, [], [], 0.5)
                if self._wake_r in r:
                    os.read(self._wake_r, 64)
                    self._drop.clear()  # nothing connected to drop
                if self.listener not in r:
                    continue
                conn, _ = self.listener.accept()
                if self.down:  # the instrument is away: the connection closes at once
                    conn.close()
                    continue
                self.connections += 1
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                try:
                    self._serve_fd(lambda: conn.recv(65536), conn.sendall, conn.fileno())  # noqa: B023 - served here
                finally:
                    self.device.on_disconnect()
                    try:
                        conn.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
                    conn.close()
        finally:
            self.listener.close()
