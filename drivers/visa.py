"""A ``LineTransport`` on PyVISA, for ports written as VISA resource strings.

``TCPIP0::HOST::PORT::SOCKET`` (a raw socket), ``TCPIP0::HOST::INSTR`` (VXI-11),
``TCPIP0::HOST::hislip0::INSTR``, ``USB0::VID::PID::SERIAL::INSTR`` (USB-TMC),
``ASRL/dev/ttyUSB0::INSTR`` or ``ASRL1::INSTR`` (serial, with the rig file's line settings),
``GPIB0::N::INSTR``. PyVISA picks its backend: the pure-Python pyvisa-py (``@py``) unless a
vendor VISA library is installed and ``LABFLUX_VISA_LIBRARY`` names it.

Reads end at the reply's line end (the VISA termination character, LF or CR as the line
settings say) or whatever has arrived; the lines, blocks, lock and traffic log are
``LineTransport``'s, so a driver cannot tell this link from a pyserial one. pyvisa-py reports a
peer that closed a raw socket as silence: that reads as ``LinkTimeout``, not ``LinkDropped``.
"""

from __future__ import annotations

import os
import socket
import warnings
from typing import TYPE_CHECKING, cast

from labflux.drivers.errors import LinkDropped, LinkTimeout
from labflux.drivers.link import LineTransport
from labflux.errors import UserError

if TYPE_CHECKING:  # PyVISA is the visa extra: imported where a VISA link is opened
    from pyvisa.resources import MessageBasedResource, SerialInstrument

#: What to install when a VISA resource string is given and PyVISA is missing.
INSTALL_HINT = "pip install 'labflux[visa]' (PyVISA and its pure-Python backend pyvisa-py)"

_managers: dict[str, object] = {}
#: the time a serial read is given for bytes that have already arrived (ms): the count ends it
_READ_WAITING_MS = 1000


def resource_manager():
    """The process's PyVISA resource manager (one per backend library), or a ``UserError``
    saying what to install."""
    try:
        import pyvisa  # optional (labflux[visa]): loaded by the first VISA link, never for a pyserial one
    except ImportError:
        raise UserError(f"VISA resource strings need PyVISA: {INSTALL_HINT}") from None
    library = os.environ.get("LABFLUX_VISA_LIBRARY", "@py")
    if library not in _managers:
        try:
            _managers[library] = pyvisa.ResourceManager(library)
        except (OSError, ValueError, pyvisa.Error) as exc:
            hint = INSTALL_HINT if library == "@py" else f"check LABFLUX_VISA_LIBRARY={library!r}"
            raise UserError(f"cannot start the VISA library {library}: {exc}; {hint}") from None
    return _managers[library]


try:  # a serial port that refuses its line settings (a pty refuses 7 data bits or parity)
    import termios

    _TERMIOS_ERRORS: tuple[type[BaseException], ...] = (termios.error,)
except ImportError:  # pragma: no cover - Windows
    _TERMIOS_ERRORS = ()


