"""The documentation's computed figures, written from the program so that they cannot go stale.

A block in a markdown file between ``<!-- generated: NAME -->`` and ``<!-- end generated -->`` is
the output of the generator NAME below. ``python docs/generate.py`` rewrites every block (the
quick ones; ``--all`` also runs the shipped figure protocols for the fit table and the figures in docs/img/,
about 30 s);
``--check`` writes nothing and exits 1 naming each stale block. ``tests/test_docs_current.py``
runs the check on the quick blocks, and ``tests/test_readme_fits.py`` compares the fit table with
the fits it computes.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"(<!-- generated: ([a-z0-9-]+) -->\n)(.*?)(<!-- end generated -->)", re.S)
#: the files that hold generated blocks
DOCUMENTS = ("README.md", "docs/user-guide.md", "docs/benchmarks.md", "docs/data.md")
#: the generators that run the figure protocols (slow): only with --all, or given their fits
SLOW = frozenset({"fits"})


def format_lab_time(s: float) -> str:
    from labflux.protocol.labtime import format_lab_time as fmt

    return fmt(s)


def _labflux(*args: str, cwd: Path | None = None) -> str:
    env = {**os.environ, "COLUMNS": "100", "NO_COLOR": "1", "TERM": "dumb"}
    done = subprocess.run(
        [sys.executable, "-m", "labflux.cli", *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=600
    )
    if done.returncode != 0:
        raise SystemExit(f"labflux {' '.join(args)} failed: {done.stderr.strip()}")
    return done.stdout


def protocols() -> str:
    """The shipped protocols as `labflux protocols list` plans them, as a markdown table."""
    from labflux.cli.protocols import shipped_rows

    lines = ["| name | points | lab time | of it acquiring | what it measures |", "|---|---|---|---|---|"]
    lines += [f"| `{r.name}` | {r.points} | {r.lab_time} | {r.acquiring} | {r.what} |" for r in shipped_rows()]
    return "\n".join(lines) + "\n"


def visits() -> str:
    """The shipped protocols' visits to the bench, each step when it is needed and batched."""
    from labflux.flux_model import ContinuumFluxModel
    from labflux.protocol.spec import load_protocol
    from labflux.protocol.visits import as_needed_and_batched
    from labflux.rigspec import RigSpec
    from labflux.shipped import shipped_protocols

    lines = [
        "| protocol | visits, each step when needed | visits, batched | a person's time, batched |",
        "|---|---|---|---|",
    ]
    for name, path in shipped_protocols().items():
        protocol = load_protocol(path)
        if any(s.kind == "vmax_adaptive" for s in protocol.sweeps):
            continue  # its visits follow the choices it makes as it runs
        before, after = as_needed_and_batched(protocol, RigSpec(), ContinuumFluxModel())
        lines.append(f"| `{name}` | {len(before.visits)} | {len(after.visits)} | {format_lab_time(after.person_s)} |")
    return "\n".join(lines) + "\n"


def summary_columns() -> str:
    """The summary's columns as the store's contract declares them."""
    from labflux.analysis.columns import columns_markdown
    from labflux.store.contract import SUMMARY_COLUMN_DEFS

    return columns_markdown(SUMMARY_COLUMN_DEFS).rstrip("\n") + "\n"


def points_columns() -> str:
    """analysis/points.csv's own columns as the analysis declares them."""
    from labflux.analysis.columns import POINTS_COLUMN_DEFS, columns_markdown

    return columns_markdown(POINTS_COLUMN_DEFS).rstrip("\n") + "\n"


def quickstart_points() -> str:
    """The points table `labflux run quickstart` prints at its end (seeded: the same every run)."""
    with tempfile.TemporaryDirectory() as out:
        text = _labflux("run", "quickstart", "--out", out)
    lines = text.splitlines()
    top = next(i for i, line in enumerate(lines) if line.startswith("┏"))
    bottom = next(i for i in range(top, len(lines)) if lines[i].startswith("└"))
    return "```\n" + "\n".join(lines[top : bottom + 1]) + "\n```\n"


