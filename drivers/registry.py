"""Instrument drivers by name: the built-in ones, and any package's through the entry-point
group ``labflux.drivers``.

A driver family is one module and one registration. The module defines a ``DriverInfo``; a
package registers it in its ``pyproject.toml``::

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

from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable

from labflux.errors import UserError

GROUP = "labflux.drivers"
KINDS = ("balance", "generator", "digitizer")


@dataclass(frozen=True)
class DriverInfo:
    kind: str  #: "balance", "generator" or "digitizer"
    name: str  #: what the rig file's ``driver =`` says
    open: Callable[..., Any]  #: (transport, section, clock) -> the driver
    description: str = ""


#: The drivers labflux ships ("module:attribute" of their DriverInfo), found without metadata.
BUILTIN = {
    "balance": {"mtsics": "labflux.drivers.mtsics:DRIVER", "sbi": "labflux.drivers.sbi:DRIVER"},
    "generator": {"keysight-33500": "labflux.drivers.generator:DRIVER"},
    "digitizer": {"infiniivision": "labflux.drivers.infiniivision:DRIVER", "scpi": "labflux.drivers.digitizer:DRIVER"},
}


def _load(ref: str, origin: str) -> DriverInfo:
    import importlib

    module, _, attr = ref.partition(":")
    try:
        info = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise UserError(f"driver {origin} ({ref}) cannot be loaded: {exc}") from None
    if not isinstance(info, DriverInfo) or info.kind not in KINDS:
        raise UserError(f"driver {origin} ({ref}) is not a labflux.drivers.registry.DriverInfo of a known kind")
    return info


def installed() -> list[tuple[str, str, str]]:
    """(kind, name, "module:attribute") of every driver: built-in first, then plug-ins."""
    rows = [(kind, name, ref) for kind, names in BUILTIN.items() for name, ref in names.items()]
    for ep in metadata.entry_points(group=GROUP):
        if ep.value not in {ref for _, _, ref in rows}:
            rows.append(("?", ep.name, ep.value))
    return rows


def drivers(kind: str) -> dict[str, DriverInfo]:
    """Every installed driver of ``kind`` by name."""
    found = {name: _load(ref, f"{kind} {name!r}") for name, ref in BUILTIN[kind].items()}
    for ep in metadata.entry_points(group=GROUP):
        if ep.value in BUILTIN[kind].values():
            continue  # labflux's own, registered in its metadata too
        info = _load(ep.value, f"{ep.name!r} from entry point group {GROUP}")
        if info.kind == kind:
            if info.name in found and found[info.name].open is not info.open:
                raise UserError(f"two {kind} drivers are called {info.name!r} ({ep.value} and another); "
                                "uninstall one")
            found[info.name] = info
    return found


def names(kind: str) -> list[str]:
    return list(drivers(kind))


def get(kind: str, name: str) -> DriverInfo:
    """The ``kind`` driver called ``name``, or a ``UserError`` listing the installed ones."""
    found = drivers(kind)
    if name not in found:
        raise UserError(f"no {kind} driver {name!r} is installed (installed: {', '.join(found)}; "
                        "`labflux instrument drivers` lists them)")
    return found[name]
