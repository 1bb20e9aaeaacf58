"""The wheel installs whole: every package listed, one import name, shipped files found by name."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from conftest import ROOT, run_labflux
from labflux.errors import UserError
from labflux.shipped import protocols_dir, resolve_protocol, scenes_dir, shipped_protocols


def _package_dirs() -> dict[str, str]:
    """Import name → folder of every package in the tree, under pyproject's package-dir mapping."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    roots = {"labflux": "labflux", **config["package-dir"]}
    found = {}
    for name, folder in roots.items():
        base = ROOT / folder
        for init in base.rglob("__init__.py"):
            rel = init.parent.relative_to(base).parts
            if "__pycache__" in rel:
                continue
            found[".".join((name, *rel))] = str(init.parent.relative_to(ROOT))
    return found


def test_every_package_is_listed_for_the_wheel():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    missing = sorted(set(_package_dirs()) - listed)
    assert not missing, f"packages left out of pyproject.toml's [tool.setuptools] packages: {missing}"
    assert all(name.split(".")[0] == "labflux" for name in listed), "one top-level import name only"


def test_shipped_protocols_and_scenes_are_package_data():
    names = set(shipped_protocols())
    assert {"quickstart", "fig1_hole_diameter", "fig2_amplitude", "fig3_frequency_sweep", "fig4_grain_size"} <= names
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = config["package-data"]["labflux.protocols"]
    scenes = sorted(p.relative_to(protocols_dir()) for p in scenes_dir().rglob("*.toml"))
    assert scenes, "no shipped scenes"
    for rel in scenes:
        assert any(rel.match(pat) for pat in patterns), f"{rel} is not shipped by {patterns}"


def test_the_web_pages_and_their_plotting_library_are_package_data():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = config["package-data"]["labflux.web"]
    static = ROOT / "labflux" / "web"
    files = sorted(p.relative_to(static) for p in (static / "static").rglob("*") if p.is_file())
    assert any(f.name == "LICENSE" for f in files) and any(f.name == "uPlot.iife.min.js" for f in files)
    for rel in files:
        assert any(rel.match(pat) for pat in patterns), f"{rel} is not shipped by {patterns}"


def test_a_protocol_is_found_by_name_or_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_protocol("quickstart") == shipped_protocols()["quickstart"]
    assert resolve_protocol("quickstart.toml") == shipped_protocols()["quickstart"]
    assert resolve_protocol("protocols/quickstart.toml") == shipped_protocols()["quickstart"]
    mine = tmp_path / "quickstart.toml"
    mine.write_text("name = 'mine'\n")
    assert resolve_protocol("quickstart.toml").resolve() == mine  # a file on disk wins
    with pytest.raises(UserError, match="no shipped protocol of that name.*quickstart"):
        resolve_protocol("nosuch")


def test_protocols_list_and_copy(tmp_path):
    res = run_labflux("protocols", "list")
    assert res.returncode == 0, res.stderr
    for name in shipped_protocols():
        assert name in res.stdout
    assert "61" in res.stdout  # fig3's points
    adaptive = next(line for line in res.stdout.splitlines() if "alpha_adaptive" in line)
    assert "adaptive" in adaptive.split("alpha_adaptive", 1)[1] and "≤ 4 h 00 min" in adaptive  # its budget
    res = run_labflux("protocols", "copy", "quickstart", tmp_path)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "quickstart.toml").read_text() == shipped_protocols()["quickstart"].read_text()
    again = run_labflux("protocols", "copy", "quickstart", tmp_path)
    assert again.returncode == 2 and "--force" in again.stderr
    bad = run_labflux("protocols", "copy", "nosuch", tmp_path)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr


def test_a_scene_is_found_by_name_or_clone_path(tmp_path, monkeypatch):
    from labflux.shipped import resolve_scene, shipped_scenes
    from labflux.sim.dem.scene import load_scene

    monkeypatch.chdir(tmp_path)
    assert resolve_scene("liggghts_discharge") == shipped_scenes()["liggghts_discharge"]
    assert resolve_scene("protocols/scenes/paper_beads/calibration_d0.91_mu0.15_D6.4.toml") == \
        shipped_scenes()["calibration_d0.91_mu0.15_D6.4"]
    assert load_scene("liggghts_discharge").hash() == load_scene(shipped_scenes()["liggghts_discharge"]).hash()
    with pytest.raises(UserError, match="no_such_scene"):
        load_scene("no_such_scene")


# -- one tree: labflux.drivers and labflux.protocols are labflux's own -------------------------

