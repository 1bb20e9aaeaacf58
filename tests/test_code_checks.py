"""The code checks of pyproject.toml: ruff's lint and format, and mypy, each clean.

Each runs as a child of this interpreter (``python -m ruff``, ``python -m mypy``: the test
extra's), in the repository root, so it reads the same configuration as a person typing the
command there; a failure shows the tool's own report. Their caches (.ruff_cache/, .mypy_cache/)
make a second run fast; a fresh clone pays mypy's first run (docs/testing.md has the times).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

from conftest import ROOT, sigint_default

#: what ruff lints and what it formats: the code and, for the lint, the tests too
LINTED = ("labflux", "drivers", "tests", "docs/generate.py")
FORMATTED = ("labflux", "drivers", "docs/generate.py")

def _run(module: str, *args: str, timeout_s: float) -> subprocess.CompletedProcess:
    if importlib.util.find_spec(module) is None:
        pytest.fail(f"{module} is not installed: pip install -e '.[test]' installs it")
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout_s, preexec_fn=sigint_default)


def _report(res: subprocess.CompletedProcess) -> str:
    return f"exit {res.returncode}\n{res.stdout}{res.stderr}"


def test_ruff_finds_nothing():
    res = _run("ruff", "check", "--output-format", "concise", *LINTED, timeout_s=120)
    assert res.returncode == 0, _report(res)


def test_the_code_is_formatted():
    res = _run("ruff", "format", "--check", *FORMATTED, timeout_s=120)
    assert res.returncode == 0, _report(res)


@pytest.mark.timeout(600)
def test_mypy_finds_nothing():
    # what it checks and how strictly: pyproject.toml's [tool.mypy]
    res = _run("mypy", timeout_s=540)
    assert res.returncode == 0, _report(res)
    assert "Success: no issues found" in res.stdout, _report(res)
