"""``labflux instrument balance read|tare|stream``: the balance the rig file (or ``--port``
and ``--driver``) names. Overload, underload, silence, garbage or a device that is not that
balance: one line, exit 2."""

from __future__ import annotations

import math
import os
import sys

from labflux.backends.hardware import rig_clock
from labflux.cli.instrument.common import load_rig, open_link, scpi_identity, section
from labflux.drivers import registry
from labflux.drivers.clock import MonotonicClock
from labflux.drivers.errors import DriverError, LinkTimeout
from labflux.errors import UserError


def as_user_error(sec, exc, args=None) -> UserError:
    """The balance driver's own words for ``exc`` (``DriverInfo.error_text``), one line; a
    link that answers nothing valid names the line settings in use."""
    line = registry.line_settings_text(sec)
    if line:
        line = f"{'the rig file has' if load_rig(args) is not None else 'the command line has'} {line}"
    return UserError(f"{sec.port}: {registry.get('balance', sec.driver).error_text(exc, line)}")


def open_balance(args):
    """(transport, identified balance, section)."""
    rig = load_rig(args)
    sec = section(args, "balance")
    sec = sec.model_copy(update={"stable_timeout_s": max(sec.timeout_s, sec.stable_timeout_s)})
    info = registry.get("balance", sec.driver)
    transport = open_link(sec)
    # the rig's clock as a run reads it: the emulated world's own when its emulators serve in this
    # process (a stream's lines are then counted in the world's time, which a busy machine holds
    # still at times); else monotonic seconds at the rig file's time_scale
    bal = info.open(transport, sec, rig_clock(rig) if rig is not None else MonotonicClock(1.0))
    try:
        bal.identify()
    except LinkTimeout as exc:
        other = scpi_identity(transport)
        transport.close()
        if other:
            what = info.instrument or f"a {sec.driver} balance"
            raise UserError(f"{sec.port}: not {what}: it answers *IDN? as {other}") from None
        raise as_user_error(sec, exc, args) from None
    except DriverError as exc:
        transport.close()
        raise as_user_error(sec, exc, args) from None
    return transport, bal, sec


def _decimals(w) -> int:
    for tok in w.text.split():
        if any(c.isdigit() for c in tok) and "." in tok:
            return len(tok.split(".")[1])
    return 2


def _identity(bal) -> str:
    ident = bal.identity
    return f"{ident.model} s/n {ident.serial_number}" if ident is not None else "?"


def read_command(args) -> int:
    transport, bal, sec = open_balance(args)
    try:
        # the driver's own reading for a person (SBI: the first stable line in its timeout)
        _, w = bal.read_at_rest() if hasattr(bal, "read_at_rest") else bal.weigh_now()
    except DriverError as exc:
        raise as_user_error(sec, exc, args) from None
    finally:
        transport.close()
    print(f"{w.mass_kg * 1e3:.{_decimals(w)}f} g {'stable' if w.stable else 'not yet stable'}  [{_identity(bal)}]")
    return 0


def tare_command(args) -> int:
    transport, bal, sec = open_balance(args)
    try:
        if not hasattr(bal, "tare_stable"):  # SBI: ESC T has no reply; the reading after it says whether it took
            bal.tare()
            _, w = bal.weigh_now()
            print(
                f"tare sent (no acknowledgement in this protocol); the balance now reads {w.mass_kg * 1e3:.2f} g"
                f"{'' if w.stable else ' (not stable)'}"
            )
        elif args.now:
            bal.tare()
            print("tared (immediately)")
        else:
            tare = bal.tare_stable()
            print(f"tared on a stable weight: tare {tare * 1e3:.2f} g")
    except DriverError as exc:
        raise as_user_error(sec, exc, args) from None
    finally:
        transport.close()
    return 0


def stream_command(args) -> int:
    """Every line of the balance's stream for ``--seconds``, stamped on arrival, as CSV."""
    if not (math.isfinite(args.seconds) and 0 < args.seconds <= 86_400):
        raise UserError(f"--seconds must be in (0, 86400] (got {args.seconds:g})")
    transport, bal, sec = open_balance(args)
    n = 0
    t0 = None
    lines = bal.lines(args.seconds)
    try:
        print("t_s,mass_g,stable", flush=True)
        for t, w in lines:
            t0 = t if t0 is None else t0
            n += 1
            print(f"{t - t0:.3f},{w.mass_kg * 1e3:.{_decimals(w)}f},{int(w.stable)}", flush=True)
    except DriverError as exc:
        raise as_user_error(sec, exc, args) from None
    except KeyboardInterrupt:
        print(f"# stopped by Ctrl-C after {n} lines", flush=True)
        return 130
    except BrokenPipeError:  # the reader went away (`| head`): stop the stream, say nothing more
        _stdout_to_devnull()
        return 0
    finally:
        lines.close()  # the stream is stopped before the port closes
        transport.close()
    span = (t - t0) if n > 1 else 0.0
    rate = f", {(n - 1) / span:.2f} lines/s" if span > 0 else ""
    print(f"# {n} lines in {span:.2f} s{rate} [{_identity(bal)}]", flush=True)
    return 0


def _stdout_to_devnull() -> None:
    """After a broken pipe: what is still buffered for stdout goes nowhere (not a traceback at exit)."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is not a real file (a test's capture): nothing to flush
        pass
