"""``labflux protocols list | copy``: the protocols that ship with labflux, by name
(``labflux.shipped``), each planned on the default rig for its lab time (``labflux.protocol``)."""

from __future__ import annotations

import os
from pathlib import Path

from rich.console import Console
from rich.table import Table

from labflux.errors import UserError
from labflux.flux_model import ContinuumFluxModel
from labflux.protocol import labtime
from labflux.protocol.labtime import format_lab_time
from labflux.protocol.plan import make_plan
from labflux.protocol.spec import load_protocol
from labflux.rigspec import RigSpec
from labflux.safefile import atomic_write_bytes
from labflux.shipped import shipped_protocols
from labflux.tomlfile import read_text_file


def configure(p) -> None:
    psub = p.add_subparsers(dest="protocols_action", metavar="ACTION")
    ls = psub.add_parser("list", help="name, points, lab time and what each shipped protocol measures")
    ls.set_defaults(func=list_command)
    cp = psub.add_parser("copy", help="copy a shipped protocol into a folder, to edit and run it")
    cp.add_argument("name", metavar="NAME", help="a shipped protocol (labflux protocols list)")
    cp.add_argument("dir", metavar="DIR", nargs="?", default=".", help="where to copy it (default: here)")
    cp.add_argument("--force", action="store_true", help="overwrite a file of the same name")
    cp.set_defaults(func=copy_command)
    p.set_defaults(func=lambda args: p.print_help() or 2)


def list_command(args) -> int:
    table = Table(
        title="Shipped protocols (run one with: labflux run NAME)",
        caption=f"lab time: {labtime.MEANING}, on the default rig",
    )
    for col in ("name", "points", "lab time", "of it acquiring", "what it measures"):
        table.add_column(col, justify="left" if col in ("name", "what it measures") else "right")
    for name, path in shipped_protocols().items():
        protocol = load_protocol(path)
        plan = make_plan(protocol, RigSpec(), ContinuumFluxModel())
        what = protocol.description.splitlines()[0] if protocol.description else ""
        if plan.design is not None:  # adaptive, chosen as it runs: its budget, not its first points
            budget_s = plan.design.budget_s * len(plan.design.setups)
            table.add_row(name, "adaptive", f"≤ {format_lab_time(budget_s)}", "as it runs", what)
        else:
            table.add_row(
                name,
                str(len(plan.points)),
                format_lab_time(plan.duration_s),
                format_lab_time(plan.acquisition_total_s),
                what,
            )
    Console().print(table)
    return 0


def copy_command(args) -> int:
    shipped = shipped_protocols()
    name = args.name[:-5] if args.name.endswith(".toml") else args.name
    if name not in shipped:
        raise UserError(f"no shipped protocol {args.name!r} (shipped: {', '.join(shipped)})")
    folder = Path(args.dir)
    if not folder.is_dir():
        raise UserError(f"{folder}: no such folder")
    dest = folder / shipped[name].name
    if os.path.lexists(dest) and not args.force:  # a link, even one to nowhere, is something there
        raise UserError(f"{dest} exists; give --force to overwrite it")
    text = read_text_file(shipped[name], "protocol file")  # a regular file of at most 1 MB, as any protocol
    try:  # a new file renamed into place: a link at dest is replaced, never written through
        atomic_write_bytes(dest, text.encode("utf-8"))
    except OSError as exc:
        raise UserError(f"{dest}: cannot write it: {exc.strerror or exc}") from None
    print(f"Copied {name} to {dest}; edit it, then: labflux run {dest}")
    return 0
