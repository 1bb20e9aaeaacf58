"""What every ``labflux instrument`` command shares: the link to one instrument, from
``--port`` or from the rig file's section (``--rig``), and instrument problems as one line.

With ``--rig`` a section's port, serial settings, timeout and driver are the rig file's; an
option given on the command line overrides that one setting. Without it, ``--port`` and the
options are all there is, with the rig file's defaults (one set of defaults, not two).
"""

from __future__ import annotations

import argparse
import math

from pydantic import BaseModel

from labflux.backends import hardware_config as H
from labflux.backends.hardware_config import load_hardware_config
from labflux.drivers.errors import DriverError
from labflux.drivers.scpi import parse_idn
from labflux.drivers.transport import open_transport
from labflux.errors import UserError
from labflux.tomlfile import validate_model

SERIAL_OPTIONS = ("baudrate", "bytesize", "parity", "stopbits", "xonxoff", "rtscts", "line_end", "timeout_s")


def serial_args(p: argparse.ArgumentParser, timeout: float | None = None) -> None:
    p.add_argument(
        "--port",
        metavar="URL",
        help="device path, URL (socket://HOST:PORT) or VISA resource (TCPIP0::HOST::5025::SOCKET, "
        "USB0::...::INSTR); default: the rig file's (instrument --rig RIG.toml)",
    )
    p.add_argument("--baudrate", type=int)
    p.add_argument("--bytesize", type=int, choices=[7, 8])
    p.add_argument("--parity", choices=["N", "E", "O"])
    p.add_argument("--stopbits", type=int, choices=[1, 2])
    p.add_argument(
        "--xonxoff", action="store_true", default=None, help="software handshake (Mettler Excellence default)"
    )
    p.add_argument("--rtscts", action="store_true", default=None, help="hardware handshake")
    p.add_argument("--line-end", choices=["CRLF", "CR", "LF"])
    p.add_argument("--timeout-s", type=float, help=f"reply timeout (default: the rig file's, or {timeout or 1.0:g} s)")
    p.set_defaults(default_timeout_s=timeout)


def driver_arg(p: argparse.ArgumentParser, kind: str, default: str) -> None:
    p.add_argument(
        "--driver",
        metavar="NAME",
        help=f"the {kind}'s driver (default: the rig file's, or {default}; `labflux instrument drivers`)",
    )
    p.set_defaults(default_driver=default)


def load_rig(args):
    """The rig file of ``instrument --rig``, or None."""
    if not getattr(args, "rig", None):
        return None

    return load_hardware_config(args.rig)


def section(args, kind: str):
    """The rig-file section for ``kind`` ("balance", "generator", "digitizer") with the
    command line's options over it; ``UserError`` when there is neither ``--port`` nor ``--rig``."""
    models: dict[str, type[BaseModel]] = {
        "balance": H.HardwareBalance,
        "generator": H.GeneratorConfig,
        "digitizer": H.DigitizerConfig,
    }
    model = models[kind]
    rig = load_rig(args)
    given = {k: getattr(args, k) for k in SERIAL_OPTIONS if getattr(args, k, None) is not None}
    if getattr(args, "port", None):
        given["port"] = args.port
    if getattr(args, "driver", None):
        given["driver"] = args.driver
    if rig is not None:
        base = getattr(rig, kind).model_dump()
        where = f"{args.rig} [{kind}] with the command line's options"
    else:
        if "port" not in given:
            raise UserError(f"give --port URL, or the rig file: labflux instrument --rig RIG.toml {kind} ...")
        base = {"driver": getattr(args, "default_driver", None)} if getattr(args, "default_driver", None) else {}
        if getattr(args, "default_timeout_s", None) is not None:
            base["timeout_s"] = args.default_timeout_s
        where = "the command line"
    if "timeout_s" in given and not (math.isfinite(given["timeout_s"]) and 0 < given["timeout_s"] <= 60):
        raise UserError(f"--timeout-s must be in (0, 60] s (got {given['timeout_s']:g})")
    return validate_model({**base, **given}, model, where)


def first_line(exc) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def open_link(sec):
    """The transport to the section's port (a port that cannot be opened: one line)."""
    try:
        return open_transport(sec.port, sec.settings(), timeout_s=sec.timeout_s)
    except DriverError as exc:
        raise UserError(f"{sec.port}: {first_line(exc).replace(sec.port + ': ', '')}") from None


def scpi_identity(transport) -> str | None:
    """What an instrument that ignored a balance's command says to ``*IDN?`` (None if nothing)."""
    try:
        transport.discard_input()
        ident = parse_idn(transport.query("*IDN?"))
        transport.query("SYST:ERR?")
        return f"{ident.manufacturer} {ident.model}"
    except DriverError:
        return None