def fits_table(fits: dict[str, dict]) -> str:
    """The user guide's fit table from each figure protocol's fits.json (analysed with defaults)."""
    fig1, fig3, fig4 = fits["fig1_hole_diameter"], fits["fig3_frequency_sweep"], fits["fig4_grain_size"]
    (alpha,) = fig3["alpha"]
    collapse = fig3["collapse"]
    alphas = sorted(fig4["alpha"], key=lambda a: a["grain_diameter_m"])
    slope = fig4["alpha_slope_per_mm"]
    return (
        "\n".join(
            [
                "| protocol | fit | paper |",
                "|---|---|---|",
                f"| fig1 | C = {fig1['C']['value']:.3f} ± {fig1['C']['stderr']:.3f}, "
                f"k = {fig1['k']['value']:.2f} ± {fig1['k']['stderr']:.2f} | 0.54 ± 0.03, 1.3 ± 0.2 |",
                f"| fig3 | α = {alpha['value']:.2f} ± {alpha['stderr']:.2f} (Γ ≥ {alpha['gamma_min']:g}, "
                f"v_max ≤ {alpha['vmax_max_m_s']:g} m/s, {alpha['n_points']} points) | 21.3 |",
                f"| fig4 | α/d = {slope['value']:.1f} ± {slope['stderr']:.1f} per mm (α = "
                + ", ".join(f"{a['value']:.1f}" for a in alphas)
                + " for "
                + ", ".join(f"{a['grain_diameter_m'] * 1e3:g}" for a in alphas)
                + " mm) | 23.4 ± 1.0 |",
                f"| fig3 | collapse scatter of Φ/Φ0 (Γ ≥ 2): v_max {collapse['vmax']['value']:.3f}, "
                f"A {collapse['amplitude']['value']:.3f}, Γ {collapse['gamma']['value']:.3f} | v_max collapses |",
            ]
        )
        + "\n"
    )


#: analysis figures the docs show: docs/img/NAME ← that protocol's analysis/NAME
FIGURES = {"fig3_flux_vs_A_vmax_gamma.png": "fig3_frequency_sweep"}


def run_figure_protocols() -> dict[str, dict]:
    """fits.json of fig1, fig3 and fig4 on the simulated rig, as a user makes them; the figures
    the docs show are copied into docs/img/ on the way."""
    fits = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("fig1_hole_diameter", "fig3_frequency_sweep", "fig4_grain_size"):
            out = Path(tmp) / name
            _labflux("run", name, "--out", str(out), "--quiet")
            (run,) = [p for p in out.iterdir() if p.is_dir()]
            _labflux("analyze", str(run), "--out", str(out / "analysis"), "--no-mt-figures")
            fits[name] = json.loads((out / "analysis" / "fits.json").read_text())
            for figure, protocol in FIGURES.items():
                if protocol == name:
                    (ROOT / "docs" / "img").mkdir(exist_ok=True)
                    (ROOT / "docs" / "img" / figure).write_bytes((out / "analysis" / figure).read_bytes())
    return fits


def generators(fits: dict[str, dict] | None = None) -> dict[str, Callable[[], str]]:
    table: dict[str, Callable[[], str]] = {
        "protocols": protocols,
        "quickstart-points": quickstart_points,
        "visits": visits,
        "summary-columns": summary_columns,
        "points-columns": points_columns,
    }
    if fits is not None:
        table["fits"] = lambda: fits_table(fits)
    return table


def blocks(path: Path) -> dict[str, str]:
    """NAME → the text now between the marks of block NAME in one file."""
    return {m.group(2): m.group(3) for m in BLOCK.finditer(path.read_text())}


def stale_blocks(names: set[str] | None = None, fits: dict[str, dict] | None = None, write: bool = False) -> list[str]:
    """'file: NAME' for each block whose text is not what its generator makes now (rewritten when write)."""
    made: dict[str, str] = {}
    table = generators(fits)
    stale = []
    for doc in DOCUMENTS:
        path = ROOT / doc
        text = path.read_text()

        def renew(m: re.Match[str], doc: str = doc) -> str:
            name = m.group(2)
            if name not in table or (names is not None and name not in names):
                return m.group(0)
            if name not in made:
                made[name] = table[name]()
            if made[name] != m.group(3):
                stale.append(f"{doc}: {name}")
            return m.group(1) + made[name] + m.group(4)

        new = BLOCK.sub(renew, text)
        if write and new != text:
            path.write_text(new)
    return stale


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 naming each stale block")
    parser.add_argument("--all", action="store_true", help="also the fit table (runs fig1, fig3 and fig4, ~30 s)")
    args = parser.parse_args()
    fits = run_figure_protocols() if args.all else None
    stale = stale_blocks(fits=fits, write=not args.check)
    for line in stale:
        print(("stale: " if args.check else "rewritten: ") + line)
    return 1 if (args.check and stale) else 0


if __name__ == "__main__":
    sys.exit(main())
