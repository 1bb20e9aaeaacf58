"""The rig file's ``[calibration]`` section: the instruments' certificates (there, or in a file
of their own), the expiry policy, and the two checks before a hardware run.

::

    [calibration]
    allow_expired = false            # true: run with an expired certificate (the manifest says so)
    # file = "calibrations.toml"     # certificates kept in a file of their own ([[certificates]]),
                                     # relative to the rig file; added to those below

    [[calibration.certificates]]     # one per instrument serial number (labflux.calibration.Certificate)
    serial_number = "A1234"          # an accelerometer's [[sensors]] serial_number ...
    quantity = "sensitivity"         # ... its sensitivity in mV/g (must be the sensor's sensitivity_mv_per_g)
    certificate_id = "PCB-2026-0413"
    laboratory = "PCB Piezotronics, A2LA 1431.01"
    calibrated = 2026-03-01
    due = 2027-03-01
    value = 100.3
    expanded_uncertainty = 1.2       # as the certificate states it, with
    coverage_factor = 2.0            # its k (default 2); or standard_uncertainty = 0.6
    reference_frequency_hz = 100.0

    [[calibration.certificates]]
    serial_number = "B123456789"     # the balance's, as it reports it (MT-SICS I4, SBI ESC x2_)
    quantity = "mass_scale"          # indicated / true mass after adjustment (1.0 when adjusted)
    certificate_id = "DKD-K-12345"
    laboratory = "..."
    calibrated = 2026-01-10
    due = 2027-01-10
    value = 1.0
    standard_uncertainty = 2e-5

    [calibration.check_weight]       # optional: before the run, a known mass on the pan
    mass_g = 200.0                   # the weight's conventional mass
    weight_id = "F1 200 g, no. 4711"
    # tolerance_g = 0.2              # default: the larger of 3 × [balance] readability_g and 0.1 % of mass_g
    # readings = 10                  # stable readings averaged

    [calibration.back_to_back]       # optional: both accelerometers on a reference exciter
    reference_frequency_hz = 159.2   # the exciter's frequency (a hand-held calibrator's: 159.2 Hz)
    reference_gamma = 1.0            # its peak acceleration over g (1 g rms is 1.414)
    reference_id = "PCB 394C06, no. 1234"
    # tolerance_fraction = 0.01      # each sensor's ratio to the reference within ±1 %
    # readings = 5                   # measurements averaged

``records(config, rig_path)`` gives the ``CalibrationRecords`` (the section's certificates and
the file's), checked against the rig's sensors; ``refuse_expired`` is the expiry policy.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from labflux.calibration import CalibrationRecords, Certificate, CertificateInForce
from labflux.errors import UserError
from labflux.tomlfile import load_model


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class CheckWeightConfig(_Model):
    mass_g: float = Field(gt=0, le=1e7, description="the check weight's conventional mass")
    weight_id: str = Field("", description="the weight's class and number, for the record")
    tolerance_g: float | None = Field(
        None, gt=0, le=1e5, description="default: max(3 × [balance] readability_g, 0.1 % of mass_g)"
    )
    readings: int = Field(10, ge=1, le=1000, description="stable readings averaged")

    def tolerance_kg(self, readability_g: float) -> float:
        if self.tolerance_g is not None:
            return self.tolerance_g * 1e-3
        return max(3 * readability_g, 1e-3 * self.mass_g) * 1e-3


class BackToBackConfig(_Model):
    reference_frequency_hz: float = Field(159.2, gt=0, le=100_000, description="the reference exciter's frequency")
    reference_gamma: float = Field(1.0, gt=0, le=100, description="its peak acceleration over g")
    reference_id: str = Field("", description="the reference exciter or accelerometer, for the record")
    tolerance_fraction: float = Field(0.01, gt=0, lt=0.5, description="each sensor's ratio to the reference within ±")
    readings: int = Field(5, ge=1, le=100, description="measurements averaged")


class CalibrationConfig(_Model):
    allow_expired: bool = Field(False, description="run with an expired certificate (the manifest says so)")
    file: str | None = Field(None, description="a TOML file of [[certificates]], relative to the rig file")
    certificates: list[Certificate] = Field(default_factory=list)
    check_weight: CheckWeightConfig | None = None
    back_to_back: BackToBackConfig | None = None


class CalibrationFile(_Model):
    """A calibration file of its own: ``[[certificates]]`` tables only."""

    certificates: list[Certificate] = Field(default_factory=list)


def records(config, rig_path: Path | None) -> CalibrationRecords:
    """The rig's certificates (the section's and its ``file``'s), one per instrument, each
    accelerometer's value the sensitivity its ``[[sensors]]`` entry uses; ``UserError`` (one
    line naming the file) otherwise."""
    section: CalibrationConfig = config.calibration
    where = str(rig_path) if rig_path is not None else "rig file"
    certificates = list(section.certificates)
    if section.file:
        path = Path(section.file)
        if not path.is_absolute() and rig_path is not None:
            path = Path(rig_path).parent / path
        certificates += load_model(path, CalibrationFile, what="calibration file").certificates
    try:
        found = CalibrationRecords(allow_expired=section.allow_expired, certificates=certificates)
    except ValueError as exc:
        raise UserError(f"{where}: [calibration]: {_first_error(exc)}") from None
    for i, sensor in enumerate(config.sensors):
        cert = found.for_serial("accelerometer", sensor.serial_number) if sensor.serial_number else None
        if cert is not None and abs(cert.value - sensor.sensitivity_mv_per_g) > 1e-9 * cert.value:
            raise UserError(
                f"{where}: sensors[{i}].sensitivity_mv_per_g = {sensor.sensitivity_mv_per_g:g} but the certificate "
                f"{cert.certificate_id} of {sensor.serial_number} says {cert.value:g} mV/g: make them the same"
            )
    return found


def _first_error(exc: ValueError) -> str:
    errors = getattr(exc, "errors", None)
    if callable(errors):
        first = errors()[0]
        return str(first.get("msg", exc)).removeprefix("Value error, ")
    return str(exc)


def sensor_roles(config) -> dict[str, tuple[str, str]]:
    """The accelerometers' roles by serial number (``CalibrationRecords.in_force``)."""
    return {
        f"accelerometer_{'ab'[i]}": ("accelerometer", s.serial_number)
        for i, s in enumerate(config.sensors)
        if s.serial_number
    }


def today_utc() -> dt.date:
    return dt.datetime.now(dt.timezone.utc).date()


def refuse_expired(in_force: list[CertificateInForce], allow_expired: bool, where: str, day: dt.date) -> None:
    """The expiry policy: a certificate past its due date stops a hardware run (one line)
    unless the rig file's ``[calibration] allow_expired = true``."""
    expired = [c for c in in_force if c.expired]
    if not expired or allow_expired:
        return
    c = expired[0].certificate
    raise UserError(
        f"{where}: the {expired[0].role.replace('_', ' ')} {c.serial_number}'s calibration certificate "
        f"{c.certificate_id} ({c.laboratory}) was due {c.due.isoformat()}, {(day - c.due).days} day(s) ago: "
        f"have it calibrated, or set [calibration] allow_expired = true to run with it (the manifest says so)"
    )
