"""``labflux instrument probe`` (what answers on a port, or on every port of the rig file)
and ``labflux instrument drivers`` (what is installed)."""

from __future__ import annotations

import sys
from dataclasses import asdict

from labflux.cli.instrument.common import first_line, load_rig, open_link, section
from labflux.drivers import errors as E
from labflux.drivers import registry, scpi
from labflux.drivers.errors import DriverError
from labflux.drivers.registry import line_settings_text as registry_line
from labflux.errors import UserError


def identify_port(transport, timeout_s: float, line: str = "") -> str:
    """The installed balance drivers' probes in turn (MT-SICS, SBI, plug-ins), then SCPI
    (*IDN?): each is harmless to the others. ``UserError`` when nothing valid answers."""
    probes = [(info.probe, info.probe_sends) for info in registry.drivers("balance").values() if info.probe]
    probes.append((scpi.probe, "SCPI *IDN?"))
    garbled = None
    for probe, _ in probes:
        try:
            return probe(transport)
        except E.LinkDropped as exc:
            raise UserError(f"{transport.url}: {first_line(exc)}") from None
        except E.DriverError as exc:
            if isinstance(exc, E.LinkGarbage) or "cut off" in str(exc):
                garbled = exc
            last = exc
            transport.discard_input()
    sent = ", ".join(what for _, what in probes)
    if garbled is not None:
        hint = f"check the line settings ({line})" if line else "check the line settings"
        raise UserError(f"{transport.url}: no valid answer: {hint} (garbled bytes: {first_line(garbled)})")
    if isinstance(last, E.LinkTimeout):
        silence = f"no reply to {sent} within {timeout_s:g} s"
        if not line:  # a socket: no line settings to get wrong
            raise UserError(f"{transport.url}: nothing answers ({silence})")
        raise UserError(
            f"{transport.url}: no valid answer: check the line settings ({line}), the cable and the power ({silence})"
        )
    raise UserError(f"{transport.url}: something answers, but none of {sent} as expected: {first_line(last)}")


def _probe(sec, line: str = "") -> str:
    transport = open_link(sec)
    try:
        return identify_port(transport, sec.timeout_s, line)
    finally:
        transport.close()


def probe_command(args) -> int:
    """One port (``--port``), or every instrument of the rig file (``instrument --rig``):
    one line each; exit 2 when any does not answer."""
    if args.port or load_rig(args) is None:
        sec = section(args, "balance")  # any section: the port and its line settings
        where = "the rig file has" if load_rig(args) is not None else "the command line has"
        line = registry_line(sec)
        print(f"{sec.port}: {_probe(sec, f'{where} {line}' if line else '')}")
        return 0
    failed = 0
    for kind in ("balance", "generator", "digitizer"):
        sec = section(args, kind)
        try:
            print(f"[{kind}] {sec.port}: {_as_the_rig_file_says(kind, sec)}", flush=True)
        except UserError as exc:
            print(f"labflux: error: [{kind}] {exc}", file=sys.stderr, flush=True)
            failed += 1
    return 2 if failed else 0


def _as_the_rig_file_says(kind: str, sec) -> str:
    """The instrument the section names, identified by its own driver; when it is not that,
    what does answer on the port (or that nothing does)."""
    transport = open_link(sec)
    line = registry_line(sec)
    try:
        inst = registry.get(kind, sec.driver).open(transport, sec, None)
        try:
            identity = inst.identify()
        except DriverError as exc:
            transport.discard_input()
            try:
                found = identify_port(transport, sec.timeout_s, f"the rig file has {line}" if line else "")
            except UserError as nothing:
                raise UserError(
                    f"not the {sec.driver} {kind} the rig file names ({first_line(exc)}); "
                    f"{str(nothing).replace(sec.port + ': ', '')}"
                ) from None
            raise UserError(f"not the {sec.driver} {kind} the rig file names: {found}") from None
        if hasattr(identity, "describe"):  # the driver says what it found (SBI: print mode, line length)
            return f"{sec.driver} {kind}: {identity.describe()}"
        ident = asdict(identity)
        shown = ", ".join(f"{k} {v}" for k, v in ident.items() if v not in (None, "") and k != "model")
        return f"{sec.driver} {kind}: {ident.get('model', '?')} ({shown})"
    finally:
        transport.close()


def drivers_command(args) -> int:
    """Every driver by kind: its name (what the rig file's ``driver =`` says), where it comes
    from, and what it speaks."""
    print(f"{'kind':<10} {'name':<16} {'from':<42} description")
    for kind in registry.KINDS:
        for name, info in registry.drivers(kind).items():
            origin = "built-in" if name in registry.BUILTIN[kind] else f"plug-in {info.open.__module__}"
            print(f"{kind:<10} {name:<16} {origin:<42} {info.description}")
    return 0
