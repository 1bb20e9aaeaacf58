"""Serial line settings on an emulated balance's pty, as a UART would take them.

A real balance's interface is set (in its menu) to one baud rate, character format and
handshake; a host set otherwise gets nothing readable. ``LineSettings`` is what the emulated
balance is set to (``labflux emulate --balance-line 9600,8N1,xonxoff``); ``mismatch`` reads
the settings the client set on its end of the pty (termios) and says what a UART would do:

- another baud rate or number of stop bits: both directions garbled (framing errors: bytes,
  but not the ones sent);
- hardware handshake (RTS/CTS) on one side only: nothing passes (the side that waits for
  CTS never sends);
- XON/XOFF on one side only: passes (it matters only when a buffer fills).

What a Linux pty cannot show: the kernel keeps every pty at 8 data bits without parity
whatever the client asks, so a wrong number of data bits or parity is not seen here (on a
real line it garbles as a wrong baud rate does).
"""

from __future__ import annotations

import re
import termios
from dataclasses import dataclass

from labflux.errors import UserError

HANDSHAKES = ("none", "xonxoff", "rtscts")
_SPEEDS = {
    getattr(termios, f"B{b}"): b
    for b in (50, 75, 110, 134, 150, 200, 300, 600, 1200, 1800, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400)
}


@dataclass(frozen=True)
class LineSettings:
    baudrate: int = 9600
    bytesize: int = 8
    parity: str = "N"
    stopbits: int = 1
    handshake: str = "none"

    @classmethod
    def parse(cls, text: str) -> LineSettings:
        """``9600,8N1`` or ``1200,7O1,rtscts`` (handshake: none, xonxoff or rtscts)."""
        m = re.fullmatch(r"\s*(\d+)\s*,\s*([78])([NEO])([12])\s*(?:,\s*(none|xonxoff|rtscts)\s*)?", text, re.I)
        if not m or int(m.group(1)) not in _SPEEDS.values():
            raise UserError(
                f"line settings {text!r}: write BAUD,8N1[,HANDSHAKE] (e.g. 9600,8N1,xonxoff or "
                f"1200,7O1,rtscts), baud one of {', '.join(str(b) for b in sorted(_SPEEDS.values()))}"
            )
        return cls(
            int(m.group(1)), int(m.group(2)), m.group(3).upper(), int(m.group(4)), (m.group(5) or "none").lower()
        )

    def text(self) -> str:
        return f"{self.baudrate},{self.bytesize}{self.parity}{self.stopbits},{self.handshake}"

    def rig_toml(self) -> list[str]:
        """The ``[balance]`` keys that set a host's port to these settings."""
        return [
            f"baudrate = {self.baudrate}",
            f"bytesize = {self.bytesize}",
            f'parity = "{self.parity}"',
            f"stopbits = {self.stopbits}",
            f"xonxoff = {str(self.handshake == 'xonxoff').lower()}",
            f"rtscts = {str(self.handshake == 'rtscts').lower()}",
        ]


#: What the emulator leaves the pty's settings at once it has read the client's: 50 baud, no
#: handshake. A Linux pty refuses (EINVAL) a client's settings that change nothing it can keep
#: (7 data bits or parity at the speed already set: it keeps only 8N1), so a client reopening
#: at the speed the last one left would fail to open; from this one every real setting differs.
PARKED = (50, 1, False)


def park(fd: int) -> None:
    """Leave the pty ``fd`` at ``PARKED`` (see there)."""
    try:
        attrs = termios.tcgetattr(fd)
        attrs[4] = attrs[5] = termios.B50
        attrs[2] &= ~(termios.CRTSCTS | termios.CSTOPB)
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except (termios.error, OSError):
        pass


class ClientSettings:
    """The settings the client last set on a pty, read and the pty parked again (``PARKED``)."""

    def __init__(self, fd: int):
        self.fd = fd
        self.seen: tuple[int | None, int, bool] | None = None
        park(fd)

    def now(self) -> tuple[int | None, int, bool] | None:
        try:
            found = client_settings(self.fd)
        except (termios.error, OSError):
            return self.seen
        if found != PARKED:
            self.seen = found
            park(self.fd)
        return self.seen


def client_settings(fd: int) -> tuple[int | None, int, bool]:
    """(baud rate, stop bits, RTS/CTS) the client set on the pty ``fd`` (what a pty keeps)."""
    attrs = termios.tcgetattr(fd)
    cflag = attrs[2]
    return _SPEEDS.get(attrs[4]), (2 if cflag & termios.CSTOPB else 1), bool(cflag & termios.CRTSCTS)


def mismatch(settings: LineSettings, client: tuple[int | None, int, bool] | None) -> str | None:
    """None when the client's settings (``ClientSettings.now``) match ``settings`` as far as a
    UART cares; "garbled" (baud rate or stop bits differ), or "silent" (hardware handshake
    on one side only)."""
    if client is None:
        return None
    baud, stop, rtscts = client
    if rtscts != (settings.handshake == "rtscts"):
        return "silent"
    if baud != settings.baudrate or stop != settings.stopbits:
        return "garbled"
    return None
