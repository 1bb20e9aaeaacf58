"""Every number traceable, the instruments' part: calibration certificates per serial number in
the rig file, an expired one stopping a hardware run in one line, the certificates in force in
the manifest, and the check weight and the back-to-back check catching a planted 2 %
miscalibration over the emulators."""

import datetime as dt
import json
import re
from pathlib import Path

import pytest

from labflux.backends.hardware import HardwareBackend, build_hardware_rig
from labflux.calibration import CalibrationRecords, Certificate, from_manifest
from labflux.cli import main
from labflux.errors import UserError
from labflux.hal import SettleCriteria
from labflux.sim.emulated_rig import EmulatedRig

QUICK = ["--acquisition-s", "5", "--repeats", "1", "--quiet"]
BALANCE_SERIAL = "B123456789"  # the emulated MT-SICS balance's (I4)


def _certificate(serial: str, quantity: str, value: float, due: str, cert_id: str, u: str) -> str:
    return f"""
[[calibration.certificates]]
serial_number = "{serial}"
quantity = "{quantity}"
certificate_id = "{cert_id}"
laboratory = "Calibration lab, D-K-00001"
calibrated = 2026-01-05
due = {due}
value = {value}
{u}
"""


def _calibration(sensor_due="2099-01-05", balance_due="2099-01-05", extra="", allow_expired=False) -> str:
    return (
        f"\n[calibration]\nallow_expired = {str(allow_expired).lower()}\n"
        + _certificate("EMU-A", "sensitivity", 100.0, sensor_due, "ACC-2026-A", "expanded_uncertainty = 1.2")
        + _certificate("EMU-B", "sensitivity", 100.0, "2099-01-05", "ACC-2026-B", "expanded_uncertainty = 1.2")
        + _certificate(BALANCE_SERIAL, "mass_scale", 1.0, balance_due, "BAL-2026", "standard_uncertainty = 2e-5")
        + extra
    )


CHECK_WEIGHT = '\n[calibration.check_weight]\nmass_g = 200.0\nweight_id = "F1 200 g no. 7"\n'
BACK_TO_BACK = '\n[calibration.back_to_back]\nreference_frequency_hz = 159.2\nreference_gamma = 1.0\nreference_id = "calibrator 394C06"\n'


