"""The ``labflux`` command: every argparse parser of labflux lives in this package.

One module a command (``labflux/cli/<command>.py``, or a subpackage such as ``instrument/``),
each a thin layer over the Python API (``labflux.api``) or the library. A command module
exposes ``configure(parser)``: it adds its options to the parser ``main`` made for it and sets
``func(args) -> int``. Only the module of the command being run is imported (``labflux
protocols list`` never loads the run path, the DEM engine or the analysis), so adding a
command is one new module plus one line in ``COMMANDS``.

Options shared by several commands are spelled and explained once, in ``labflux.cli.options``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from labflux.errors import LabfluxError, UserError
from labflux.version import __version__

#: The commands, in the order ``labflux --help`` lists them: name, module, one-line help.
COMMANDS: list[tuple[str, str, str]] = [
    ("run", "labflux.cli.run", "run a protocol (simulated rig by default)"),
    ("campaign", "labflux.cli.campaign", "run several protocols in order as one resumable campaign (or plan it)"),
    ("protocols", "labflux.cli.protocols", "the shipped protocols: list them, copy one to edit"),
    ("analyze", "labflux.cli.analyze", "fit and plot one or more run folders (Beverloo C, k; Φ/Φ0; α; collapse)"),
    ("watch", "labflux.cli.watch", "live view of a run from its folder (m(t) and its fit, Φ so far, Γ, state, ETA)"),
    ("stop", "labflux.cli.stop", "emergency stop of a run by its folder: shaker ramped down and off, confirmed"),
    (
        "emulate",
        "labflux.cli.emulate",
        "serve emulated instruments (balance, generator, digitizer) on one simulated world",
    ),
    (
        "instrument",
        "labflux.cli.instrument",
        "talk to one instrument (from --port or the rig file): balance, accelerometers, shaker, probe, drivers",
    ),
    ("export", "labflux.cli.export", "write a run as NeXus/HDF5 or as an RO-Crate (the extra: labflux[export])"),
    ("verify", "labflux.cli.verify", "check run folders' files against their checksums (exit 1 naming any damage)"),
    ("serve", "labflux.cli.serve", "the runs in a web browser, live (read-only, behind an access token)"),
    ("bench", "labflux.cli.bench", "benchmarks: run time against error, throughput, stability"),
    ("simulate", "labflux.cli.simulate", "run DEM scene files and print the flux with its error and cost"),
]
#: Commands labflux starts itself, not listed by ``labflux --help``: name, module.
HIDDEN_COMMANDS: list[tuple[str, str]] = [
    ("guardian", "labflux.cli.guardian"),  # the shaker's guardian process (labflux.safety.guardian)
]


def _command_named(argv: list[str]) -> str | None:
    """The command ``argv`` asks for (its first word that is not an option), if it is one."""
    names = {name for name, _, _ in COMMANDS} | {name for name, _ in HIDDEN_COMMANDS}
    for word in argv:
        if not word.startswith("-"):
            return word if word in names else None
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the command ``argv`` names is configured (all of them when None)."""
    parser = argparse.ArgumentParser(
        prog="labflux",
        description=(
            "Run the shaken-granular-flux experiment (Chen et al.) on a simulated rig or on the "
            "lab's instruments, log m(t), and turn runs into the paper's fits and figures."
        ),
    )
    parser.add_argument("--version", action="version", version=f"labflux {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = None if argv is None else _command_named(argv)
    for name, module, help_text in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text[:1].upper() + help_text[1:] + ".")
        if argv is None or name == chosen:
            importlib.import_module(module).configure(p)  # on purpose: only the command run is loaded
    for name, module in HIDDEN_COMMANDS:
        if chosen == name:  # never listed; configured only when it is the command run
            importlib.import_module(module).configure(sub.add_parser(name))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        parser = build_parser(argv)  # a command's module may refuse at import (labflux.tree: another tree's drivers)
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"labflux: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except LabfluxError as exc:
        print(f"labflux: {exc}" if exc.speaks_for_itself else f"labflux: {type(exc).__name__}: {exc}", file=sys.stderr)
        return getattr(exc, "exit_status", 3)
    except KeyboardInterrupt:
        print("labflux: interrupted", file=sys.stderr)
        return 130
