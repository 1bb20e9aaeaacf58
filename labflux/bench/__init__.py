"""``labflux bench ...``: benchmarks that print their figures (timing is never a test).

One module a bench: ``campaign``, ``estimator``, ``design``, ``references``, ``gamma_loop``, ``link``, ``faults``, ``night``, and ``dem`` (the
``bench dem`` sub-registry) with ``dem_throughput``, ``dem_error``, ``dem_stress`` and
``dem_beverloo`` (beverloo and calibrate, which share the result cache and the fit). Each
module's ``register(bench_subparsers)`` adds its parser; heavy imports wait in the commands.
"""

from __future__ import annotations

import importlib

#: Modules that add ``labflux bench`` subcommands, in the order ``labflux bench --help`` lists them.
BENCH_MODULES = [
    "labflux.bench.campaign",  # campaign
    "labflux.bench.estimator",  # estimator
    "labflux.bench.design",  # design
    "labflux.bench.references",  # references
    "labflux.bench.gamma_loop",  # gamma-loop
    "labflux.bench.link",  # link
    "labflux.bench.faults",  # faults
    "labflux.bench.night",  # night
    "labflux.bench.dem",  # dem throughput | error | stress | beverloo | calibrate
]


def register(sub) -> None:
    parser = sub.add_parser("bench", help="benchmarks: run time against error, throughput, stability")
    bench_sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    for name in BENCH_MODULES:
        importlib.import_module(name).register(bench_sub)
    parser.set_defaults(func=lambda args: parser.print_help() or 2)