def _rig(tmp_path: Path, emu: EmulatedRig, calibration: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(emu.rig_toml() + calibration)
    return path


def _hardware_run(tmp_path: Path, rig: Path) -> int:
    return main(
        ["run", "quickstart", "--backend", "hardware", "--rig", str(rig), "--out", str(tmp_path / "runs"), *QUICK]
    )


def _one_error_line(capsys) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("labflux: error: ") and "Traceback" not in lines[0], lines
    return lines[0]


def _never_driven(emu: EmulatedRig) -> None:
    assert not emu.generator.state.output
    assert not any(c.upper().startswith(("OUTP ON", "OUTP1 ON", "OUTPUT ON")) for c in emu.generator.log)


@pytest.fixture
def emulated():
    emu = EmulatedRig(time_scale=25.0, seed=4)
    yield emu
    emu.close()


# -- the records ------------------------------------------------------------------------------


def test_a_certificate_gives_its_standard_uncertainty_and_expires_after_its_due_day():
    cert = Certificate(
        serial_number="A1",
        quantity="sensitivity",
        certificate_id="C-1",
        laboratory="L",
        calibrated=dt.date(2026, 1, 5),
        due=dt.date(2027, 1, 5),
        value=100.0,
        expanded_uncertainty=1.2,
        coverage_factor=2.0,
    )
    assert cert.u == pytest.approx(0.6) and cert.relative_standard_uncertainty == pytest.approx(0.006)
    assert cert.unit == "mV/g" and cert.instrument == "accelerometer"
    assert not cert.expired_on(dt.date(2027, 1, 5)) and cert.expired_on(dt.date(2027, 1, 6))
    with pytest.raises(ValueError, match="one of standard_uncertainty or expanded_uncertainty"):
        Certificate(**{**cert.model_dump(), "standard_uncertainty": 0.5})
    with pytest.raises(ValueError, match="before calibrated"):
        Certificate(**{**cert.model_dump(), "due": dt.date(2025, 1, 1)})
    with pytest.raises(ValueError, match="two certificates for the accelerometer 'A1'"):
        CalibrationRecords(certificates=[cert, cert])


def test_rig_file_calibration_errors_are_one_line_naming_the_file_and_the_field(tmp_path, emulated):
    rig = _rig(tmp_path, emulated, _calibration().replace("value = 100.0", "value = 101.0", 1))
    with pytest.raises(
        UserError,
        match=r"rig\.toml: sensors\[0\]\.sensitivity_mv_per_g = 100 but the certificate "
        r"ACC-2026-A of EMU-A says 101 mV/g",
    ):
        HardwareBackend(rig)
    rig.write_text(emulated.rig_toml() + _calibration().replace("due = 2099-01-05", "due = 2020-01-01", 1))
    with pytest.raises(
        UserError, match=r"rig\.toml: calibration\.certificates\[0\]: due \(2020-01-01\) is before calibrated"
    ):
        HardwareBackend(rig)
    rig.write_text(emulated.rig_toml() + _calibration().replace('quantity = "mass_scale"', 'quantity = "mass"'))
    with pytest.raises(UserError, match=r"rig\.toml: calibration\.certificates\[2\]\.quantity"):
        HardwareBackend(rig)


def test_certificates_may_live_in_a_calibration_file_beside_the_rig_file(tmp_path, emulated):
    certs = _calibration().split("\n", 3)[3].replace("[[calibration.certificates]]", "[[certificates]]")
    (tmp_path / "certificates.toml").write_text(certs)
    rig = _rig(tmp_path, emulated, '\n[calibration]\nfile = "certificates.toml"\n')
    backend = HardwareBackend(rig)
    assert {c.certificate_id for c in backend.records.certificates} == {"ACC-2026-A", "ACC-2026-B", "BAL-2026"}
    (tmp_path / "certificates.toml").write_text(certs.replace("value = 1.0", "value = -1.0"))
    with pytest.raises(
        UserError, match=r"certificates\.toml: certificates\[2\]\.value: Input should be greater than 0"
    ):
        HardwareBackend(rig)


# -- expiry ------------------------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_an_expired_accelerometer_certificate_stops_a_hardware_run_in_one_line(tmp_path, emulated, capsys):
    rig = _rig(tmp_path, emulated, _calibration(sensor_due="2026-02-01"))
    assert _hardware_run(tmp_path, rig) == 2
    line = _one_error_line(capsys)
    assert "the accelerometer a EMU-A's calibration certificate ACC-2026-A" in line
    assert "was due 2026-02-01" in line and "allow_expired = true" in line
    assert not (tmp_path / "runs").exists()  # no run folder, nothing driven
    _never_driven(emulated)


@pytest.mark.timeout(60)
def test_an_expired_balance_certificate_stops_the_run_once_the_balance_says_its_serial(tmp_path, emulated, capsys):
    rig = _rig(tmp_path, emulated, _calibration(balance_due="2026-02-01"))
    assert _hardware_run(tmp_path, rig) == 2
    line = _one_error_line(capsys)
    assert f"the balance {BALANCE_SERIAL}'s calibration certificate BAL-2026" in line
    _never_driven(emulated)


@pytest.mark.timeout(90)
def test_allow_expired_runs_and_the_manifest_records_the_certificates_in_force(tmp_path, emulated, capsys):
    rig = _rig(tmp_path, emulated, _calibration(sensor_due="2026-02-01", allow_expired=True))
    assert _hardware_run(tmp_path, rig) == 0
    (run,) = (tmp_path / "runs").iterdir()
    manifest = json.loads((run / "manifest.json").read_text())
    block = manifest["calibrations"]
    assert block["allow_expired"] is True and block["without_certificate"] == [] and block["checks"] == []
    by_role = {c["role"]: c for c in block["certificates"]}
    assert set(by_role) == {"balance", "accelerometer_a", "accelerometer_b"}
    assert by_role["accelerometer_a"]["expired"] is True and by_role["accelerometer_b"]["expired"] is False
    assert by_role["accelerometer_a"]["u"] == pytest.approx(0.6) and by_role["balance"]["u"] == 2e-5
    certs = from_manifest(manifest)  # as the uncertainty budget reads them back
    assert certs["balance"].relative_standard_uncertainty == 2e-5
    assert certs["accelerometer_b"].relative_standard_uncertainty == pytest.approx(0.006)
    # the run's own summary: each point's budget takes the certificates' uncertainties, not the defaults
    import pandas as pd

    summary = pd.read_csv(run / "summary.csv")
    vibrated = summary[summary["vibrated"]]
    assert summary["u_balance_kg_s"].to_numpy() == pytest.approx(2e-5 * summary["flux_kg_s"].to_numpy())
    gamma_u = (certs["accelerometer_a"].relative_standard_uncertainty + 0.006) / 2  # the two sensors' mean
    expected = vibrated["sens_gamma_kg_s"].abs() * gamma_u * vibrated["gamma"]
    assert vibrated["u_gamma_kg_s"].to_numpy() == pytest.approx(expected.to_numpy(), rel=1e-6)


@pytest.mark.timeout(60)
def test_a_simulated_run_records_no_certificate(tmp_path):
    assert main(["run", "quickstart", "--out", str(tmp_path / "runs"), *QUICK]) == 0
    (run,) = (tmp_path / "runs").iterdir()
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["calibrations"] == {"certificates": [], "checks": []} and from_manifest(manifest) == {}


# -- the checks --------------------------------------------------------------------------------


@pytest.mark.timeout(90)
def test_both_checks_pass_on_a_calibrated_rig_and_are_in_the_manifest(tmp_path, emulated):
    rig = _rig(tmp_path, emulated, _calibration(extra=CHECK_WEIGHT + BACK_TO_BACK))
    assert _hardware_run(tmp_path, rig) == 0
    (run,) = (tmp_path / "runs").iterdir()
    weight, b2b = json.loads((run / "manifest.json").read_text())["calibrations"]["checks"]
    assert weight["check"] == "check_weight" and weight["passed"] and abs(weight["error_kg"]) <= weight["tolerance_kg"]
    assert weight["weight_id"] == "F1 200 g no. 7" and weight["mass_kg"] == 0.2
    assert b2b["check"] == "back_to_back" and b2b["passed"]
    assert b2b["ratio_a"] == pytest.approx(1.0, abs=0.005) and b2b["ratio_b"] == pytest.approx(1.0, abs=0.005)
    kinds = [s["kind"] for s in emulated.operator.steps]
    assert kinds[:4] == ["check_weight_on", "check_weight_off", "back_to_back_on", "back_to_back_off"]
    assert emulated.check_weight_kg == 0.0 and emulated.reference_exciter is None  # both undone


@pytest.mark.timeout(60)
@pytest.mark.parametrize("error", [0.02, -0.02])
def test_the_check_weight_catches_a_balance_scale_off_by_2_percent(tmp_path, capsys, error):
    with EmulatedRig(time_scale=25.0, seed=4, balance_scale_error=error) as emu:
        rig = _rig(tmp_path, emu, _calibration(extra=CHECK_WEIGHT))
        assert _hardware_run(tmp_path, rig) == 2
        line = _one_error_line(capsys)
        found = re.search(
            r"check weight: the balance read ([\d.]+) g for the 200 g check weight .*"
            r"\(([+-][\d.]+) %\), beyond the ±0\.2 g tolerance",
            line,
        )
        assert found, line
        assert float(found[1]) == pytest.approx(200 * (1 + error), abs=0.02)
        assert float(found[2]) == pytest.approx(error * 100, abs=0.02)
        _never_driven(emu)


@pytest.mark.timeout(60)
def test_the_back_to_back_check_catches_a_common_gain_off_by_2_percent(tmp_path, capsys):
    with EmulatedRig(time_scale=25.0, seed=4, accelerometer_gain_error=0.02) as emu:
        rig = _rig(tmp_path, emu, _calibration(extra=BACK_TO_BACK))
        assert _hardware_run(tmp_path, rig) == 2
        line = _one_error_line(capsys)
        found = re.search(
            r"back-to-back check: the accelerometers read Γ ([\d.]+) and ([\d.]+) on .*"
            r"a gain error of ([+-][\d.]+) % common to both",
            line,
        )
        assert found, line
        assert float(found[1]) == pytest.approx(1.02, abs=0.003) and float(found[2]) == pytest.approx(1.02, abs=0.003)
        assert float(found[3]) == pytest.approx(2.0, abs=0.3)
        _never_driven(emu)


@pytest.mark.timeout(60)
def test_the_common_gain_error_is_invisible_to_the_two_sensor_agreement(tmp_path):
    """Why the back-to-back check is needed: with both sensors 2 % high the Γ loop settles, the
    sensors agree, and the table shakes at Γ 2 % low."""
    with EmulatedRig(time_scale=25.0, seed=4, accelerometer_gain_error=0.02) as emu:
        rig = build_hardware_rig(_rig(tmp_path, emu, ""))
        try:
            rig.shaker.drive(60.0, 3.0)
            assert rig.shaker.wait_settled(SettleCriteria(0.1, 0.5, 20.0, min_updates=40)).settled
            r = rig.accelerometers.read()
            assert r.gamma_a == pytest.approx(3.0, rel=0.01) and r.gamma_b == pytest.approx(3.0, rel=0.01)
            assert emu.world.gamma_at(emu.clock.now()) == pytest.approx(3.0 / 1.02, rel=0.005)
        finally:
            rig.close()


def test_emulate_refuses_a_miscalibration_that_is_no_fraction_in_one_line(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    assert main(["emulate", "--rig-out", str(rig), "--accelerometer-gain-error", "2"]) == 2
    assert "--accelerometer-gain-error must be a fraction in (-0.5, 0.5) (got 2)" in _one_error_line(capsys)
    assert not rig.exists()
