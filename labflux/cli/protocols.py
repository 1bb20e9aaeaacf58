"""``labflux protocols list | copy``: the protocols that ship with labflux, by name
(``labflux.shipped``), each planned on the default rig for its lab time (``labflux.protocol``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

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
    cp.add_argument(
        "dir",
        metavar="DIR",
        nargs="?",
        default=".",
        help="where to copy it, created if it is not there (default: here)",
    )
    cp.add_argument("--force", action="store_true", help="overwrite a file of the same name")
    cp.set_defaults(func=copy_command)
    p.set_defaults(func=lambda args: p.print_help() or 2)


class ProtocolRow(NamedTuple):
    """One shipped protocol as planned on the default rig: what `protocols list` and the docs show."""

    name: str
    points: str
    lab_time: str
    acquiring: str
    what: str


def shipped_rows() -> list[ProtocolRow]:
    rows = []
    for name, path in shipped_protocols().items():
        protocol = load_protocol(path)
        plan = make_plan(protocol, RigSpec(), ContinuumFluxModel())
        what = protocol.description.splitlines()[0] if protocol.description else ""
        if plan.design is not None:  # adaptive, chosen as it runs: its budget, not its first points
            budget_s = plan.design.budget_s * len(plan.design.setups)
            rows.append(ProtocolRow(name, "adaptive", f"≤ {format_lab_time(budget_s)}", "as it runs", what))
        else:
            points, lab, acq = (
                str(len(plan.points)),
                format_lab_time(plan.duration_s),
                format_lab_time(plan.acquisition_total_s),
            )
            rows.append(ProtocolRow(name, points, lab, acq, what))
    return rows


#: the columns of ``protocols list`` beside the name, dropped from the last one first when the
#: terminal is too narrow for the names whole and each column at its least width
COLUMNS = ("points", "lab time", "of it acquiring", "what it measures")
#: the least width "what it measures" is given (it wraps) before a column is dropped
LEAST_WHAT_WIDTH = 16


def _columns_that_fit(names, width: int) -> tuple[str, ...]:
    """The columns beside the names that fit in ``width`` terminal columns: the names are what a
    person types (``labflux run NAME``), so they are never cut; the other columns go instead,
    "of it acquiring" first, then "points", then "lab time"."""
    least = {"points": 8, "lab time": 12, "of it acquiring": 15, "what it measures": LEAST_WHAT_WIDTH}
    name_w = max((len(n) for n in names), default=4)
    kept = list(COLUMNS)
    for drop in ("of it acquiring", "points", "lab time"):
        needed = name_w + sum(least[c] for c in kept) + 3 * (len(kept) + 1) + 1  # cells' padding and rules
        if needed <= width:
            break
        kept.remove(drop)
    return tuple(kept)


def list_command(args) -> int:
    console = Console()
    shipped = shipped_protocols()
    columns = _columns_that_fit(shipped, console.width)
    table = Table(
        title="Shipped protocols (run one with: labflux run NAME)",
        caption=f"lab time: {labtime.MEANING}, on the default rig",
    )
    table.add_column("name", no_wrap=True, min_width=max((len(n) for n in shipped), default=4))
    for col in columns:
        table.add_column(col, justify="left" if col == "what it measures" else "right")
    for row in shipped_rows():
        cells = {
            "points": row.points,
            "lab time": row.lab_time,
            "of it acquiring": row.acquiring,
            "what it measures": row.what,
        }
        table.add_row(row.name, *(cells[col] for col in columns))
    console.print(table)
    return 0


def copy_command(args) -> int:
    shipped = shipped_protocols()
    name = args.name[:-5] if args.name.endswith(".toml") else args.name
    if name not in shipped:
        raise UserError(f"no shipped protocol {args.name!r} (shipped: {', '.join(shipped)})")
    folder = Path(args.dir)
    created = not folder.exists() and not folder.is_symlink()
    if created:  # a folder to be: made, with its parents (`protocols copy quickstart my/protocols`)
        try:
            folder.mkdir(parents=True)
        except OSError as exc:
            raise UserError(f"{folder}: cannot create the folder: {exc.strerror or exc}") from None
    elif not folder.is_dir():
        raise UserError(f"{folder}: not a folder (a file, or a link to nowhere, is there)")
    dest = folder / shipped[name].name
    if os.path.lexists(dest) and not args.force:  # a link, even one to nowhere, is something there
        raise UserError(f"{dest} exists; give --force to overwrite it")
    text = read_text_file(shipped[name], "protocol file")  # a regular file of at most 1 MB, as any protocol
    try:  # a new file renamed into place: a link at dest is replaced, never written through
        atomic_write_bytes(dest, text.encode("utf-8"))
    except OSError as exc:
        raise UserError(f"{dest}: cannot write it: {exc.strerror or exc}") from None
    print(
        f"{'Created ' + str(folder) + '; c' if created else 'C'}opied {name} to {dest}; edit it, then: labflux run {dest}"
    )
    return 0