class VisaTransport(LineTransport):
    """A link to a VISA resource (see the module's docstring)."""

    _res: MessageBasedResource | None = None
    #: a serial (ASRL) resource: read for the bytes it has (``_read_chunk``)
    _serial = False

    def _open_port(self) -> None:
        rm = resource_manager()  # first: a missing PyVISA is one line saying what to install
        import pyvisa  # optional (labflux[visa]), as in resource_manager
        from pyvisa import constants  # optional, as above

        s = self.settings
        term = "\r" if s.line_end == "CR" else "\n"
        try:
            res = rm.open_resource(self.url, open_timeout=int(self.timeout_s * 1000))
        except (pyvisa.Error, OSError, ValueError) as exc:
            raise LinkDropped(f"{self.name}: cannot open: {_one_line(exc)}") from exc
        try:
            res.read_termination = None  # raw bytes: LineTransport splits the lines
            res.write_termination = ""
            res.set_visa_attribute(constants.VI_ATTR_TERMCHAR, ord(term))
            res.set_visa_attribute(constants.VI_ATTR_TERMCHAR_EN, constants.VI_TRUE)
            if self.url.upper().endswith("::SOCKET"):
                _no_nagle(res)
            self._serial = self.url.upper().startswith("ASRL")
            if self._serial:
                res.baud_rate = s.baudrate
                res.data_bits = s.bytesize
                res.parity = {
                    "N": constants.Parity.none,
                    "E": constants.Parity.even,
                    "O": constants.Parity.odd,
                    "M": constants.Parity.mark,
                    "S": constants.Parity.space,
                }[s.parity]
                res.stop_bits = {
                    1: constants.StopBits.one,
                    1.5: constants.StopBits.one_and_a_half,
                    2: constants.StopBits.two,
                }[s.stopbits]
                flow = constants.ControlFlow.none
                if s.xonxoff:
                    flow |= constants.ControlFlow.xon_xoff
                if s.rtscts:
                    flow |= constants.ControlFlow.rts_cts
                res.flow_control = flow
                res.end_input = constants.SerialTermination.termination_char
        except (pyvisa.Error, OSError, ValueError, AttributeError) + _TERMIOS_ERRORS as exc:
            res.close()
            raise LinkDropped(f"{self.name}: cannot set up the resource: {_one_line(exc)}") from exc
        self._res = res

    def _close_port(self) -> None:
        res, self._res = self._res, None
        if res is not None:
            res.close()

    def _open_resource(self) -> MessageBasedResource:
        """The resource; ``LinkDropped`` when a close (another thread's: an emergency off) took it."""
        res = self._res
        if res is None:
            raise LinkDropped(f"{self.name}: port is closed")
        return res

    def _write_bytes(self, data: bytes) -> None:
        import pyvisa  # optional (labflux[visa]), as in resource_manager

        res = self._open_resource()
        try:
            res.timeout = max(1, int(self.timeout_s * 1000))
            res.write_raw(data)
        except pyvisa.VisaIOError as exc:
            if exc.error_code == pyvisa.constants.StatusCode.error_timeout:
                raise LinkTimeout(f"{self.name}: write timed out (handshake held?)") from exc
            raise LinkDropped(f"{self.name}: write failed: {_one_line(exc)}") from exc
        except (pyvisa.Error, OSError) as exc:
            raise LinkDropped(f"{self.name}: write failed: {_one_line(exc)}") from exc

    def _read_chunk(self, remaining_s: float, want: int | None = None) -> bytes:
        import pyvisa  # optional (labflux[visa]), as in resource_manager
        from pyvisa import constants  # optional, as above

        res = self._open_resource()
        try:
            res.timeout = max(1, int(remaining_s * 1000))
            if want is None:
                count = 65536
                if self._serial:
                    # pyvisa-py reads a serial port a byte at a time and gives no bytes with a
                    # timeout: a line already waiting, read past a short deadline by a thread a
                    # busy PC held up, was thrown away (and the next read began mid-line: 6 to
                    # 17 of 36-48 lines lost or merged in a rehearsal at x 25-50). So what has
                    # arrived is read with time enough to take it (the count ends the read, not
                    # the clock), and else one byte, which a timeout cannot leave half read.
                    count = int(cast("SerialInstrument", res).bytes_in_buffer)
                    if count > 0:
                        res.timeout = max(res.timeout, _READ_WAITING_MS)
                    count = max(1, count)
                with warnings.catch_warnings():  # "max count read" is what that read wants
                    warnings.simplefilter("ignore", pyvisa.VisaIOWarning)
                    data, _status = res.visalib.read(res.session, count)
                return bytes(data)
            # a binary block: its bytes may hold line ends, so read them without the termchar
            res.set_visa_attribute(constants.ResourceAttribute.termchar_enabled, constants.VI_FALSE)
            try:
                with warnings.catch_warnings():  # "max count read" is what a block read wants
                    warnings.simplefilter("ignore", pyvisa.VisaIOWarning)
                    data, _status = res.visalib.read(res.session, want)
            finally:
                res.set_visa_attribute(constants.ResourceAttribute.termchar_enabled, constants.VI_TRUE)
            return bytes(data)
        except pyvisa.VisaIOError as exc:
            if exc.error_code == constants.StatusCode.error_timeout:
                return b""
            raise LinkDropped(f"{self.name}: link dropped: {_one_line(exc)}") from exc
        except (pyvisa.Error, OSError) as exc:
            raise LinkDropped(f"{self.name}: link dropped: {_one_line(exc)}") from exc

    def _reset_input(self) -> None:
        import pyvisa  # optional (labflux[visa]), as in resource_manager
        from pyvisa import constants  # optional, as above

        res = self._open_resource()
        try:
            res.flush(constants.BufferOperation.discard_read_buffer_no_io)
        except (pyvisa.Error, NotImplementedError, ValueError):
            pass  # not every session has a buffer to discard; LineTransport's own is cleared
        except OSError as exc:
            raise LinkDropped(f"{self.name}: link dropped: {_one_line(exc)}") from exc


def _no_nagle(res) -> None:
    """No Nagle delay between a write and its ``SYST:ERR?`` (40 ms an exchange otherwise).
    pyvisa-py 0.8 refuses ``VI_ATTR_TCPIP_NODELAY`` on a SOCKET session although it has the
    setter, so the option goes on its socket when the attribute is refused."""
    from pyvisa import constants  # optional (labflux[visa]), as in resource_manager

    try:
        res.set_visa_attribute(constants.VI_ATTR_TCPIP_NODELAY, constants.VI_TRUE)
        return
    except Exception:  # noqa: BLE001 - pyvisa-py raises its own UnknownAttribute
        pass
    sock = getattr(getattr(res.visalib, "sessions", {}).get(res.session), "interface", None)
    if isinstance(sock, socket.socket):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
