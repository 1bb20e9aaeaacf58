"""Mutation testing, one module at a time: ``python tests/mutation.py MODULE [MODULE ...]``.

A periodic check, not part of ``.ci/run`` (docs/testing.md). For each MODULE named below it
copies the repository's tracked files to ``build/mutation/MODULE``, points mutmut at that
module's source files and at the tests that guard them, runs ``mutmut run`` there and prints
mutants, killed, survived and the wall time (and the survivors' names, for ``mutmut show``).
``--list`` lists the modules. Needs the ``dev`` extra (``pip install -e '.[dev]'``).

This file is not a test (pytest collects ``test_*.py`` only).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: module → (source files to mutate, the tests that guard them)
MODULES: dict[str, tuple[list[str], list[str]]] = {
    "physics": (["labflux/physics.py"], ["tests/test_anchors.py", "tests/test_physics.py"]),
    "flux": (["labflux/analysis/flux.py", "labflux/analysis/repeats.py"],
             ["tests/test_flux_estimator.py", "tests/test_flux_honest.py"]),
    "envelope": (["labflux/rigspec.py"], ["tests/test_planner.py"]),
    "planner": (["labflux/protocol/plan.py", "labflux/protocol/inventory.py", "labflux/protocol/labtime.py"],
                ["tests/test_planner.py", "tests/test_labtime.py"]),
    "store": (["labflux/store/writer.py", "labflux/store/reader.py"],
              ["tests/test_store.py", "tests/test_watch.py", "tests/test_hardware_resume.py"]),
    "runner": (["labflux/running/runner.py", "labflux/running/acquisition.py", "labflux/running/resume.py",
                "labflux/running/recovery.py", "labflux/running/point_redo.py", "labflux/running/operator_steps.py",
                "labflux/running/shutdown.py"], ["tests/test_run.py"]),
    "parsers": (["drivers/mtsics.py", "drivers/scpi.py"], ["tests/test_drivers_mtsics.py", "tests/test_drivers_scpi.py"]),
    "control": (["labflux/control.py"], ["tests/test_control.py", "tests/test_safety.py"]),
    "recovery": (["labflux/backends/recovery.py"], ["tests/test_recovery_policy.py"]),
    "readings": (["drivers/sbi.py", "drivers/digitizer.py"],
                 ["tests/test_drivers_sbi.py", "tests/test_drivers_scpi.py", "tests/test_drivers_infiniivision.py",
                  "tests/test_fuzz_properties.py", "tests/test_emulator_variations.py", "tests/test_driver_readings.py",
                  # a whole quickstart over the emulators, statistical: a minute a mutant, and under load
                  # it failed mutmut's clean run once
                  "--deselect=tests/test_drivers_sbi.py::test_quickstart_over_sbi_gives_the_fluxes_of_mtsics_within_error_bars"]),
    "emulators": (["drivers/emulators/mtsics.py", "drivers/emulators/sbi.py", "drivers/emulators/scale.py",
                   "drivers/emulators/infiniivision.py", "drivers/emulators/generator.py"],
                  ["tests/test_fuzz_properties.py", "tests/test_emulator_variations.py", "tests/test_emulators.py",
                   "tests/test_drivers_mtsics.py", "tests/test_drivers_sbi.py", "tests/test_drivers_infiniivision.py"]),
}



def _copy_tree(dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    for name in files:
        src = ROOT / name
        if src.is_file() and not name.startswith("build/"):
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)


def _configure(dest: Path, sources: list[str], tests: list[str]) -> list[str]:
    """mutmut's settings in the copy's pyproject.toml; returns the paths it mutates there.

    drivers/ installs as labflux.drivers, and mutmut names a mutant by its file's path: in the
    copy drivers/ is moved to labflux/drivers/, so that path and the import name agree."""
    if any(s.startswith("drivers/") for s in sources):
        shutil.move(dest / "drivers", dest / "labflux" / "drivers")
        sources = [f"labflux/{s}" if s.startswith("drivers/") else s for s in sources]
    text = (dest / "pyproject.toml").read_text()
    text = re.sub(r"\n\[tool\.mutmut\][^\[]*", "\n", text)
    text += ("\n[tool.mutmut]\n"
             'source_paths = ["labflux/"]\n'
             f"only_mutate = {json.dumps(sources)}\n"
             'also_copy = ["protocols/"]\n'
             f"pytest_add_cli_args_test_selection = {json.dumps(tests)}\n"
             'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "-x"]\n')
    (dest / "pyproject.toml").write_text(text)
    return sources


def run_module(name: str, max_children: int, sample: str | None = None) -> dict:
    """One module's mutation run; ``sample``: an fnmatch pattern on the mutants' names (``*[05]``:
    those whose number ends in 0 or 5, a fifth), the others are neither run nor counted."""
    sources, tests = MODULES[name]
    dest = ROOT / "build" / "mutation" / name
    _copy_tree(dest)
    _configure(dest, sources, tests)
    env = {**os.environ, "PYTHONPATH": str(dest)}
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", str(max_children),
                    *([sample] if sample else [])], cwd=dest, env=env)
    wall_s = time.monotonic() - t0
    out = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"], cwd=dest, env=env,
                         capture_output=True, text=True).stdout
    status = dict(re.findall(r"^\s*(\S+): (\w[\w ]*)$", out, re.M))
    if sample:
        status = {m: s for m, s in status.items() if fnmatch.fnmatch(m, sample)}
    counts: dict[str, int] = {}
    for s in status.values():
        counts[s] = counts.get(s, 0) + 1
    survivors = sorted(m for m, s in status.items() if s in ("survived", "no tests"))
    total = len(status)
    killed = counts.get("killed", 0) + counts.get("timeout", 0)
    result = {"module": name, "sample": sample, "mutants": total, "killed": killed, "survived": len(survivors),
              "other": {k: v for k, v in counts.items() if k not in ("killed", "timeout", "survived", "no tests")},
              "wall_s": round(wall_s), "survivors": survivors}
    print(f"{name}{f' (sample {sample})' if sample else ''}: {total} mutants, {killed} killed ({100 * killed / max(total, 1):.0f} %), "
          f"{len(survivors)} survived, {wall_s:.0f} s", flush=True)
    for m in survivors:
        print(f"  survived: {m}")
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("modules", nargs="*", help=f"any of {', '.join(MODULES)} (default: all)")
    parser.add_argument("--list", action="store_true")
    parser.add_argument("--max-children", type=int, default=1,
                        help="parallel mutants (default 1: the development machine's 2 cores are shared)")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--sample", metavar="GLOB",
                        help="run only the mutants whose name matches (e.g. '*[05]': about a fifth)")
    args = parser.parse_args()
    if args.list:
        for name, (sources, tests) in MODULES.items():
            print(f"{name:9s} {' '.join(sources)}  <- {' '.join(tests)}")
        return 0
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown:
        print(f"unknown module(s) {', '.join(unknown)}; choose from {', '.join(MODULES)}", file=sys.stderr)
        return 2
    results = [run_module(m, args.max_children, args.sample) for m in (args.modules or MODULES)]
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
