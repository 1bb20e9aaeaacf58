"""`labflux export RUN --to nexus|ro-crate`: a run others can read with their own libraries (h5py
and nexusformat; rocrate), units on every dataset, the budget with the points, the run as a
Process Run, and the run folder still verified intact afterwards."""

import hashlib
import json
import math
import pathlib
import shutil
import sys

import numpy as np
import pytest

from conftest import run_labflux
from labflux.cli import main
from labflux.store import read_summary
from labflux.store.contract import BUDGET_COLUMNS, EXPORT_DIR_NAME

h5py = pytest.importorskip("h5py", reason="the export extra (h5py) is not installed: pip install 'labflux[export]'")
rocrate = pytest.importorskip(
    "rocrate", reason="the export extra (rocrate) is not installed: pip install 'labflux[export]'"
)

PROTOCOL = """
name = "export"
seed = 3
acquisition_s = 20
repeats = 2
[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91
[[sweep]]
kind = "frequency_gamma"
gammas = [3.0]
frequencies_hz = [40.0]
[[sweep]]
kind = "unvibrated"
"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    protocol = tmp / "export.toml"
    protocol.write_text(PROTOCOL)
    assert main(["run", str(protocol), "--out", str(tmp / "runs"), "--quiet"]) == 0
    (run,) = (tmp / "runs").iterdir()
    return run


def _journal_events(run: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()]


def test_the_nexus_file_opens_in_h5py_with_units_on_every_dataset(run_dir):
    assert main(["export", str(run_dir), "--to", "nexus"]) == 0
    path = run_dir / EXPORT_DIR_NAME / f"{run_dir.name}.nxs"
    datasets = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: datasets.setdefault(name, obj) if isinstance(obj, h5py.Dataset) else None)
        assert datasets
        missing = [name for name, ds in datasets.items() if not ds.attrs.get("units")]
        assert not missing, f"datasets without units: {missing}"
        entry = f["entry"]
        assert entry.attrs["NX_class"] == "NXentry" and entry.attrs["run_id"] == run_dir.name
        # an NXdata per repeat: m(t) against time, the fit as attributes, as the m(t) file has it
        repeats = sorted(k for k in entry if entry[k].attrs.get("signal") == "mass_kg")
        assert repeats == ["p000_r00", "p000_r01", "p001_r00", "p001_r01"]
        r = entry["p000_r01"]
        assert r.attrs["NX_class"] == "NXdata" and r.attrs["signal"] == "mass_kg" and r.attrs["axes"] == "t_s"
        assert r["mass_kg"].attrs["units"] == "kg" and r["t_s"].attrs["units"] == "s"
        mt = pd_read_mt(run_dir / "data" / "p000_r01.parquet")
        np.testing.assert_array_equal(r["mass_kg"][:], mt["mass_kg"].to_numpy())
        summary = read_summary(run_dir)
        assert r.attrs["flux_kg_s"] > 0 and math.isfinite(r.attrs["flux_stderr_kg_s"])
        # the points with their uncertainties
        pts = entry["points"]
        assert pts.attrs["signal"] == "flux_kg_s"
        assert pts["flux_kg_s"].attrs["units"] == "kg/s" and pts["frequency_hz"].attrs["units"] == "Hz"
        for column in BUDGET_COLUMNS:
            np.testing.assert_allclose(pts[column][:], summary[column].to_numpy(float))
        np.testing.assert_allclose(pts["flux_kg_s_errors"][:], summary["flux_u_kg_s"].to_numpy(float))
        assert pts["sens_hole_diameter_kg_s_m"].attrs["units"] == "kg/s/m"


def pd_read_mt(path):
    from labflux.store import read_mt

    return read_mt(path)[0]


def test_the_nexus_file_reads_as_nexus_with_the_points_as_its_default_plot(run_dir, tmp_path):
    nexus = pytest.importorskip("nexusformat.nexus", reason="nexusformat (the test extra) is not installed")
    out = tmp_path / "run.nxs"
    assert main(["export", str(run_dir), "--to", "nexus", "--out", str(out)]) == 0
    root = nexus.nxload(str(out))
    assert root.entry.nxclass == "NXentry" and root.entry.p001_r00.nxclass == "NXdata"
    assert root.plottable_data.nxpath == "/entry/points"
    assert root.entry.points.nxsignal.nxname == "flux_kg_s"
    assert root.entry.points.nxerrors.nxname == "flux_kg_s_errors"


def test_the_ro_crate_reads_back_with_rocrate_as_a_process_run(run_dir):
    from rocrate.rocrate import ROCrate

    assert main(["export", str(run_dir), "--to", "ro-crate"]) == 0
    path = run_dir / EXPORT_DIR_NAME / f"{run_dir.name}.crate"
    crate = ROCrate(path)
    root = crate.root_dataset
    assert "https://w3id.org/ro/wfrun/process/0.5" in json.dumps(root.properties())
    action = crate.get(f"#run-{run_dir.name}")
    assert action.type == "CreateAction"
    instruments = action["instrument"]
    software = next(e for e in instruments if e.type == "SoftwareApplication")
    assert software["name"] == "labflux" and software["softwareVersion"]
    protocol = next(e for e in instruments if "HowTo" in e.type)
    assert json.loads((path / protocol.id).read_text())["name"] == "export"  # the plan, resolved
    assert protocol in action["object"]
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert action["startTime"] == manifest["started_utc"] and action["endTime"] == manifest["finished_utc"]
    results = {e.id for e in action["result"]}
    assert {"manifest.json", "journal.jsonl", "summary.csv", "summary.parquet", "data/p001_r01.parquet"} <= results
    for e in action["result"]:
        if "sha256" in e.properties():  # each file with the digest the run journaled, and that is the file's
            assert hashlib.sha256((path / e.id).read_bytes()).hexdigest() == e["sha256"], e.id
    # the journal's operator steps (the simulated operator's prepare and refills) as actions
    done = [
        e for e in _journal_events(run_dir) if e["event"] == "step_done" and e.get("kind") not in ("acquire", "skipped")
    ]
    actions = [e for e in root["mentions"] if e.id.startswith("#operator-action-")]
    assert done and len(actions) == len(done)
    assert all(a["isPartOf"] is action or a["isPartOf"].id == action.id for a in actions)
    assert {a["endTime"] for a in actions} == {e["utc"] for e in done}
    assert any(e.type == "IndividualProduct" for e in instruments)


def test_operator_confirmations_are_actions_by_who_confirmed(run_dir, tmp_path):
    # a hardware run's journal: a step waited for and confirmed at the web page (records.OperatorConfirmed)
    from labflux.analysis.runs import load_run
    from labflux.export.ro_crate import write_ro_crate

    copy = tmp_path / run_dir.name
    shutil.copytree(run_dir, copy, ignore=shutil.ignore_patterns(EXPORT_DIR_NAME))
    from labflux.store import RunStore
    from labflux.store.records import Event

    store = RunStore.open_existing(copy)  # through the store's writer: the journal's hash chain holds
    store.journal(
        Event.OPERATOR_CONFIRMED, utc="2026-12-25T07:00:00+00:00", step=0, wait=1, by="web:alice", address="10.0.0.7"
    )
    store.close()
    write_ro_crate(load_run(copy), tmp_path / "crate")
    from rocrate.rocrate import ROCrate

    crate = ROCrate(tmp_path / "crate")
    (confirmed,) = [e for e in crate.get_entities() if str(e.get("name", "")).startswith("operator confirmed")]
    assert confirmed["agent"]["name"] == "the web:alice" and confirmed["endTime"] == "2026-12-25T07:00:00+00:00"


def test_verify_still_holds_and_says_what_the_export_folder_is(run_dir):
    assert main(["export", str(run_dir), "--to", "nexus", "--force"]) == 0
    res = run_labflux("verify", run_dir, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "intact" in res.stdout and f"{EXPORT_DIR_NAME}/" in res.stdout


def test_an_export_already_there_is_refused_in_one_line_and_force_replaces_it_whole(run_dir, capsys):
    assert main(["export", str(run_dir), "--to", "nexus", "--force"]) == 0
    path = run_dir / EXPORT_DIR_NAME / f"{run_dir.name}.nxs"
    before = path.stat().st_mtime_ns
    capsys.readouterr()
    assert main(["export", str(run_dir), "--to", "nexus"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "already there" in err and "--force" in err
    assert path.stat().st_mtime_ns == before
    assert main(["export", str(run_dir), "--to", "nexus", "--force"]) == 0
    assert not list(path.parent.glob(".*.part"))
    with h5py.File(path, "r") as f:
        assert "entry" in f


def test_a_folder_that_is_no_run_is_refused_in_one_line(tmp_path):
    res = run_labflux("export", tmp_path, "--to", "nexus", timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "not a run folder" in res.stderr and "Traceback" not in res.stderr


def test_without_the_extra_the_command_says_what_to_install(run_dir, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py: ImportError, as where it is not installed
    capsys.readouterr()
    assert main(["export", str(run_dir), "--to", "nexus", "--out", str(run_dir.parent / "none.nxs")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "labflux: error: labflux export needs h5py, which is not installed: pip install 'labflux[export]'"
    assert not (run_dir.parent / "none.nxs").exists()


def test_a_hardware_runs_instruments_carry_their_serial_numbers_and_certificates(run_dir, tmp_path):
    # the manifest of a hardware run as the backend and the calibration records write it
    # (labflux.backends.hardware: rig.instruments; labflux.calibration: calibrations.certificates)
    from rocrate.rocrate import ROCrate

    from labflux.analysis.runs import load_run
    from labflux.export.ro_crate import write_ro_crate

    run = load_run(run_dir)
    manifest = json.loads(json.dumps(run.manifest))
    manifest["backend"] = "hardware"
    manifest["rig"] = {
        "backend": "hardware",
        "config": {"sensors": [{"serial_number": "A1234", "sensitivity_mv_per_g": 100.3},
                               {"serial_number": "A1235", "sensitivity_mv_per_g": 99.1}]},
        "instruments": {"balance": {"model": "MS6002TS", "capacity_kg": 6.2, "serial_number": "B0042"},
                        "generator": {"manufacturer": "Keysight", "model": "33521B", "serial_number": "MY123",
                                      "firmware": "4.0"}},
    }
    manifest["calibrations"] = {"certificates": [
        {"role": "accelerometer_a", "certificate_id": "K-2026-17", "laboratory": "PTB", "calibrated": "2026-03-01",
         "due": "2027-03-01", "relative_standard_uncertainty": 0.005},
    ]}
    run.manifest = manifest
    write_ro_crate(run, tmp_path / "crate")
    crate = ROCrate(tmp_path / "crate")
    balance = crate.get("#instrument-balance")
    assert balance.type == "IndividualProduct" and balance["serialNumber"] == "B0042" and balance["model"] == "MS6002TS"
    assert crate.get("#instrument-generator")["manufacturer"] == "Keysight"
    sensor = crate.get("#instrument-accelerometer_a")
    assert sensor["serialNumber"] == "A1234"
    certificate = sensor["subjectOf"]
    assert certificate.type == "CreativeWork" and certificate["identifier"] == "K-2026-17"
    assert certificate["expires"] == "2027-03-01" and certificate["about"].id == sensor.id
    action = crate.get(f"#run-{run_dir.name}")
    assert {e.id for e in action["instrument"]} >= {"#instrument-balance", "#instrument-accelerometer_a"}
    assert crate.get("#instrument-rig") is None  # no stand-in for a rig that named its instruments


def test_an_export_that_fails_midway_leaves_the_one_before_and_no_part(run_dir, monkeypatch, capsys):
    import labflux.export.nexus as nexus

    assert main(["export", str(run_dir), "--to", "nexus", "--force"]) == 0
    path = run_dir / EXPORT_DIR_NAME / f"{run_dir.name}.nxs"
    before = path.read_bytes()

    def disk_full(run, target):
        target.write_bytes(b"half an HDF5 file")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(nexus, "write_nexus", disk_full)
    capsys.readouterr()
    assert main(["export", str(run_dir), "--to", "nexus", "--force"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "No space left on device" in err and str(path) in err
    assert path.read_bytes() == before
    assert not list(path.parent.glob(".*.part"))


def test_an_old_interrupted_run_exports_with_its_budget_worked_out(tmp_path):
    # the old-run fixture (a schema 1 journal, a summary before the budget, interrupted): both exports
    from rocrate.rocrate import ROCrate

    shutil.copytree(pathlib.Path(__file__).parent / "fixtures" / "old_run", tmp_path / "old")
    (old,) = (tmp_path / "old").iterdir()
    assert main(["export", str(old), "--to", "nexus", "--out", str(tmp_path / "old.nxs")]) == 0
    with h5py.File(tmp_path / "old.nxs", "r") as f:
        u = f["entry/points/flux_u_kg_s"][:]
        assert np.isfinite(u[:2]).all() and np.isnan(u[2])  # its third point was never acquired
        assert f["entry/points/flux_u_kg_s"].attrs["units"] == "kg/s"
    assert main(["export", str(old), "--to", "ro-crate", "--out", str(tmp_path / "old.crate")]) == 0
    action = ROCrate(tmp_path / "old.crate").get(f"#run-{old.name}")
    assert action["actionStatus"] == "FailedActionStatus" and "interrupted" in action["description"]
    assert not (old / EXPORT_DIR_NAME).exists()  # --out: nothing written into the run folder
