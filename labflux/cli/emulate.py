"""``labflux emulate``: rehearse the hardware path on emulated instruments
(``labflux.sim.emulated_rig``)."""

from __future__ import annotations

import datetime as _dt
import math
import signal
import threading
from pathlib import Path

from labflux.cli import options
from labflux.errors import UserError
from labflux.sim.emulated_rig import EmulatedRig, LineSettings
from labflux.sim.rig import load_sim_config
from labflux.sim.rig_faults import KINDS, describe_event, parse_faults


def configure(p) -> None:
    p.description = (
        "Start byte-level emulators of the rig's instruments, coupled to one simulated world, "
        "write a rig file that points at them, and serve until Ctrl-C. Then: "
        "labflux run PROTOCOL --backend hardware --rig FILE"
    )
    p.add_argument("--rig-out", metavar="FILE", required=True, help="where to write the matching rig file")
    p.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        metavar="X",
        help="run the emulated world X times faster than the wall clock (default 1)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the emulators' noise")
    # --rig as in `run`: the simulated rig's parameters (--sim-rig: its earlier spelling)
    options.rig(
        p, names=("--rig", "--sim-rig"), help="the simulated world's rig file (as `run --rig` for the sim backend)"
    )
    p.add_argument(
        "--balance",
        choices=["mtsics", "sbi"],
        default="mtsics",
        help="the balance's protocol: Mettler MT-SICS (default) or Sartorius SBI",
    )
    # --- the balance's menu settings (issue 22): drivers/emulators/uart.py, sbi.py --------------
    p.add_argument(
        "--balance-line",
        metavar="BAUD,8N1[,HANDSHAKE]",
        help="the emulated balance's serial line settings (default: the model's factory ones: "
        "MT-SICS 9600,8N1,xonxoff; SBI 1200,7O1,rtscts); a client set otherwise gets garbage or nothing",
    )
    p.add_argument(
        "--sbi-print",
        choices=["manual", "auto"],
        default="manual",
        help="SBI print menu: manual (ESC P prints one line; the factory setting) or auto (ESC P starts/stops)",
    )
    p.add_argument(
        "--sbi-format",
        type=int,
        choices=[16, 22],
        default=16,
        help="SBI line format: 16 characters, or 22 with ID codes (default 16)",
    )
    # ---
    p.add_argument(
        "--visa", action="store_true", help="write the rig file's ports as VISA resource strings (needs labflux[visa])"
    )
    p.add_argument(
        "--balance-scale-error",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="a wrong calibration the balance carries: it reads every mass × (1 + FRACTION) (default 0)",
    )
    p.add_argument(
        "--accelerometer-gain-error",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="a conditioner gain off by FRACTION on both accelerometers, unknown to the rig file (default 0)",
    )
    p.add_argument(
        "--fault",
        metavar="KIND@T[:DURATION],...",
        help="inject faults at T seconds of rig time (DURATION: how long they last). KIND: " + ", ".join(KINDS),
    )
    p.set_defaults(func=emulate_command)


def emulate_command(args) -> int:
    if not (math.isfinite(args.time_scale) and 0 < args.time_scale <= 1000):
        raise UserError(f"--time-scale must be in (0, 1000] (got {args.time_scale:g})")
    sim_config = None
    if args.rig:
        sim_config = load_sim_config(args.rig)
    faults = None
    if args.fault is not None:
        faults = parse_faults(args.fault)
    out = Path(args.rig_out)
    if out.parent and not out.parent.exists():
        raise UserError(f"--rig-out {out}: folder {out.parent} does not exist")
    stop = threading.Event()
    # Ctrl-C and SIGTERM both stop serving (SIGINT explicitly: a background job ignores it)
    previous = {sig: signal.signal(sig, lambda *a: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    for name in ("balance_scale_error", "accelerometer_gain_error"):
        value = getattr(args, name)
        if not (math.isfinite(value) and -0.5 < value < 0.5):
            raise UserError(f"--{name.replace('_', '-')} must be a fraction in (-0.5, 0.5) (got {value:g})")
    if args.balance_line is not None:
        LineSettings.parse(args.balance_line)  # bad text: one line, before anything starts
    emu = EmulatedRig(
        sim_config,
        time_scale=args.time_scale,
        seed=args.seed,
        balance=args.balance,
        faults=faults,
        governed=False,  # its runs are other processes: they read the clock over its socket
        balance_line=args.balance_line,
        sbi_print=args.sbi_print,
        sbi_format=args.sbi_format,
        on_fault=_say_fault,
        balance_scale_error=args.balance_scale_error,
        accelerometer_gain_error=args.accelerometer_gain_error,
    )
    try:
        emu.write_rig(out, visa=args.visa)
        u = emu.visa_resources if args.visa else emu.urls
        menu = f", {args.sbi_print} print, {args.sbi_format} characters" if args.balance == "sbi" else ""
        header = [
            f"Emulated instruments on one simulated world (time × {args.time_scale:g}):",
            f"  balance    {'MT-SICS' if args.balance == 'mtsics' else 'SBI    '} on pty    {u['balance']}  "
            f"({emu.balance_line.text()}{menu})",
            f"  generator  SCPI on socket    {u['generator']}",
            f"  digitizer  {emu.digitizer.idn.split(',')[1]} scope on socket  {u['digitizer']}",
            f"  operator   steps on socket   {u['operator']}",
            f"  clock      rig time on socket {u['clock']} (CLOCK?)",
            *(
                f"  fault      {f} (rig seconds of the emulators' clock, from their start; now {emu.clock.now():.2f})"
                for f in faults or []
            ),
            f"Rig file: {out}\nTry: labflux run quickstart --backend hardware --rig {out} --acquisition-s 10 --repeats 2",
            "Serving until Ctrl-C.",
        ]
        _say("\n".join(header))  # one write: a fault that starts meanwhile is said after it, not inside it
        holding = True
        while not stop.wait(0.5):
            if emu.scale_monitor.holding != holding:  # say when the time scale stops (or starts again) holding
                holding = not holding
                _say(f"{'' if holding else 'WARNING: '}{emu.scale_monitor.describe()}")
    finally:
        emu.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("Emulators stopped.", flush=True)
    return 0


def _say_fault(rig_t_s: float, kind: str, phase: str, duration_s: float | None) -> None:
    """An injected fault's start or end on the console, in rig time and wall time (UTC)."""
    wall = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")
    _say(f"rig {rig_t_s:10.2f} s  {wall}  {describe_event(kind, phase, duration_s)}")


#: the console is written from the serving thread and from the fault schedule's: one line at a time
_CONSOLE = threading.Lock()


def _say(text: str) -> None:
    with _CONSOLE:
        print(text, flush=True)
