"""``labflux bench ...``: every bench's parser; each bench's work is its module in
``labflux.bench`` (one file a bench), loaded by name only when that bench runs: a bench sits
above the CLI (``bench faults`` and ``bench night`` drive ``labflux run`` as a user does), so
this module imports none of them.

Benches print their figures; timing is never a test.
"""

from __future__ import annotations

import importlib

from labflux.cli import options
from labflux.shipped import protocols_dir, scenes_dir


def _lazy(module: str, name: str):
    """``func`` for a bench: ``labflux.bench.<module>.<name>(args)``, imported when it runs."""

    def run(args):
        return getattr(importlib.import_module(f"labflux.bench.{module}"), name)(args)

    return run


def configure(parser) -> None:
    bench_sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    for add in (
        _campaign,
        _estimator,
        _design,
        _references,
        _gamma_loop,
        _link,
        _faults,
        _guardian,
        _night,
        _serve,
        _timescale,
        _emulated_flux,
        _dem,
    ):
        add(bench_sub)
    parser.set_defaults(func=lambda args: parser.print_help() or 2)


def _campaign(bench_sub) -> None:
    p = bench_sub.add_parser("campaign", help="simulate the fig3 campaign: wall and CPU time against lab time")
    p.add_argument("--protocol", default=str(protocols_dir() / "fig3_frequency_sweep.toml"), help="protocol to run")
    p.add_argument("--runs", type=int, default=5, help="runs to take the median of (default 5)")
    p.set_defaults(func=_lazy("campaign", "campaign"))


def _estimator(bench_sub) -> None:
    e = bench_sub.add_parser("estimator", help="coverage, bias and efficiency of the per-repeat flux estimator")
    e.add_argument("--trials", type=int, default=400, help="synthetic m(t) a case (default 400)")
    e.add_argument("--rig-trials", type=int, default=200, help="simulated-rig acquisitions (default 200)")
    e.add_argument("--seed", type=int, default=0)
    e.set_defaults(func=_lazy("estimator", "estimator"))


def _design(bench_sub) -> None:
    p = bench_sub.add_parser("design", help="the adaptive v_max design against the fig3 grid: α, its error, lab hours")
    p.add_argument("--protocol", default="alpha_adaptive", help="the adaptive protocol (default alpha_adaptive)")
    p.add_argument("--grid", default="fig3_frequency_sweep", help="the fixed grid to compare with (default fig3)")
    p.add_argument("--seeds", default="1,2,3,4,5", help="comma-separated seeds (default 1,2,3,4,5)")
    p.set_defaults(func=_lazy("design", "design_bench"))


def _references(bench_sub) -> None:
    p = bench_sub.add_parser("references", help="fig4's slope with one Φ0 reference and with two, over seeds")
    p.add_argument("--protocol", default="fig4_grain_size", help="a protocol with two unvibrated sweeps (default fig4)")
    p.add_argument("--seeds", default="1,2,3,4,5", help="comma-separated seeds (default 1,2,3,4,5)")
    p.set_defaults(func=_lazy("references", "references_bench"))


def _gamma_loop(bench_sub) -> None:
    p = bench_sub.add_parser("gamma-loop", help="Γ loop: settling time and envelope margin across f and Γ")
    p.add_argument(
        "--nominal-gain-factor",
        type=float,
        default=1.0,
        help="rig file's gain over the plant's true gain (loop-check level error)",
    )
    p.set_defaults(func=_lazy("gamma_loop", "gamma_loop"))


def _link(bench_sub) -> None:
    q = bench_sub.add_parser("link", help="driver round trips over the emulated instruments")
    q.add_argument("--n", type=int, default=50, help="repetitions (default 50)")
    q.set_defaults(func=_lazy("link", "link"))


def _faults(bench_sub) -> None:
    q = bench_sub.add_parser("faults", help="every injected fault at several phases of a run, over the emulators")
    q.add_argument("--time-scale", type=float, default=25.0, help="emulated world speed-up (default 25)")
    q.add_argument("--kinds", help="comma-separated fault kinds (default: all)")
    q.add_argument("--phases", help="comma-separated phases of operator, settling, acquiring, between (default: all)")
    q.add_argument("--markdown", action="store_true", help="then each kind's ending at each phase as a markdown table")
    q.set_defaults(func=_lazy("faults", "faults_bench"))


