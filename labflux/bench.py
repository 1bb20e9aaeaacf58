"""``labflux bench ...``: benchmarks that print their figures (timing is never a test)."""

from __future__ import annotations

import importlib

#: Modules that add ``labflux bench`` subcommands through ``register(bench_subparsers)``.
BENCH_MODULES = [
    "labflux.bench_campaign",  # campaign, estimator
    "labflux.bench_loop",  # gamma-loop, link
    "labflux.sim.dem.bench",  # dem throughput | error | stress
]


def register(sub) -> None:
    parser = sub.add_parser("bench", help="benchmarks: run time against error, throughput, stability")
    bench_sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    for name in BENCH_MODULES:
        importlib.import_module(name).register(bench_sub)
    parser.set_defaults(func=lambda args: parser.print_help() or 2)
