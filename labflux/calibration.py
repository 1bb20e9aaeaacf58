"""Calibration records: one certificate per instrument serial number, and the checks on them.

A certificate is what a calibration laboratory issued for one instrument (an ISO/IEC 17025
certificate, or the lab's own adjustment record): the item's serial number, the laboratory and
certificate number, the date of calibration and the date it is due again, the value it states
and that value's **standard** uncertainty (a certificate's expanded uncertainty U at coverage
factor k is given as ``expanded_uncertainty`` and ``coverage_factor``; the standard uncertainty
is U / k). Units are those of ``quantity``:

==================  =========================================================  ============
``quantity``        the value                                                  unit
==================  =========================================================  ============
``sensitivity``     an accelerometer's sensitivity at the reference frequency  mV/g
``mass_scale``      a balance's mass scale after adjustment: indicated mass /  1 (ratio)
                    true mass (1.0 when adjusted; its u the relative error of
                    the scale, e.g. 2e-5)
==================  =========================================================  ============

The rig file (``[calibration]``, or a separate file it names) lists them; the hardware backend
matches each to an instrument of the rig (an accelerometer by its ``[[sensors]]``
``serial_number``, the balance by the serial number it reports) and refuses a run with one that
has expired (``due`` before the run's day) unless ``allow_expired = true``. The manifest's
``calibrations`` block is ``CalibrationRecords.in_force(...)``'s list of ``CertificateInForce``.

Readers of the uncertainties (the uncertainty budget) use ``relative_standard_uncertainty``:
u(value) / value, the same for a balance's mass scale and an accelerometer's sensitivity (a
sensitivity off by a fraction x gives a Γ off by −x). ``from_manifest`` reads the block back.
This module knows only pydantic and the errors, so the store and the analysis may import it.
"""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: What a certificate can calibrate, and the unit its value is in.
QUANTITY_UNITS = {"sensitivity": "mV/g", "mass_scale": "1"}
#: The instrument each quantity belongs to.
QUANTITY_INSTRUMENT = {"sensitivity": "accelerometer", "mass_scale": "balance"}


class Certificate(BaseModel):
    """One calibration certificate of one instrument (rig-file keys; dates as TOML dates)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    serial_number: str = Field(min_length=1, description="the instrument's serial number, as on the certificate")
    quantity: Literal["sensitivity", "mass_scale"] = Field(
        description="sensitivity (an accelerometer, mV/g) or mass_scale (a balance, indicated/true)"
    )
    certificate_id: str = Field(min_length=1, description="the certificate's number")
    laboratory: str = Field(min_length=1, description="the laboratory that issued it")
    calibrated: dt.date = Field(description="the date of calibration")
    due: dt.date = Field(description="the date the calibration is due again")
    value: float = Field(gt=0, description="the calibrated value, in the quantity's unit")
    standard_uncertainty: float | None = Field(None, ge=0, description="u(value), the quantity's unit")
    expanded_uncertainty: float | None = Field(None, ge=0, description="U(value) as the certificate states it")
    coverage_factor: float = Field(2.0, gt=0, le=10, description="k of expanded_uncertainty (U = k u)")
    reference_frequency_hz: float | None = Field(None, gt=0, description="sensitivity: the frequency it holds at")

    @model_validator(mode="after")
    def _consistent(self):
        if (self.standard_uncertainty is None) == (self.expanded_uncertainty is None):
            raise ValueError("give one of standard_uncertainty or expanded_uncertainty (with coverage_factor)")
        if self.due < self.calibrated:
            raise ValueError(f"due ({self.due}) is before calibrated ({self.calibrated})")
        return self

    @property
    def instrument(self) -> str:
        """``accelerometer`` or ``balance``."""
        return QUANTITY_INSTRUMENT[self.quantity]

    @property
    def unit(self) -> str:
        return QUANTITY_UNITS[self.quantity]

    @property
    def u(self) -> float:
        """The standard uncertainty of ``value`` (U / k when the certificate states U)."""
        if self.standard_uncertainty is not None:
            return self.standard_uncertainty
        assert self.expanded_uncertainty is not None
        return self.expanded_uncertainty / self.coverage_factor

    @property
    def relative_standard_uncertainty(self) -> float:
        """u(value) / value: what a budget propagates (dimensionless)."""
        return self.u / self.value

    def expired_on(self, day: dt.date) -> bool:
        """Whether the certificate is past its due date on ``day`` (due that very day: still in force)."""
        return day > self.due


class CertificateInForce(BaseModel):
    """A certificate matched to an instrument of a run, as the manifest records it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    role: str = Field(description="balance, accelerometer_a or accelerometer_b")
    certificate: Certificate
    expired: bool = Field(description="past its due date on the run's day (allowed by allow_expired)")

    def to_manifest(self) -> dict:
        return {
            "role": self.role,
            **self.certificate.model_dump(mode="json"),
            "unit": self.certificate.unit,
            "u": self.certificate.u,
            "relative_standard_uncertainty": self.certificate.relative_standard_uncertainty,
            "expired": self.expired,
        }


class CalibrationRecords(BaseModel):
    """The rig's certificates, one per instrument serial number, and the expiry policy."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    allow_expired: bool = Field(False, description="run with an expired certificate (said in the manifest)")
    certificates: list[Certificate] = Field(default_factory=list)

    @model_validator(mode="after")
    def _one_per_serial(self):
        seen: set[tuple[str, str]] = set()
        for c in self.certificates:
            key = (c.instrument, c.serial_number)
            if key in seen:
                raise ValueError(f"two certificates for the {c.instrument} {c.serial_number!r}: keep the one in force")
            seen.add(key)
        return self

    def for_serial(self, instrument: str, serial_number: str) -> Certificate | None:
        """The certificate of the ``instrument`` ("balance", "accelerometer") with that serial number."""
        for c in self.certificates:
            if c.instrument == instrument and c.serial_number == serial_number:
                return c
        return None

    def in_force(self, roles: dict[str, tuple[str, str]], day: dt.date) -> list[CertificateInForce]:
        """The certificates of the rig's instruments: ``roles`` maps a role name to (instrument,
        serial number); a role with no certificate is left out (the manifest says none)."""
        out = []
        for role, (instrument, serial) in roles.items():
            c = self.for_serial(instrument, serial)
            if c is not None:
                out.append(CertificateInForce(role=role, certificate=c, expired=c.expired_on(day)))
        return out


def from_manifest(manifest: dict) -> dict[str, Certificate]:
    """The certificates a run's manifest records (``calibrations.certificates``), by role; a
    manifest written before calibration records were kept gives an empty dict."""
    block = manifest.get("calibrations") or {}
    out = {}
    fields = set(Certificate.model_fields)
    for entry in block.get("certificates", []):
        out[entry["role"]] = Certificate.model_validate({k: v for k, v in entry.items() if k in fields})
    return out
