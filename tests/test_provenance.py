"""Every number traceable, the code's part: what made a run is in its manifest (labflux's
version and its own commit with a dirty flag and the diff's hash, the dependencies, the host),
every data file names its run, and ``labflux analyze`` says when other code analyses it."""

import hashlib
import importlib.metadata
import json
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from conftest import run_child, sigint_default
from labflux import provenance
from labflux.cli import main
from labflux.store import read_mt, read_mt_metadata

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).parent / "fixtures"
QUICK = ["--acquisition-s", "10", "--repeats", "2", "--quiet"]


def _git(cwd: Path, *args: str) -> str:
    env = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}
    out = run_child(["git", *args], cwd=cwd, timeout=30, env={**env, "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def _repo(path: Path, files: dict[str, str]) -> Path:
    path.mkdir(parents=True)
    _git(path, "init", "-q")
    for name, text in files.items():
        (path / name).parent.mkdir(parents=True, exist_ok=True)
        (path / name).write_text(text)
    _git(path, "add", "-A")
    _git(path, "commit", "-qm", "first")
    return path


def _run(tmp_path: Path, *extra: str) -> Path:
    out = tmp_path / "runs"
    assert main(["run", "quickstart", "--out", str(out), *QUICK, *extra]) == 0
    (run,) = out.iterdir()
    return run


@pytest.mark.timeout(60)
def test_a_modified_tree_is_recorded_dirty_with_the_hash_of_its_diff(tmp_path):
    repo = _repo(tmp_path / "labflux-clone", {"labflux/__init__.py": "", "labflux/physics.py": "G = 9.81\n"})
    clean = provenance.source_state(repo / "labflux")
    assert clean == {"commit": _git(repo, "rev-parse", "HEAD"), "dirty": False, "diff_sha256": None, "untracked": []}

    (repo / "labflux" / "physics.py").write_text("G = 9.80665\n")  # a local edit: not the commit's physics
    edited = provenance.source_state(repo / "labflux")
    diff = subprocess.run(
        ["git", "diff", "HEAD", "--binary"], cwd=repo, capture_output=True, timeout=30, preexec_fn=sigint_default
    ).stdout
    assert edited["commit"] == clean["commit"] and edited["dirty"] is True
    assert edited["diff_sha256"] == hashlib.sha256(diff).hexdigest()

    (repo / "drivers").mkdir()
    (repo / "drivers" / "new_balance.py").write_text("X = 1\n")  # an untracked driver counts too
    (repo / "notes.txt").write_text("not the package's\n")  # ... a file outside the package's folders does not
    with_driver = provenance.source_state(repo / "labflux")
    assert with_driver["untracked"] == ["drivers/new_balance.py"]
    assert with_driver["diff_sha256"] not in (None, edited["diff_sha256"])

    (repo / "labflux" / "physics.py").write_text("G = 9.81\n")
    (repo / "drivers" / "new_balance.py").unlink()
    assert provenance.source_state(repo / "labflux")["dirty"] is False  # back as committed: clean again


@pytest.mark.timeout(60)
def test_a_clone_with_an_edit_records_it_in_its_own_process(tmp_path):
    """The same through the package as Python imports it: a clone of this tree, edited."""
    clone = tmp_path / "clone"
    assert run_child(["git", "clone", "-q", str(ROOT), str(clone)], timeout=60).returncode == 0
    (clone / "labflux" / "physics.py").write_text((clone / "labflux" / "physics.py").read_text() + "\n# edited\n")
    code = "import json, labflux.provenance as p; print(json.dumps(p.collect()))"
    out = run_child([sys.executable, "-c", code], cwd=clone, env={"PYTHONPATH": str(clone), "PATH": "/usr/bin:/bin"})
    recorded = json.loads(out.stdout)
    assert recorded["source"]["commit"] == _git(clone, "rev-parse", "HEAD")
    assert recorded["source"]["dirty"] is True and len(recorded["source"]["diff_sha256"]) == 64


@pytest.mark.timeout(60)
def test_labflux_installed_inside_another_repository_records_no_foreign_commit(tmp_path):
    lab = _repo(tmp_path / "lab", {"README": "the lab's own repository\n"})
    site = lab / ".venv" / "lib" / "site-packages"
    shutil.copytree(ROOT / "labflux", site / "labflux", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "drivers", site / "labflux" / "drivers", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "protocols", site / "labflux" / "protocols")  # as a wheel lays them out
    assert provenance.source_state(site / "labflux") is None
    _git(lab, "add", "-f", ".venv")  # even a venv committed into the lab's repository is not labflux's checkout
    _git(lab, "commit", "-qm", "venv")
    assert provenance.source_state(site / "labflux") is None

    out = tmp_path / "runs"
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    done = run_child(
        [sys.executable, "-m", "labflux.cli", "run", "quickstart", "--out", str(out), *QUICK], cwd=lab, env=env
    )
    assert done.returncode == 0, done.stderr
    (run,) = out.iterdir()
    manifest = json.loads((run / "manifest.json").read_text())
    lab_commit = _git(lab, "rev-parse", "HEAD")
    assert manifest["commit"] is None and manifest["provenance"]["source"] is None
    assert lab_commit not in (run / "manifest.json").read_text()
    assert read_mt_metadata(run / "data" / "p000_r00.parquet")["labflux_commit"] is None


@pytest.mark.timeout(60)
def test_the_manifest_records_every_dependency_python_and_the_host(tmp_path):
    run = _run(tmp_path)
    manifest = json.loads((run / "manifest.json").read_text())
    p = manifest["provenance"]
    for name in ("numpy", "scipy", "numba", "llvmlite", "pandas", "pyarrow", "pydantic"):
        assert p["dependencies"][name] == importlib.metadata.version(name)
    assert set(p["dependencies"]) == set(provenance.NUMERIC_DEPENDENCIES)
    assert p["python"]["version"] == platform.python_version()
    assert p["host"]["cpu"] and p["host"]["machine"] == platform.machine()
    assert p["labflux_version"] == manifest["labflux_version"]
    assert p["source"] == provenance.source_state()  # this checkout as it is
    assert manifest["commit"] == p["source"]["commit"]


@pytest.mark.timeout(60)
def test_a_copied_mt_file_names_its_run_and_carries_units(tmp_path):
    run = _run(tmp_path)
    manifest = json.loads((run / "manifest.json").read_text())
    copies = tmp_path / "copied"
    copies.mkdir()
    for suffix in (".parquet", ".csv"):
        shutil.copy(run / "data" / f"p001_r01{suffix}", copies / f"some_name{suffix}")
    for path in copies.iterdir():
        frame, meta = read_mt(path)
        assert meta["run_id"] == run.name == manifest["run_id"]
        assert meta["labflux_version"] == manifest["labflux_version"]
        assert meta["labflux_commit"] == manifest["commit"]
        assert meta["labflux_diff_sha256"] == (manifest["provenance"]["source"] or {}).get("diff_sha256")
        assert meta["units"]["mass_kg"] == "kg" and meta["mt_schema"] == 2 and len(frame) > 0
    schema = pq.read_schema(copies / "some_name.parquet")
    assert {f.name: f.metadata[b"unit"].decode() for f in schema} == {
        "t_s": "s",
        "mass_kg": "kg",
        "stable": "",
        "gamma_a": "1",
        "gamma_b": "1",
        "gamma_t_s": "s",
    }
    summary = pq.read_schema(run / "summary.parquet")
    meta = json.loads(summary.metadata[b"labflux"])
    assert meta["run_id"] == run.name and meta["labflux_commit"] == manifest["commit"] and meta["summary_schema"] == 2
    assert summary.field("flux_kg_s").metadata[b"unit"] == b"kg/s"
    assert summary.field("frequency_hz").metadata[b"unit"] == b"Hz"
    assert main(["verify", str(run)]) == 0


def test_an_old_mt_file_without_the_identity_still_reads():
    (old,) = [p for p in (FIXTURES / "old_run").iterdir() if p.is_dir()]
    frame, meta = read_mt(old / "data" / "p000_r00.parquet")
    assert "run_id" not in meta and "mt_schema" not in meta and len(frame) > 0  # schema 1: no identity, same data


@pytest.mark.timeout(90)
def test_analyze_says_when_the_code_that_analyses_differs(tmp_path, capsys, monkeypatch):
    run = _run(tmp_path)
    capsys.readouterr()
    assert main(["analyze", str(run), "--no-mt-figures", "--out", str(tmp_path / "a")]) == 0
    assert "acquired by other code" not in capsys.readouterr().err  # the same code: nothing to say

    acquired = provenance.current_code()
    edited = {**acquired, "dirty": True, "diff_sha256": "f" * 64}
    monkeypatch.setattr(provenance, "current_code", lambda: edited)
    assert main(["analyze", str(run), "--no-mt-figures", "--out", str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err
    assert f"{run.name} was acquired by other code than analyses it: uncommitted changes" in err
    assert "diff ffffffffffff analyse" in err
    fits = json.loads((tmp_path / "b" / "fits.json").read_text())
    assert fits["runs"][0]["code_differences"] and fits["analysed_by"] == edited
    assert "acquired by other code" in (tmp_path / "b" / "report.md").read_text()

    monkeypatch.setattr(provenance, "current_code", lambda: {**acquired, "labflux_version": "9.9"})
    assert main(["analyze", str(run), "--no-mt-figures", "--out", str(tmp_path / "c")]) == 0
    assert f"labflux {acquired['labflux_version']} acquired, 9.9 analyses" in capsys.readouterr().err


@pytest.mark.timeout(90)
def test_analyze_names_an_old_runs_other_commit(tmp_path, capsys):
    old = tmp_path / "old"
    shutil.copytree(FIXTURES / "old_run", old)
    (run,) = old.iterdir()
    main(["analyze", str(run), "--no-mt-figures", "--out", str(tmp_path / "a")])
    assert "commit 43c11640de5b acquired" in capsys.readouterr().err


@pytest.mark.timeout(120)
def test_a_resume_records_its_own_code_and_its_files_name_it(tmp_path, capsys):
    """The old fixture run (labflux at 43c1164), resumed by this code: the manifest keeps the
    start's code and adds the resume's; the files the resume wrote name this code, not the old."""
    (src,) = [p for p in (FIXTURES / "old_run").iterdir() if p.is_dir()]
    run = tmp_path / src.name
    shutil.copytree(src, run)
    protocol = FIXTURES / "old_run.toml"
    assert main(["run", str(protocol), "--acquisition-s", "20", "--resume", str(run), "--quiet"]) == 0
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["commit"].startswith("43c1164") and "provenance" not in manifest  # the start's, as it was
    (resume,) = manifest["resumes"]
    assert resume["provenance"]["source"] == provenance.source_state()
    assert resume["calibrations"] == {"certificates": [], "checks": []}  # the simulated rig: nothing calibrated
    now = (provenance.source_state() or {}).get("commit")
    assert read_mt_metadata(run / "data" / "p002_r01.parquet")["labflux_commit"] == now  # written by the resume
    assert "labflux_commit" not in read_mt_metadata(run / "data" / "p000_r00.parquet")  # written by the old code
    capsys.readouterr()
    main(["analyze", str(run), "--no-mt-figures", "--out", str(tmp_path / "a")])
    assert "commit 43c11640de5b acquired" in capsys.readouterr().err