def _guardian(bench_sub) -> None:
    q = bench_sub.add_parser(
        "guardian",
        help="kill -9 of a hardware run over the emulators: wall seconds until its guardian has the output off",
    )
    q.add_argument("--runs", type=int, default=5, help="runs killed, to take the median of (default 5)")
    q.add_argument(
        "--time-scale", type=float, default=25.0, help="the emulated world's speed-up (default 25, as the tests)"
    )
    q.set_defaults(func=_lazy("guardian", "guardian_bench"))


def _night(bench_sub) -> None:
    q = bench_sub.add_parser("night", help="a whole campaign over the emulators with faults about once a lab hour")
    q.add_argument(
        "--protocol",
        default="fig3_frequency_sweep",
        help="protocol file or shipped name (default fig3_frequency_sweep: 61 points x 5 x 120 s)",
    )
    q.add_argument("--time-scale", type=float, default=100.0, help="emulated world speed-up (default 100)")
    q.add_argument("--faults-per-hour", type=float, default=1.0, help="faults per lab hour (default 1; 0: none)")
    q.add_argument("--seed", type=int, default=1, help="draws the faults and seeds the emulators (default 1)")
    q.add_argument(
        "--reference",
        choices=("emulated", "sim"),
        default="emulated",
        help="the clean run to compare with (default emulated: a clean run over fresh emulators at the "
        "same time scale; sim: the simulated backend's, quicker)",
    )
    q.add_argument(
        "--skip-point-on-sensor-fault",
        action="store_true",
        help="the rig file's policy goes on after a sensor fault: draw the sensor faults too",
    )
    q.add_argument("--out", help="keep the run folders here (default: a temporary folder, removed)")
    q.set_defaults(func=_lazy("night", "night_bench"))


def _timescale(bench_sub) -> None:
    q = bench_sub.add_parser(
        "timescale",
        help="the largest labflux emulate --time-scale this machine keeps, with a client streaming the balance",
    )
    q.add_argument("--scales", default="5,10,25,50,100", help="comma-separated time scales (default 5,10,25,50,100)")
    q.add_argument("--seconds", type=float, default=12.0, help="wall seconds a scale (default 12)")
    q.add_argument("--busy", type=int, default=0, metavar="N", help="run N CPU-bound processes beside the bench")
    q.set_defaults(func=_lazy("timescale", "timescale_bench"))


def _emulated_flux(bench_sub) -> None:
    q = bench_sub.add_parser(
        "emulated-flux",
        help="the quick start over the emulated balances against the simulated backend, beside busy processes",
    )
    q.add_argument("--runs", type=int, default=5, help="runs over fresh emulators (default 5)")
    q.add_argument("--busy", type=int, default=0, metavar="N", help="run N CPU-bound processes beside the bench")
    q.add_argument("--balances", default="mtsics,sbi", help="comma-separated balances (default mtsics,sbi)")
    q.add_argument("--time-scale", type=float, default=10.0, help="the emulated world's speed-up (default 10)")
    q.add_argument("--acquisition-s", type=float, default=10.0, help="seconds a repeat (default 10)")
    q.add_argument("--repeats", type=int, default=2, help="repeats a point (default 2)")
    q.set_defaults(func=_lazy("emulated_flux", "emulated_flux_bench"))


def _serve(bench_sub) -> None:
    q = bench_sub.add_parser(
        "serve", help="labflux serve pressed: API latency with idle connections and open list streams"
    )
    q.add_argument("--runs", type=int, default=200, help="run folders served (default 200)")
    q.add_argument("--idle", type=int, default=1000, help="idle connections without the token (default 1000)")
    q.add_argument("--streams", type=int, default=100, help="open list streams (default 100)")
    q.add_argument("--calls", type=int, default=5, help="timed API calls a case; the median is reported (default 5)")
    q.add_argument("--nofile", type=int, help="run the server under this open-file limit (e.g. 1024, a stock default)")
    q.set_defaults(func=_lazy("serve", "serve_bench"))


