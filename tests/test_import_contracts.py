"""The house's layers are import-linter contracts (pyproject.toml): a crossing fails here."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import ROOT, sigint_default

#: ``lint-imports`` of this interpreter's import-linter (its console script, wherever it is installed)
LINT_IMPORTS = [sys.executable, "-c", "from importlinter.cli import lint_imports_command; lint_imports_command()"]


def _lint(root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(root)}  # drivers/ is checked as the package `drivers`
    return subprocess.run([*LINT_IMPORTS, "--no-cache", "--config", str(root / "pyproject.toml")],
                          capture_output=True, text=True, timeout=120, cwd=root, env=env, preexec_fn=sigint_default)


def test_the_contracts_hold():
    res = _lint(ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout


def _copy_of_the_house(tmp_path: Path) -> Path:
    root = tmp_path / "house"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for folder in ("labflux", "drivers"):
        shutil.copytree(ROOT / folder, root / folder, ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", root / "pyproject.toml")
    return root


def test_planning_that_imports_running_breaks_a_contract(tmp_path):
    root = _copy_of_the_house(tmp_path)
    spec = root / "labflux" / "protocol" / "spec.py"
    spec.write_text(spec.read_text() + "\nfrom labflux.running import runner  # a crossing\n")
    res = _lint(root)
    assert res.returncode != 0
    assert "Planning never imports running" in res.stdout and "BROKEN" in res.stdout


def test_safety_that_imports_running_breaks_a_contract(tmp_path):
    root = _copy_of_the_house(tmp_path)
    watchdog = root / "labflux" / "safety" / "watchdog.py"
    watchdog.write_text(watchdog.read_text() + "\nfrom labflux.running import runlog  # a crossing\n")
    res = _lint(root)
    out = res.stdout.replace("\n", " ")
    assert res.returncode != 0
    assert "Safety knows the store, the roles and the drivers" in out and "the simulator BROKEN" in out


def test_a_driver_that_imports_the_simulator_breaks_a_contract(tmp_path):
    root = _copy_of_the_house(tmp_path)
    scpi = root / "drivers" / "scpi.py"
    scpi.write_text(scpi.read_text() + "\nimport labflux.sim.world  # a crossing\n")
    res = _lint(root)
    assert res.returncode != 0 and "Drivers know the roles and the errors only BROKEN" in res.stdout.replace("\n", " ")


#: The modules of labflux/ that may import the drivers (installed as labflux.drivers from
#: drivers/, which import-linter cannot follow there): the hardware backend, the instrument
#: commands, the emergency off and the emulated rig.
MAY_IMPORT_DRIVERS = ("labflux/backends/hardware.py", "labflux/backends/hardware_config.py",
                      "labflux/backends/operators.py", "labflux/cli/instrument/", "labflux/safety/emergency.py",
                      "labflux/sim/emulated_rig.py")


def _imports_of_drivers(root: Path) -> list[str]:
    import ast

    found = []
    for path in sorted((root / "labflux").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n == "labflux.drivers" or n.startswith("labflux.drivers.") for n in names):
                found.append(f"{path.relative_to(root)}:{node.lineno}")
    return found


def test_only_the_hardware_side_imports_the_drivers():
    stray = [where for where in _imports_of_drivers(ROOT) if not where.startswith(MAY_IMPORT_DRIVERS)]
    assert stray == []


def test_a_stray_driver_import_is_found(tmp_path):
    root = _copy_of_the_house(tmp_path)
    runner = root / "labflux" / "running" / "runner.py"
    runner.write_text(runner.read_text() + "\nfrom labflux.drivers import registry  # a crossing\n")
    assert any(w.startswith("labflux/running/runner.py") for w in _imports_of_drivers(root))
