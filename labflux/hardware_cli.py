"""``labflux emulate`` and ``labflux instrument ...``: rehearse the hardware path on emulated
instruments, and talk to one instrument from the command line.

Every instrument problem (silence, overload, a device that is not what was asked for) is one
line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import math

from labflux.errors import UserError


def register(sub) -> None:
    p = sub.add_parser(
        "emulate",
        help="serve emulated instruments (balance, generator, digitizer) on one simulated world",
        description="Start byte-level emulators of the rig's instruments, coupled to one simulated world, "
        "write a rig file that points at them, and serve until Ctrl-C. Then: "
        "labflux run PROTOCOL --backend hardware --rig FILE",
    )
    p.add_argument("--rig-out", metavar="FILE", required=True, help="where to write the matching rig file")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="run the emulated world X times faster than the wall clock (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the emulators' noise")
    p.add_argument("--sim-rig", metavar="SIMRIG.toml", help="simulated rig parameters (as for the sim backend)")
    p.add_argument("--balance", choices=["mtsics", "sbi"], default="mtsics",
                   help="the balance's protocol: Mettler MT-SICS (default) or Sartorius SBI")
    p.add_argument("--visa", action="store_true",
                   help="write the rig file's ports as VISA resource strings (needs labflux[visa])")
    p.set_defaults(func=emulate_command)

    ip = sub.add_parser("instrument", help="talk to one instrument: read/tare the balance, switch the shaker off, probe")
    isub = ip.add_subparsers(dest="instrument", metavar="INSTRUMENT")
    bal = isub.add_parser("balance", help="the balance (Mettler MT-SICS or Sartorius SBI)")
    bsub = bal.add_subparsers(dest="action", metavar="ACTION")
    br = bsub.add_parser("read", help="print the mass now and whether it is stable")
    _serial_args(br)
    _driver_arg(br)
    br.set_defaults(func=balance_read_command)
    bt = bsub.add_parser("tare", help="tare (on the next stable weight; --now: at once)")
    _serial_args(bt)
    _driver_arg(bt)
    bt.add_argument("--now", action="store_true", help="tare immediately (TI), not waiting for stability")
    bt.set_defaults(func=balance_tare_command)
    bal.set_defaults(func=lambda a: bal.print_help() or 2)
    sh = isub.add_parser("shaker", help="the signal generator driving the shaker")
    ssub = sh.add_subparsers(dest="action", metavar="ACTION")
    so = ssub.add_parser("off", help="ramp the generator's output down and switch it off")
    _serial_args(so)
    so.add_argument("--channel", type=int, default=1, help="generator channel (0: no prefix, 33220A)")
    so.set_defaults(func=shaker_off_command)
    sh.set_defaults(func=lambda a: sh.print_help() or 2)
    dr = isub.add_parser("drivers", help="list the installed instrument drivers (built-in and plug-ins)")
    dr.set_defaults(func=drivers_command)
    pr = isub.add_parser("probe", help="say what answers on a port")
    _serial_args(pr, timeout=0.5)
    pr.set_defaults(func=probe_command)
    ip.set_defaults(func=lambda a: ip.print_help() or 2)


def _driver_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--driver", default="mtsics", metavar="NAME",
                   help="the balance's driver: mtsics (Mettler MT-SICS, default), sbi (Sartorius SBI) "
                        "or a plug-in's (labflux instrument drivers)")


def _serial_args(p: argparse.ArgumentParser, timeout: float = 1.0) -> None:
    p.add_argument("--port", required=True, metavar="URL", help="device path, URL (socket://HOST:PORT) or VISA resource (TCPIP0::HOST::5025::SOCKET, USB0::...::INSTR)")
    p.add_argument("--baudrate", type=int, default=9600)
    p.add_argument("--bytesize", type=int, choices=[7, 8], default=8)
    p.add_argument("--parity", choices=["N", "E", "O"], default="N")
    p.add_argument("--stopbits", type=int, choices=[1, 2], default=1)
    p.add_argument("--xonxoff", action="store_true", help="software handshake (Mettler Excellence default)")
    p.add_argument("--rtscts", action="store_true", help="hardware handshake")
    p.add_argument("--line-end", choices=["CRLF", "CR", "LF"], default="CRLF")
    p.add_argument("--timeout-s", type=float, default=timeout, help=f"reply timeout (default {timeout:g} s)")


def _open(args):
    from labflux.drivers.errors import DriverError
    from labflux.drivers.transport import SerialSettings, open_transport

    if not (math.isfinite(args.timeout_s) and 0 < args.timeout_s <= 60):
        raise UserError(f"--timeout-s must be in (0, 60] s (got {args.timeout_s:g})")
    settings = SerialSettings(args.baudrate, args.bytesize, args.parity, args.stopbits, args.xonxoff, args.rtscts,
                              args.line_end)
    try:
        return open_transport(args.port, settings, timeout_s=args.timeout_s)
    except DriverError as exc:
        raise UserError(f"{args.port}: {_first_line(exc).replace(args.port + ': ', '')}") from None


def _first_line(exc) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


_BALANCE_NAMES = {"mtsics": "an MT-SICS balance", "sbi": "an SBI balance"}


def _balance_name(driver: str) -> str:
    return _BALANCE_NAMES.get(driver, f"a {driver} balance")


def _as_user_error(port: str, exc, driver: str = "mtsics") -> UserError:
    from labflux.drivers import errors as E

    msg = _first_line(exc).replace(f"{port}: ", "")
    what = _balance_name(driver)
    if isinstance(exc, E.MtSicsOverload):
        return UserError(f"{port}: balance overloaded (S +): take load off the pan")
    if isinstance(exc, E.MtSicsUnderload):
        return UserError(f"{port}: balance underloaded (S -): is the collector on the pan?")
    if isinstance(exc, E.SbiOverload):
        return UserError(f"{port}: balance overloaded (High): take load off the pan")
    if isinstance(exc, E.SbiUnderload):
        return UserError(f"{port}: balance underloaded (Low): is the collector on the pan?")
    if isinstance(exc, E.BalanceBusy):
        return UserError(f"{port}: balance busy or not stable in time (S I); try again, or read without waiting")
    if isinstance(exc, E.SbiError):
        return UserError(f"{port}: {msg}")
    if isinstance(exc, E.LinkTimeout):
        return UserError(f"{port}: no answer from a balance (check the cable, power and the serial settings): {msg}")
    if isinstance(exc, E.LinkGarbage) and not isinstance(exc, E.ProtocolError):
        return UserError(f"{port}: garbled reply (check the baud rate, parity and line settings): {msg}")
    if isinstance(exc, (E.WrongInstrument, E.ProtocolError, E.MtSicsSyntaxError)):
        return UserError(f"{port}: not {what}: {msg}")
    return UserError(f"{port}: {msg}")


def _balance(args):
    from labflux.backends.hardware_config import HardwareBalance
    from labflux.drivers import registry
    from labflux.drivers.errors import DriverError, LinkTimeout

    info = registry.get("balance", args.driver)
    transport = _open(args)
    section = HardwareBalance(port=args.port, driver=args.driver, stable_timeout_s=max(args.timeout_s, 5.0))
    bal = info.open(transport, section, None)
    try:
        bal.identify()
    except LinkTimeout as exc:
        other = _scpi_identity(transport)
        transport.close()
        if other:
            raise UserError(f"{args.port}: not {_balance_name(args.driver)}: it answers *IDN? as {other}") from None
        raise _as_user_error(args.port, exc, args.driver) from None
    except DriverError as exc:
        transport.close()
        raise _as_user_error(args.port, exc, args.driver) from None
    return transport, bal


def _scpi_identity(transport) -> str | None:
    """What an instrument that ignored MT-SICS says to ``*IDN?`` (None if nothing)."""
    from labflux.drivers.errors import DriverError
    from labflux.drivers.scpi import parse_idn

    try:
        transport.discard_input()
        ident = parse_idn(transport.query("*IDN?"))
        transport.query("SYST:ERR?")
        return f"{ident.manufacturer} {ident.model}"
    except DriverError:
        return None


def balance_read_command(args) -> int:
    from labflux.drivers.errors import DriverError

    transport, bal = _balance(args)
    try:
        _, w = bal.weigh_now()
    except DriverError as exc:
        raise _as_user_error(args.port, exc, args.driver) from None
    finally:
        transport.close()
    ident = bal.identity
    print(f"{w.mass_kg * 1e3:.{_decimals(bal, w)}f} g {'stable' if w.stable else 'dynamic (not stable)'}"
          f"  [{ident.model} s/n {ident.serial_number}]")
    return 0


def _decimals(bal, w) -> int:
    text = w.text.split()
    for tok in text:
        if any(c.isdigit() for c in tok) and "." in tok:
            return len(tok.split(".")[1])
    return 2


def balance_tare_command(args) -> int:
    from labflux.drivers.errors import DriverError

    transport, bal = _balance(args)
    try:
        if args.driver == "sbi":  # ESC T has no reply: the reading after it says whether it took
            bal.tare()
            _, w = bal.weigh_now()
            print(f"tare sent (ESC T; SBI does not acknowledge); the balance now reads {w.mass_kg * 1e3:.2f} g"
                  f"{'' if w.stable else ' (not stable)'}")
        elif args.now:
            bal.tare()
            print("tared (immediately)")
        else:
            tare = bal.tare_stable()
            print(f"tared on a stable weight: tare {tare * 1e3:.2f} g")
    except DriverError as exc:
        raise _as_user_error(args.port, exc, args.driver) from None
    finally:
        transport.close()
    return 0


def shaker_off_command(args) -> int:
    from labflux.drivers.errors import DriverError
    from labflux.drivers.generator import ScpiGenerator

    transport = _open(args)
    try:
        gen = ScpiGenerator(transport, channel=args.channel or None)
        ident = gen.identify()
        was_vpp = gen.ramp_off_if_on()
        if was_vpp is None:
            gen.output(False)
        if gen.read_output():  # said only once the generator answers that it is off
            raise UserError(f"{args.port}: the generator still reports its output on; switch the amplifier off")
        if was_vpp is not None:
            print(f"output ramped down from {was_vpp:.3g} Vpp and switched off (confirmed) [{ident.model}]")
        else:
            print(f"output was already off; sent OUTP OFF again (confirmed) [{ident.model}]")
    except DriverError as exc:
        try:
            transport.write_line(f"OUTP{args.channel or ''} OFF")
        except DriverError:
            pass
        msg = _first_line(exc)
        raise UserError(f"{args.port}: could not confirm the output is off ({msg}); switch the amplifier off") from None
    finally:
        transport.close()
    return 0


def probe_command(args) -> int:
    """MT-SICS first (I2/I4), then SBI (ESC x1_/x2_), then SCPI (*IDN?). Harmless to each
    kind of instrument: an SBI balance ignores I2, a SCPI instrument queues an error for both."""
    from labflux.drivers import errors as E
    from labflux.drivers.mtsics import parse_quoted
    from labflux.drivers.sbi import SbiBalance
    from labflux.drivers.scpi import parse_idn

    transport = _open(args)
    try:
        found = None
        try:
            i2 = parse_quoted(transport.query("I2"), "I2")
            i4 = parse_quoted(transport.query("I4"), "I4")
            found = f"MT-SICS balance: {i2} (serial {i4})"
        except E.LinkDropped:
            raise
        except E.DriverError:
            transport.discard_input()
        if found is None:
            try:
                ident = SbiBalance(transport).identify()
                found = f"SBI balance: {ident.model} (serial {ident.serial_number}, software {ident.software})"
            except E.LinkDropped:
                raise
            except E.DriverError:
                transport.discard_input()
        if found is None:
            try:
                ident = parse_idn(transport.query("*IDN?"))
                for _ in range(5):  # clear the errors our I2 and ESC x1_ left in its queue
                    if transport.query("SYST:ERR?").strip().split(",")[0].lstrip("+") in ("0", ""):
                        break
                transport.discard_input()
                found = f"SCPI instrument: {ident.manufacturer} {ident.model} (serial {ident.serial_number}, firmware {ident.firmware})"
            except E.LinkTimeout:
                raise UserError(f"{args.port}: nothing answers (no reply to MT-SICS I2, SBI ESC x1_ or SCPI *IDN? within "
                                f"{args.timeout_s:g} s)") from None
            except E.DriverError as exc:
                raise UserError(f"{args.port}: something answers, but neither MT-SICS nor SCPI: {_first_line(exc)}") from None
        print(f"{args.port}: {found}")
        return 0
    except E.DriverError as exc:
        raise UserError(f"{args.port}: {_first_line(exc)}") from None
    finally:
        transport.close()


def drivers_command(args) -> int:
    """Every driver by kind: its name (what the rig file's ``driver =`` says), where it comes
    from, and what it speaks."""
    from labflux.drivers import registry

    print(f"{'kind':<10} {'name':<16} {'from':<42} description")
    for kind in registry.KINDS:
        for name, info in registry.drivers(kind).items():
            origin = "built-in" if name in registry.BUILTIN[kind] else f"plug-in {info.open.__module__}"
            print(f"{kind:<10} {name:<16} {origin:<42} {info.description}")
    return 0


def emulate_command(args) -> int:
    import signal
    import threading
    from pathlib import Path

    from labflux.sim.emulated_rig import EmulatedRig

    if not (math.isfinite(args.time_scale) and 0 < args.time_scale <= 1000):
        raise UserError(f"--time-scale must be in (0, 1000] (got {args.time_scale:g})")
    sim_config = None
    if args.sim_rig:
        from labflux.sim.rig import load_sim_config

        sim_config = load_sim_config(args.sim_rig)
    out = Path(args.rig_out)
    if out.parent and not out.parent.exists():
        raise UserError(f"--rig-out {out}: folder {out.parent} does not exist")
    stop = threading.Event()
    # Ctrl-C and SIGTERM both stop serving (SIGINT explicitly: a background job ignores it)
    previous = {sig: signal.signal(sig, lambda *a: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    emu = EmulatedRig(sim_config, time_scale=args.time_scale, seed=args.seed, balance=args.balance)
    try:
        emu.write_rig(out, visa=args.visa)
        u = emu.visa_resources if args.visa else emu.urls
        print(f"Emulated instruments on one simulated world (time × {args.time_scale:g}):", flush=True)
        print(f"  balance    {'MT-SICS' if args.balance == 'mtsics' else 'SBI    '} on pty    {u['balance']}")
        print(f"  generator  SCPI on socket    {u['generator']}")
        print(f"  digitizer  SCPI on socket    {u['digitizer']}")
        print(f"  operator   steps on socket   {u['operator']}")
        print(f"Rig file: {out}\nTry: labflux run quickstart --backend hardware --rig {out} --acquisition-s 10 --repeats 2")
        print("Serving until Ctrl-C.", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        emu.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("Emulators stopped.", flush=True)
    return 0
