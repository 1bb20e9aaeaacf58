"""``labflux instrument ...``: talk to one instrument, from ``--port`` or from the rig file
(``labflux instrument --rig RIG.toml ...``): read, tare and stream the balance, read the
accelerometers, bring the shaker up by hand and switch it off, probe, list the drivers.

Every instrument problem (silence, overload, a device that is not what was asked for) is one
line on stderr and exit status 2.
"""

from __future__ import annotations

import importlib

from labflux.cli import options
from labflux.cli.instrument.common import driver_arg, serial_args

RIG_HELP = "take ports, line settings and drivers from this rig file (before or after the instrument)"


def _lazy(module: str, name: str):
    def run(args):
        return getattr(importlib.import_module(f"labflux.cli.instrument.{module}"), name)(args)

    return run


def configure(ip) -> None:
    options.rig(ip, help=RIG_HELP)
    isub = ip.add_subparsers(dest="instrument", metavar="INSTRUMENT")

    bal = isub.add_parser("balance", help="the balance (Mettler MT-SICS, Sartorius SBI, or a plug-in)")
    bsub = bal.add_subparsers(dest="action", metavar="ACTION")
    br = bsub.add_parser("read", help="print the mass now and whether it is stable")
    bt = bsub.add_parser("tare", help="tare (on the next stable weight; --now: at once)")
    bt.add_argument("--now", action="store_true", help="tare immediately (TI), not waiting for stability")
    bs = bsub.add_parser("stream", help="print every line of the balance's stream for --seconds, stamped on arrival")
    bs.add_argument("--seconds", type=float, default=10.0, help="how long (rig time; default 10 s)")
    for p, func in ((br, "read_command"), (bt, "tare_command"), (bs, "stream_command")):
        serial_args(p)
        driver_arg(p, "balance", "mtsics")
        p.set_defaults(func=_lazy("balance", func))
    bal.set_defaults(func=lambda a: bal.print_help() or 2)

    acc = isub.add_parser("accelerometers", help="the two accelerometers on the digitizer (needs --rig)")
    asub = acc.add_subparsers(dest="action", metavar="ACTION")
    ar = asub.add_parser("read", help="Γ on both sensors at --frequency-hz, their phase and agreement")
    ar.add_argument("--frequency-hz", type=float, required=True, help="the frequency the shaker is driven at")
    ar.set_defaults(func=_lazy("shaker", "accelerometers_read_command"))
    acc.set_defaults(func=lambda a: acc.print_help() or 2)

    sh = isub.add_parser("shaker", help="the shaker: its generator, and the closed Γ loop of the rig file")
    ssub = sh.add_subparsers(dest="action", metavar="ACTION")
    so = ssub.add_parser(
        "off",
        help="ramp the generator's output down and switch it off (never refused: a run "
        "holding the generator is asked to stop first)",
    )
    serial_args(so)
    driver_arg(so, "generator", "keysight-33500")
    so.add_argument(
        "--channel", type=int, help="generator channel (0: no prefix, 33220A; default: the rig file's, or 1)"
    )
    options.stop_wait(so)
    so.set_defaults(func=_lazy("shaker", "off_command"))
    ss = ssub.add_parser(
        "set",
        help="drive at f and Γ through the closed loop (needs --rig); ramped down and off after --seconds or on Ctrl-C",
    )
    ss.add_argument("--frequency-hz", type=float, required=True)
    ss.add_argument("--gamma", type=float, required=True, help="Γ = a_peak / g on both sensors")
    ss.add_argument(
        "--seconds", type=float, help="hold this long (rig time), then ramp down and off; default: until Ctrl-C"
    )
    ss.add_argument("--tolerance-db", type=float, default=0.1, help="settled when within this (default 0.1 dB)")
    ss.add_argument("--settle-timeout-s", type=float, default=30.0, help="give up settling after this (default 30 s)")
    ss.set_defaults(func=_lazy("shaker", "set_command"))
    sh.set_defaults(func=lambda a: sh.print_help() or 2)

    pr = isub.add_parser("probe", help="say what answers on a port, or on every port of the rig file")
    serial_args(pr, timeout=0.5)
    pr.set_defaults(func=_lazy("probe", "probe_command"))
    dr = isub.add_parser("drivers", help="list the installed instrument drivers (built-in and plug-ins)")
    dr.set_defaults(func=_lazy("probe", "drivers_command"))
    for leaf in (br, bt, bs, ar, so, ss, pr):  # --rig after the instrument too: instrument probe --rig rig.toml
        options.rig(leaf, after=True, help=RIG_HELP)
    ip.set_defaults(func=lambda a: ip.print_help() or 2)