def _dem(bench_sub) -> None:
    p = bench_sub.add_parser("dem", help="DEM benchmarks: throughput, error, stress")
    sub = p.add_subparsers(dest="dem_bench", metavar="WHICH")

    t = sub.add_parser("throughput", help="particle-steps/s on the LIGGGHTS settled-bed scene (and LIGGGHTS beside it)")
    t.add_argument("--threads", type=int, default=None, help="threads (default: 1 and 2)")
    t.add_argument("--steps", type=int, default=5000, help="timed steps (default 5000, as LIGGGHTS's time.in)")
    t.add_argument("--repeats", type=int, default=3, help="repeats, interleaved with LIGGGHTS; medians reported")
    t.add_argument("--scene", default=str(scenes_dir() / "liggghts_settled_bed.toml"))
    t.add_argument("--no-liggghts", action="store_true", help="skip the LIGGGHTS side-by-side run")
    t.add_argument(
        "--busy",
        type=int,
        default=0,
        metavar="N",
        help="run N CPU-bound processes beside it and compare the default threads, 1 thread and all cores",
    )
    t.add_argument("--json", action="store_true", help="one JSON object")
    t.set_defaults(func=_lazy("dem_throughput", "run"))

    e = sub.add_parser("error", help="Phi0's error against a converged reference vs dt, domain and time; PNG")
    e.add_argument("--out", default="dem_error.png", help="PNG of run time against error")
    e.add_argument("--threads", type=int, default=None)
    e.add_argument("--quick", action="store_true", help="a smaller sweep (minutes)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_lazy("dem_error", "run"))

    s = sub.add_parser(
        "stress", help="dt sweep to the refusal limit, Gamma = 10 at 15 Hz, 400 Hz at Gamma = 1.25, a long run"
    )
    s.add_argument("--threads", type=int, default=None)
    s.add_argument("--long-steps", type=int, default=200_000, help="steps of the long run")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_lazy("dem_stress", "run"))

    w = sub.add_parser("sweep", help="fresh scenes on 1, 2, ... Dask worker processes: wall time, speed-up")
    w.add_argument("--workers", default="1,2", help="worker counts to compare (default 1,2)")
    w.add_argument("--scenes", type=int, default=4, help="scenes per sweep (default 4)")
    w.add_argument("--grains", type=int, default=400, help="grains per scene (default 400)")
    w.add_argument("--flow-s", type=float, default=0.3, help="simulated flow per scene [s] (default 0.3)")
    w.add_argument("--json", action="store_true", help="one JSON list")
    w.set_defaults(func=_lazy("dem_sweep", "run"))

    b = sub.add_parser("beverloo", help="Phi0 through several holes (one material): fit C, k and the exponent; PNG")
    b.add_argument("scenes", nargs="+", metavar="SCENE", help="unvibrated scene files, one hole each, same [grains]")
    b.add_argument("--out", default="dem_beverloo.png", help="PNG of Phi0 against D with the fits ('' for none)")
    c = sub.add_parser("calibrate", help="Phi0 through one hole at several frictions against the paper's Beverloo law")
    c.add_argument("scenes", nargs="+", metavar="SCENE", help="unvibrated scene files, one hole, friction differs")
    for q in (b, c):
        q.add_argument("--threads", type=int, default=None, help="threads for scenes not in the result cache")
        q.add_argument("--recompute", action="store_true", help="simulate even the scenes whose result is cached")
        q.add_argument("--json", action="store_true", help="one JSON object")
    a = sub.add_parser(
        "alpha", help="the paper's alpha from the DEM: vibrated scenes on Dask, Phi/Phi0 fitted with the paper's law"
    )
    a.add_argument(
        "scenes",
        nargs="*",
        metavar="SCENE",
        help="one unvibrated scene and vibrated ones of the same grains and hole (default: the paper's beads, "
        "paper_beads/calibration_d0.91_mu0.15_D6.4.toml and paper_beads/vibrated_d0.91_mu0.15_D6.4_v*.toml)",
    )
    options.scene_executor(a, what="the scenes not in the result cache")
    a.add_argument(
        "--from-cache",
        action="store_true",
        help="compute nothing: the table from the results already in the cache, the missing scenes listed",
    )
    a.add_argument(
        "--vmax-max",
        type=float,
        default=None,
        metavar="M_S",
        help="the fit's cut on v_max in m/s (default 0.3, the paper's); every point is fitted too",
    )
    options.quiet(a)
    options.json_output(a)
    a.set_defaults(func=_lazy("dem_alpha", "run"))
    b.set_defaults(func=_lazy("dem_beverloo", "beverloo"))
    c.set_defaults(func=_lazy("dem_beverloo", "calibrate"))
    p.set_defaults(func=lambda args: p.print_help() or 2)
