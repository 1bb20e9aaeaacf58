"""``labflux bench emulated-flux``: the quick start over the emulated instruments (MT-SICS and SBI
autoprint, the balance lines dated by their cadence) against the simulated backend, beside
``--busy N`` CPU-bound processes: each point's Φ over the emulators as a ratio to the simulated
backend's, and whether it lies within 1.5 % or 2 σ (σ: the two means' standard error from the
repeats' scatter pooled over the points, ``_pooled_sigma_fraction``), for ``--runs`` runs (issue 34: at load 3-6 the stamps on arrival had given
−12 % at 60 Hz over MT-SICS and −16 % at 400 Hz over SBI).

Each run draws the simulated backend afresh (``--seed`` the run's number: one shared draw would
offset every run alike) and builds fresh emulators at ``--time-scale`` (seeded the same for
both balances: the two see the same world, so their difference is the timing's alone), then
runs the quick start over them as a user does (``labflux run --backend hardware``). The mean
ratio of each point over the runs, with its standard error, says whether any bias is left. The
machine's load average is printed before and after.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from labflux.bench.children import busy_processes, check_busy
from labflux.errors import UserError

#: the agreement asked: within this fraction of the simulated backend's Φ, or within 2 σ
WITHIN_FRACTION = 0.015
WITHIN_SIGMAS = 2.0


def _run_quickstart(out: Path, extra: list[str], acquisition_s: float, repeats: int):
    import pandas as pd

    from labflux.cli import main

    args = ["run", "quickstart", "--out", str(out), "--acquisition-s", f"{acquisition_s:g}"]
    args += ["--repeats", str(repeats), "--quiet", *extra]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
        rc = main(args)
    if rc != 0:
        raise UserError(f"the quick start ended with exit {rc}: {err.getvalue().strip()[-300:]}")
    return pd.read_csv(next(out.iterdir()) / "summary.csv")


def _pooled_sigma_fraction(hw, sim) -> float:
    """σ of the difference of a point's two means, as a fraction of Φ: each backend's relative
    repeat scatter pooled over its points (a point's 2 repeats alone give a poor one; the
    simulated rig's repeats scatter 1.5 %), over its repeats, in quadrature."""
    out = 0.0
    for table in (hw, sim):
        rel_var = float(((table["flux_std_kg_s"] / table["flux_kg_s"]) ** 2).mean())
        out += rel_var / float(table["n_repeats"].mean())
    return math.sqrt(out)


def _point_label(row) -> str:
    f = float(row["frequency_hz"])
    return f"{f:g} Hz" if math.isfinite(f) and f > 0 else "Φ0"


def emulated_flux_bench(args) -> int:
    from labflux.sim.emulated_rig import EmulatedRig

    check_busy(args.busy)
    if args.runs < 1:
        raise UserError(f"--runs must be at least 1 (got {args.runs})")
    balances = [b.strip() for b in args.balances.split(",") if b.strip()]
    for b in balances:
        if b not in ("mtsics", "sbi"):
            raise UserError(f"--balances: {b!r} is not a balance the emulators serve (mtsics, sbi)")
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory(prefix="labflux-bench-emulated-flux-") as tmp:
        root = Path(tmp)
        labels = [_point_label(r) for _, r in _run_quickstart(root / "sim0", [], 5.0, 1).iterrows()]
        print(
            f"quick start, {args.repeats} × {args.acquisition_s:g} s a point, emulators at × {args.time_scale:g}, "
            f"{args.busy} busy processes; Φ over the emulators / Φ simulated (* beyond 1.5 % and 2 σ)"
        )
        print(f"{'run':>4} {'balance':<8} " + " ".join(f"{x:>10}" for x in labels) + "      2 σ  within")
        passed = {b: 0 for b in balances}
        ratios: dict[str, list[list[float]]] = {b: [] for b in balances}
        with busy_processes(args.busy):
            for run in range(1, args.runs + 1):
                # the simulated backend's draw for this run (one shared draw would offset every run alike)
                sim = _run_quickstart(root / f"sim{run}", ["--seed", str(run)], args.acquisition_s, args.repeats)
                for balance in balances:
                    with EmulatedRig(time_scale=args.time_scale, seed=run, balance=balance, sbi_print="auto") as emu:
                        rig = emu.write_rig(root / f"{balance}{run}.toml")
                        hw = _run_quickstart(
                            root / f"{balance}{run}",
                            ["--backend", "hardware", "--rig", str(rig)],
                            args.acquisition_s,
                            args.repeats,
                        )
                    sigma = _pooled_sigma_fraction(hw, sim)
                    cells, ok, row = [], True, []
                    for (_, h), (_, s) in zip(hw.iterrows(), sim.iterrows()):
                        ratio = h["flux_kg_s"] / s["flux_kg_s"]
                        row.append(ratio)
                        good = abs(ratio - 1) <= max(WITHIN_FRACTION, WITHIN_SIGMAS * sigma)
                        ok &= bool(good)
                        cells.append(f"{ratio:9.4f}{' ' if good else '*'}")
                    passed[balance] += ok
                    ratios[balance].append(row)
                    print(
                        f"{run:>4} {balance:<8} "
                        + " ".join(cells)
                        + f"   {2 * sigma * 100:5.1f} %  {'yes' if ok else 'no'}",
                        flush=True,
                    )
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for balance in balances:
        table = np.array(ratios[balance])
        mean = " ".join(f"{m:9.4f} " for m in table.mean(axis=0))
        err = (
            " ".join(f"{e:9.4f} " for e in table.std(axis=0, ddof=1) / math.sqrt(len(table))) if len(table) > 1 else ""
        )
        print(f"mean {balance:<8} {mean}")
        if err:
            print(f"  ±  {balance:<8} {err}")
        print(f"{balance}: every point within 1.5 % or 2 σ in {passed[balance]} of {args.runs} runs")
    return 0
