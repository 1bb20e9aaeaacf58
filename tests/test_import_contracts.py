"""The house's layers are import-linter contracts (pyproject.toml): a crossing fails here."""

import json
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


def _as_installed(tmp_path: Path) -> Path:
    """The tree as a wheel lays it out (drivers/ as labflux/drivers), so imports of
    labflux.drivers.* are followed like any other."""
    root = tmp_path / "installed"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "labflux", root / "labflux", ignore=ignore)
    shutil.copytree(ROOT / "drivers", root / "labflux" / "drivers", ignore=ignore)
    return root


#: Prints the circles of the tree on PYTHONPATH as JSON: run in a child, because grimp finds a
#: package through the import system, and this process has the checkout's labflux imported.
_CIRCLES = """
import importlib.util, json, grimp
graph = grimp.build_graph("labflux", include_external_packages=False, cache_dir=None)
imports = {m: graph.find_modules_directly_imported_by(m) for m in graph.modules}

def reached(start):
    seen, todo = set(), [start]
    while todo:
        for m in imports[todo.pop()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return seen

reach = {m: reached(m) for m in imports}
circles, placed = [], set()
for m in sorted(imports):
    if m in reach[m] and m not in placed:
        circle = sorted(o for o in reach[m] if m in reach[o])
        placed.update(circle)
        circles.append(circle)
print(json.dumps({"package": importlib.util.find_spec("labflux").origin, "circles": circles}))
"""


def _import_circles(root: Path) -> list[list[str]]:
    """Each set of modules that import one another round a circle (any import: at the top, in a
    function or for type checking), sorted."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    res = subprocess.run([sys.executable, "-c", _CIRCLES], capture_output=True, text=True, timeout=120, cwd=root,
                         env=env, preexec_fn=sigint_default)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert Path(out["package"]).parent == root / "labflux"  # the copy was read, not the checkout
    return out["circles"]


def test_no_module_imports_round_a_circle(tmp_path):
    """A shared part lives below both of its users: a circle hidden in a function is a circle."""
    assert _import_circles(_as_installed(tmp_path)) == []


def test_a_circle_through_a_late_import_is_found(tmp_path):
    root = _as_installed(tmp_path)
    visa = root / "labflux" / "drivers" / "visa.py"
    visa.write_text(visa.read_text() + "\n\ndef _late():\n    from labflux.drivers.transport import open_transport\n")
    assert _import_circles(root) == [["labflux.drivers.transport", "labflux.drivers.visa"]]


def _readme_floors() -> dict[int, set[str]]:
    """docs/design.md's layout table: floor → the modules on it (``labflux/bench/`` → labflux.bench;
    a bare ``rigspec.py`` is labflux's)."""
    import re

    text = (ROOT / "docs" / "design.md").read_text()
    table = text[text.index("| floor | folder |"):].split("\n\n", 1)[0]
    floors: dict[int, set[str]] = {}
    for row in table.splitlines()[2:]:
        floor, folder = (cell.strip() for cell in row.strip("|").split("|")[:2])
        if not floor.isdigit():
            continue  # drivers/, protocols/, tests/: beside the floors
        for path in re.findall(r"`([^`]+)`", folder):
            path = path if path.startswith("labflux/") else f"labflux/{path}"
            floors.setdefault(int(floor), set()).add(path.removesuffix("/").removesuffix(".py").replace("/", "."))
    return floors


def test_the_readmes_layout_table_has_the_contracts_layers():
    """docs/design.md's floors are pyproject's layers, top down, module for module."""
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    (layers,) = [c["layers"] for c in config if c["type"] == "layers"]
    from_pyproject = {i + 1: {m.strip() for m in layer.split("|")} for i, layer in enumerate(layers)}
    assert _readme_floors() == from_pyproject
