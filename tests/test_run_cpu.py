"""What a run spends its CPU on, and what it must not spend it on (issue 34: the fig3 campaign's
CPU time), with what a user relies on still checked.

A small fittable protocol runs on the simulated rig in this process, then the closing headline
is made of its folder, as ``labflux run`` does at its end.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import run_on_the_sim_rig
from labflux import provenance
from labflux.analysis.headline import headline_text
from labflux.analysis.quality import outlier_finding
from labflux.errors import DataError
from labflux.rigspec import QualitySpec
from labflux.store import integrity
from labflux.store.records import RepeatRecord

#: Φ0 and three vibrated points at Γ = 4 within the α fit's v_max cut: the headline fits α
PROTOCOL = """
name = "cpu"
seed = 3
acquisition_s = 20
repeats = 2

[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91

[[sweep]]
kind = "unvibrated"

[[sweep]]
kind = "frequency_gamma"
gammas = [4.0]
frequencies_hz = [40.0, 80.0, 160.0]
"""


def _run(tmp_path):
    return run_on_the_sim_rig(PROTOCOL, tmp_path, "cpu.toml")


@pytest.fixture
def fresh_provenance():
    """This process's look at its checkout forgotten, so the test sees each one made."""
    provenance._collected.cache_clear()
    provenance.current_code.cache_clear()
    yield
    provenance._collected.cache_clear()
    provenance.current_code.cache_clear()


@pytest.mark.timeout(120)
def test_a_run_and_its_headline_ask_git_and_the_installed_versions_once(tmp_path, monkeypatch, fresh_provenance):
    """The manifest's provenance and the headline's "which code analyses" are one look at the
    checkout (five git processes and 14 metadata reads), not one each."""
    looks = []
    real = provenance.source_state
    monkeypatch.setattr(provenance, "source_state", lambda *a, **k: looks.append(1) or real(*a, **k))
    run_dir = _run(tmp_path)
    assert "α =" in (headline_text(run_dir) or "")
    assert len(looks) == 1
    first = provenance.collect()
    first["source"] = "edited by a caller"
    assert provenance.collect()["source"] != "edited by a caller"  # each caller gets its own copy


@pytest.mark.timeout(120)
def test_the_headline_hashes_no_file_the_run_just_wrote_and_refuses_one_changed_since(tmp_path, monkeypatch):
    """The digests the run computed from the bytes it wrote are trusted while a file keeps its
    inode, size and mtime; a file changed after the run is hashed again and refused, named."""
    run_dir = _run(tmp_path)
    hashed = []
    real = integrity.file_digest
    monkeypatch.setattr(integrity, "file_digest", lambda path: hashed.append(path) or real(path))
    assert "α =" in (headline_text(run_dir) or "")
    assert hashed == []

    victim = run_dir / "data" / "p001_r01.csv"
    data = bytearray(victim.read_bytes())
    data[-3] = ord("7") if data[-3] != ord("7") else ord("8")  # a digit of the last row, same size
    victim.write_bytes(bytes(data))
    with pytest.raises(DataError, match="p001_r01.csv"):
        headline_text(run_dir)
    assert victim in hashed


def _outlier_sigmas_one_repeat_at_a_time(flux, err, floor_fraction):
    """The scatter gate's σ distances as it worked them out before, one repeat at a time."""
    n = len(flux)
    z = np.zeros(n)
    for i in range(n):
        others = np.delete(np.arange(n), i)
        ref = float(np.median(flux[others]))
        median_var = (math.pi / 2) * float(np.mean(err[others] ** 2)) / len(others)
        scatter_var = float(np.var(flux[others], ddof=1)) if len(others) > 1 else 0.0
        sigma = math.sqrt(err[i] ** 2 + median_var + scatter_var + (floor_fraction * ref) ** 2)
        z[i] = abs(flux[i] - ref) / sigma if sigma > 0 else (math.inf if flux[i] != ref else 0.0)
    return z


def test_the_scatter_gate_finds_the_same_outlier_at_the_same_sigmas_as_one_repeat_at_a_time():
    """The gate's numbers for a point are worked out in one pass over its repeats, to the bit
    the ones a repeat at a time gave (a redo decided, its σ in run.log and the journal)."""
    spec = QualitySpec()
    rng = np.random.default_rng(11)
    seen = 0
    for _ in range(3000):
        n = int(rng.integers(2, 9))
        flux = rng.normal(5e-3, float(rng.choice([1e-5, 1e-4, 1e-3])), n)
        err = np.abs(rng.normal(5e-5, 3e-5, n))
        records = [
            RepeatRecord(step=i, point=1, repeat=i, flux_kg_s=float(f), flux_stderr_kg_s=float(e))
            for i, (f, e) in enumerate(zip(flux, err))
        ]
        z = _outlier_sigmas_one_repeat_at_a_time(flux, err, spec.scatter_floor_fraction)
        found = outlier_finding(records, spec, 5e-3)
        if n > 2:
            worst = int(np.argmax(z))
            assert (found is None) == (not z[worst] > spec.scatter_sigmas)
            if found is not None:
                seen += 1
                assert (found.repeat, found.sigmas) == (worst, float(z[worst]))
    assert seen > 100  # the comparison saw outliers, not only quiet points
