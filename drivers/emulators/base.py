"""Serving an emulated device on a pty pair or a loopback TCP socket.

A device implements ``handle(line) -> bytes`` (the framed reply, possibly empty),
optionally ``tick() -> bytes`` with ``next_tick_s()`` for unsolicited output (MT-SICS SIR).
The server thread owns the I/O; faults (``silent``, ``garble_lines``, ``drop``) apply to
every device.
"""

from __future__ import annotations

import os
import pty
import random
import select
import socket
import threading
import tty


class Faults:
    """Fault injection shared by an emulator and its server (thread-safe enough: flags)."""

    def __init__(self, seed: int = 0):
        self.silent = False  #: swallow commands, answer nothing
        self.garble_lines = 0  #: garble this many of the next replies
        self.truncate_lines = 0  #: send only the first half (no line end) of the next replies
        self.rng = random.Random(seed)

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

    def handle(self, line: bytes) -> bytes:  # pragma: no cover - interface
        raise NotImplementedError

    def next_tick_s(self) -> float | None:
        """Real seconds until ``tick`` has output, or None."""
        return None

    def tick(self) -> bytes:
        return b""

    def on_disconnect(self) -> None:
        """The client went away (stop streaming)."""


def _split_lines(buf: bytearray) -> list[bytes]:
    out = []
    while True:
        cut = next((i for i, b in enumerate(buf) if b in (0x0D, 0x0A)), None)
        if cut is None:
            return out
        raw = bytes(buf[:cut])
        del buf[: cut + 1]
        if raw:
            out.append(raw)


class _Server:
    def __init__(self, device: Device):
        self.device = device
        self._stop = threading.Event()
        self._drop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"emulator-{type(device).__name__}", daemon=True)
        self._wake_r, self._wake_w = os.pipe()

    def start(self):
        self._thread.start()
        return self

    def drop(self) -> None:
        """Drop the connection (pty: close the master; socket: close the client)."""
        self._drop.set()
        os.write(self._wake_w, b"x")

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
            if self._wake_r in r:
                os.read(self._wake_r, 64)
            if fileno in r:
                try:
                    data = read()
                except OSError:
                    data = b""
                if not data:
                    return "eof"
                buf += data
                for line in _split_lines(buf):
                    if dev.faults.silent:
                        continue
                    reply = dev.faults.mangle(dev.handle(line))
                    if reply:
                        try:
                            write(reply)
                        except OSError:
                            return "eof"
            tick_in = dev.next_tick_s()
            if tick_in is not None and tick_in <= 0:
                out = dev.tick()
                if out and not dev.faults.silent:
                    try:
                        write(dev.faults.mangle(out))
                    except OSError:
                        return "eof"
        return "stop"


class PtyServer(_Server):
    """The device on a pty pair; the driver opens ``url`` (the slave's path).

    A drop closes the master for good (the slave then errors): a pty cannot be reconnected,
    use ``TcpServer`` to test reconnects.
    """

    def __init__(self, device: Device):
        super().__init__(device)
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.url = os.ttyname(self.slave)
        self._closed = False

    def _run(self):
        m = self.master

        def write(data: bytes):
            view = memoryview(data)
            while view:
                n = os.write(m, view)
                view = view[n:]

        self._serve_fd(lambda: os.read(m, 4096), write, m)
        self.device.on_disconnect()
        self._close_fds()

    def _close_fds(self):
        if not self._closed:
            self._closed = True
            for fd in (self.master, self.slave):
                try:
                    os.close(fd)
                except OSError:
                    pass

    def close(self):
        super().close()
        self._close_fds()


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
                r, _, _ = select.select([self.listener, self._wake_r], [], [], 0.5)
                if self._wake_r in r:
                    os.read(self._wake_r, 64)
                    self._drop.clear()  # nothing connected to drop
                if self.listener not in r:
                    continue
                conn, _ = self.listener.accept()
                self.connections += 1
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                try:
                    self._serve_fd(lambda: conn.recv(65536), conn.sendall, conn.fileno())
                finally:
                    self.device.on_disconnect()
                    try:
                        conn.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
                    conn.close()
        finally:
            self.listener.close()