#: A first clone's editable finder, as setuptools writes it: labflux.drivers and
#: labflux.protocols by name to FIRST's folders, after the path's own finder (and before this
#: environment's own editable finder, if it has one).
_FIRST_CLONES_FINDER = """
import importlib.machinery, importlib.util, sys
FIRST = sys.argv[1]

class EditableFinder:
    @staticmethod
    def find_spec(name, path=None, target=None):
        folder = {"labflux.drivers": "drivers", "labflux.protocols": "protocols"}.get(name)
        if folder:
            return importlib.util.spec_from_file_location(
                name, f"{FIRST}/{folder}/__init__.py", submodule_search_locations=[f"{FIRST}/{folder}"])

sys.meta_path.insert(sys.meta_path.index(importlib.machinery.PathFinder) + 1, EditableFinder)
"""


def _copy(tmp_path, layout: str) -> Path:
    """The tree as a second clone has it (``clone``: drivers/ and protocols/ beside labflux/) or as
    a wheel installs it (``wheel``: inside labflux/)."""
    import shutil

    root = tmp_path / layout
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "labflux", root / "labflux", ignore=ignore)
    inside = root / "labflux" if layout == "wheel" else root
    for folder in ("drivers", "protocols"):
        shutil.copytree(ROOT / folder, inside / folder, ignore=ignore)
    return root


def _python(root: Path, code: str, first: Path):
    import os
    import subprocess
    import sys

    from conftest import sigint_default

    env = {**os.environ, "PYTHONPATH": str(root), "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-c", _FIRST_CLONES_FINDER + code, str(first)], capture_output=True,
                          text=True, timeout=120, cwd=root, env=env, preexec_fn=sigint_default)


@pytest.mark.parametrize("package", ["labflux.drivers", "labflux.protocols"])
def test_a_second_clone_refuses_the_first_clones_drivers_and_protocols(tmp_path, package):
    second = _copy(tmp_path, "clone")
    res = _python(second, f"import {package}", first=ROOT)
    last = res.stderr.strip().splitlines()[-1]
    assert res.returncode == 1 and last.startswith("labflux.tree.OtherTreeError: ")
    assert f"{package} is {ROOT / package.split('.')[1]} but labflux is {second / 'labflux'}" in last
    assert f"in {second}, use a venv of its own with `pip install -e .` there" in last
    cli = _python(second, "from labflux.cli import main; sys.exit(main(['protocols', 'list']))", first=ROOT)
    assert cli.returncode == 2 and cli.stderr.count("\n") == 1 and "Traceback" not in cli.stderr
    assert cli.stderr.startswith(f"labflux: error: labflux.protocols is {ROOT / 'protocols'} but labflux is")
    drivers = _python(second, "from labflux.cli import main; sys.exit(main(['instrument', 'drivers']))", first=ROOT)
    assert drivers.returncode == 2 and drivers.stderr.count("\n") == 1  # refused while the parser is built


def test_a_wheel_and_a_clone_with_its_own_install_pass(tmp_path):
    check = ("import labflux.drivers.registry, labflux.protocols\n"
             "from labflux.cli import main; sys.exit(main(['protocols', 'list']))")
    wheel = _copy(tmp_path, "wheel")  # drivers/ and protocols/ inside site-packages/labflux/, as the wheel has them
    res = _python(wheel, check, first=tmp_path / "nowhere")
    assert res.returncode == 0, res.stderr
    assert "quickstart" in res.stdout
    clone = _copy(tmp_path, "clone")  # a clone whose editable install is its own
    res = _python(clone, check, first=clone)
    assert res.returncode == 0, res.stderr


# -- Python started in the folder that holds the clone (issue 31) -------------------------------


@pytest.mark.timeout(120)
def test_python_started_beside_a_clone_named_labflux_imports_the_package_not_the_folder(tmp_path):
    # `cd ..; python`: the clone's folder named labflux came first on the path and was an empty
    # namespace package (AttributeError: module 'labflux' has no attribute 'run')
    import os
    import subprocess
    import sys

    from conftest import sigint_default

    parent = tmp_path / "parent"
    parent.mkdir()
    (parent / "labflux").symlink_to(ROOT, target_is_directory=True)  # the clone, as `git clone` names it
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    code = ("import labflux, labflux.drivers.registry, labflux.protocols\n"
            "print(labflux.__file__)\n"
            "print(labflux.run.__module__, labflux.load_protocol('quickstart').name)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=parent,
                         env=env, preexec_fn=sigint_default)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines() == [str(parent / "labflux" / "labflux" / "__init__.py"), "labflux.api quickstart"]
    cli = subprocess.run([sys.executable, "-m", "labflux.cli", "protocols", "list"], capture_output=True, text=True,
                         timeout=120, cwd=parent, env={**env, "COLUMNS": "200"}, preexec_fn=sigint_default)
    assert cli.returncode == 0 and "quickstart" in cli.stdout, cli.stderr
