"""What a run spends its CPU on, and what it must not spend it on (issue 34: the fig3 campaign's
CPU time), with what a user relies on still checked.

A small fittable protocol runs on the simulated rig in this process, then the closing headline
is made of its folder, as ``labflux run`` does at its end.
"""

from __future__ import annotations

import pytest

from labflux import provenance
from labflux.analysis.headline import headline_text
from labflux.errors import DataError
from labflux.protocol.plan import make_plan
from labflux.protocol.spec import load_protocol
from labflux.running.manifest import new_manifest
from labflux.running.runner import Runner
from labflux.sim.rig import build_sim_rig
from labflux.store import RunStore, integrity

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
    path = tmp_path / "cpu.toml"
    path.write_text(PROTOCOL)
    protocol = load_protocol(str(path))
    rig = build_sim_rig()
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(tmp_path / "out", protocol.name, new_manifest(plan, str(path), "test", rig, "continuum"))
    Runner(plan, rig, store).run()
    return store.run_dir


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
