"""The link for a port string: ``open_transport`` picks a VISA resource (``TCPIP0::HOST::5025::SOCKET``,
``TCPIP0::HOST::INSTR``, ``USB0::...::INSTR``, ``ASRL/dev/ttyUSB0::INSTR``, ``GPIB0::N::INSTR``)
to PyVISA (``labflux.drivers.visa``) and anything else to pyserial (``labflux.drivers.link``).

The factory sits above both implementations, which know only their interface
(``LineTransport``, in ``labflux.drivers.link``; labflux's own drivers import it there). The
links' names are here too, so the commands, a lab's plug-in or a script import every link from
one module.
"""

from __future__ import annotations

import re

from labflux.drivers.link import LineTransport, SerialSettings, Transport
from labflux.drivers.visa import VisaTransport

__all__ = ["LineTransport", "SerialSettings", "Transport", "VisaTransport", "is_visa_resource", "open_transport"]

#: The interface types of a VISA resource string (``TCPIP0::...``, ``ASRL/dev/x::INSTR``).
_VISA_RESOURCE = re.compile(r"^(TCPIP|USB|GPIB|ASRL|VXI|PXI|VICP)[^:]*::.+", re.IGNORECASE)


def is_visa_resource(port: str) -> bool:
    """Whether ``port`` is a VISA resource string rather than a pyserial path or URL."""
    return bool(_VISA_RESOURCE.match(port.strip()))


def open_transport(url: str, settings: SerialSettings = SerialSettings(), **kw) -> LineTransport:
    """The link for a port string: a VISA resource through PyVISA, anything else through
    pyserial. Same arguments as ``Transport``."""
    if is_visa_resource(url):
        return VisaTransport(url, settings, **kw)
    return Transport(url, settings, **kw)
