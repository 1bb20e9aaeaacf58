"""Instrument drivers by name: the built-in ones, and any package's through the entry-point
group ``labflux.drivers``.

A driver family is one module and one registration. The module defines a ``DriverInfo`` (with
its probe and the texts a person is told about its errors); a package, labflux itself
included, registers it in its ``pyproject.toml`` (labflux's own entry points are its built-in
drivers: one list)::

    [project.entry-points."labflux.drivers"]
    mybalance = "mylab.balance:DRIVER"

and a rig file picks it by name (``[balance] driver = "mybalance"``), with the driver's own
settings in ``[balance.options]``. ``labflux instrument drivers`` lists what is installed.

``open(transport, section, clock)`` gets the open link, the rig file's section (its fields
as attributes: ``rate_hz``, ``capacity_g``, ``options`` ...) and the rig clock, and returns:

- balance: the ``labflux.hal.Balance`` role (``rate_hz``, ``read``, ``tare``, ``stream``)
  plus ``identify()``, ``identity`` (a dataclass, or None) and ``transport``;
- digitizer: ``configure(sample_rate_hz, points)``, ``acquire(channels) -> Acquisition``
  (``labflux.drivers.digitizer``), ``identify()``, ``identity``, ``transport``;
- generator: what ``labflux.drivers.generator.ScpiGenerator`` offers the Γ loop.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from labflux.drivers.errors import LinkGarbage, LinkTimeout, ProtocolError, WrongInstrument
from labflux.errors import UserError

GROUP = "labflux.drivers"
KINDS = ("balance", "generator", "digitizer")


@dataclass(frozen=True)
class DriverInfo:
    kind: str  #: "balance", "generator" or "digitizer"
    name: str  #: what the rig file's ``driver =`` says
    open: Callable[..., Any]  #: (transport, section, clock) -> the driver
    description: str = ""
    #: what it talks to, for sentences: "an MT-SICS balance"
    instrument: str = ""
    #: ``probe(transport) -> str``: what answers on a bare port, in one line, when it is this
    #: kind of instrument; a ``DriverError`` otherwise. ``labflux instrument probe`` tries the
    #: installed drivers' probes in turn (balances first: each is harmless to the others).
    probe: Callable[[Any], str] | None = None
    #: what ``probe`` sends, for "nothing answers (no reply to ...)": "MT-SICS I2"
    probe_sends: str = ""
    #: (error class, what a person is told) for the driver's own errors, most specific first
    errors: tuple[tuple[type, str], ...] = ()

    def error_text(self, exc: BaseException, line: str = "") -> str:
        """What a person is told about ``exc`` (one line, without the port): the driver's own
        text for its errors, then the link's (``LINK_TEXTS``); ``line`` names the line settings
        in use (``line_settings_text``) for a link that answers nothing valid."""
        detail = first_line(exc)
        for cls, text in self.errors:
            if isinstance(exc, cls):
                return text
        if isinstance(exc, WrongInstrument):
            return detail
        what = self.instrument or f"a {self.name} {self.kind}"
        hint = (
            f"check the line settings ({line}), the cable and the power"
            if line
            else "check the cable, the power and the line settings"
        )
        if isinstance(exc, LinkTimeout):
            return f"no valid answer from {what}: {hint} ({detail})"
        if isinstance(exc, LinkGarbage) and not isinstance(exc, ProtocolError):
            return f"no valid answer (garbled bytes): {hint} ({detail})"
        if isinstance(exc, ProtocolError):
            return f"not {what}: {detail}"
        return detail


def first_line(exc: BaseException) -> str:
    """An error's message, its first line, without the ``port: `` its driver put first."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    head, sep, rest = text.partition(": ")
    return rest if sep and ("/" in head or "://" in head or "::" in head) else text


def line_settings_text(section) -> str:
    """``the rig file has 9600 baud, 8N1, XON/XOFF`` for a serial section (empty for a socket)."""
    port = getattr(section, "port", "")
    if port.startswith(("socket://", "rfc2217://", "TCPIP", "USB", "GPIB")):
        return ""
    handshake = "RTS/CTS" if section.rtscts else ("XON/XOFF" if section.xonxoff else "no handshake")
    return f"{section.baudrate} baud, {section.bytesize}{section.parity}{section.stopbits:g}, {handshake}"


def _load(ref: str, origin: str) -> DriverInfo:
    module, _, attr = ref.partition(":")
    try:
        info = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise UserError(f"driver {origin} ({ref}) cannot be loaded: {exc}") from None
    if not isinstance(info, DriverInfo) or info.kind not in KINDS:
        raise UserError(f"driver {origin} ({ref}) is not a labflux.drivers.registry.DriverInfo of a known kind")
    return info


@functools.lru_cache(maxsize=1)
def _builtin() -> dict[str, dict[str, str]]:
    """labflux's own drivers: its own entry points (pyproject.toml), by kind."""
    found: dict[str, dict[str, str]] = {kind: {} for kind in KINDS}
    for ep in metadata.entry_points(group=GROUP):
        dist = getattr(ep, "dist", None)
        if dist is not None and dist.name == "labflux":
            found[_load(ep.value, f"{ep.name!r} ({ep.value})").kind][ep.name] = ep.value
    if not any(found.values()):
        raise UserError(
            "labflux's own drivers are not registered: install labflux (pip install -e .) "
            "so that its entry points (pyproject.toml) are known"
        )
    return found


def __getattr__(name: str):
    if name == "BUILTIN":  #: {kind: {name: "module:attribute"}}: labflux's entry points, one list
        return _builtin()
    raise AttributeError(name)


def installed() -> list[tuple[str, str, str]]:
    """(kind, name, "module:attribute") of every driver: built-in first, then plug-ins."""
    own = _builtin()
    rows = [(kind, name, ref) for kind, names in own.items() for name, ref in names.items()]
    for ep in metadata.entry_points(group=GROUP):
        if ep.value not in {ref for _, _, ref in rows}:
            rows.append(("?", ep.name, ep.value))
    return rows


def drivers(kind: str) -> dict[str, DriverInfo]:
    """Every installed driver of ``kind`` by name: labflux's own first, then plug-ins."""
    own = _builtin()
    found = {name: _load(ref, f"{kind} {name!r}") for name, ref in own[kind].items()}
    refs = {ref for names in own.values() for ref in names.values()}
    for ep in metadata.entry_points(group=GROUP):
        if ep.value in refs:
            continue  # labflux's own
        info = _load(ep.value, f"{ep.name!r} from entry point group {GROUP}")
        if info.kind == kind:
            if info.name in found and found[info.name].open is not info.open:
                raise UserError(f"two {kind} drivers are called {info.name!r} ({ep.value} and another); uninstall one")
            found[info.name] = info
    return found


def names(kind: str) -> list[str]:
    return list(drivers(kind))


def get(kind: str, name: str) -> DriverInfo:
    """The ``kind`` driver called ``name``, or a ``UserError`` listing the installed ones."""
    found = drivers(kind)
    if name not in found:
        raise UserError(
            f"no {kind} driver {name!r} is installed (installed: {', '.join(found)}; "
            "`labflux instrument drivers` lists them)"
        )
    return found[name]
