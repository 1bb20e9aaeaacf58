"""A command imports what it uses: listing protocols or a dry run loads no fitting, no
data frames and no DEM engine (scipy.optimize, pandas, numba, pyarrow), so they answer at once."""

import json
import os
import subprocess
import sys

import pytest

from conftest import ROOT, sigint_default

HEAVY = ("scipy.optimize", "pandas", "numba", "pyarrow")

PROBE = """
import contextlib, io, json, sys
from labflux.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    rc = main(sys.argv[1:])
print(json.dumps({"rc": rc, "loaded": [m for m in %r if m in sys.modules]}))
""" % (HEAVY,)  # noqa: UP031 - the probe has braces of its own


def _loaded(*argv):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"}
    res = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=120,
                         env=env, cwd=ROOT, preexec_fn=sigint_default)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("argv", [("protocols", "list"), ("run", "quickstart", "--dry-run"),
                                  ("run", "alpha_adaptive", "--dry-run")])
def test_listing_and_dry_runs_load_no_fits_frames_or_dem(argv):
    out = _loaded(*argv)
    assert out["rc"] == 0
    assert out["loaded"] == []


def test_the_probe_sees_a_command_that_loads_them(tmp_path):
    out = _loaded("analyze", str(tmp_path / "no-such-run"))  # the analysis loads pandas, then refuses
    assert out["rc"] == 2 and "pandas" in out["loaded"]


def test_every_command_of_the_table_has_its_parser_and_is_loaded_alone():
    import argparse

    from labflux.cli import COMMANDS, build_parser

    sub = next(a for a in build_parser(None)._actions if isinstance(a, argparse._SubParsersAction))
    assert list(sub.choices) == [name for name, _, _ in COMMANDS]
    for name, parser in sub.choices.items():  # each configured: it runs something, or says how
        assert parser.get_default("func") is not None, name
    only_run = next(a for a in build_parser(["run", "x"])._actions if isinstance(a, argparse._SubParsersAction))
    assert only_run.choices["run"].get_default("func") is not None
    assert only_run.choices["simulate"].get_default("func") is None  # not configured: not imported


def test_a_run_no_fit_can_be_made_of_loads_no_frames_fits_or_fft(tmp_path):
    """quickstart's four points support no fit: the run writes and checks its data without
    pandas, scipy.optimize or scipy.fft (the end-of-run headline is not even attempted)."""
    out = _loaded("run", "quickstart", "--quiet", "--out", str(tmp_path))
    assert out["rc"] == 0
    assert not {"pandas", "scipy.optimize", "scipy.fft", "numba"} & set(out["loaded"])
    assert any(tmp_path.glob("quickstart-*/summary.parquet"))  # and it wrote its files (pyarrow)


def test_fits_within_reach_never_rules_out_a_fit_the_analysis_makes():
    """The run's shortcut may say "maybe" too often, never "no" for a run the analysis fits."""
    from labflux.analysis.fits.cuts import fits_within_reach

    def row(d_mm=0.91, hole_mm=6.4, vibrated=True, gamma=4.0, vmax=0.1, flux=4e-3):
        return {"grain_diameter_m": d_mm * 1e-3, "hole_diameter_m": hole_mm * 1e-3, "vibrated": vibrated,
                "gamma": gamma if vibrated else 0.0, "vmax_m_s": vmax if vibrated else 0.0, "flux_kg_s": flux}

    phi0 = row(vibrated=False)
    assert fits_within_reach([phi0, row(vmax=0.31), row(vmax=0.1), row(vmax=0.02)]) == []  # quickstart's
    assert fits_within_reach([phi0, row(vmax=0.3), row(vmax=0.1), row(vmax=0.02)]) == ["alpha"]  # at the cut
    assert fits_within_reach([phi0, row(gamma=1.99), row(), row()]) == []
    assert fits_within_reach([row(vibrated=False, hole_mm=h) for h in (4, 5, 6)]) == ["beverloo"]
    assert fits_within_reach([row(vibrated=False, hole_mm=h) for h in (4, 5)]) == []
    assert fits_within_reach([row(vibrated=False, hole_mm=5, flux=0.0) for _ in range(3)]) == []
    eight_fast = [row(vmax=0.5) for _ in range(8)]
    assert fits_within_reach([phi0, *eight_fast]) == ["collapse"]
    assert fits_within_reach([phi0, *eight_fast[:4], *(row(d_mm=2, vmax=0.5) for _ in range(4))]) == []
