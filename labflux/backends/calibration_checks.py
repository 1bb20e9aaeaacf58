"""The two calibration checks before a hardware run, each an operator step with the shaker off
(the rig file's ``[calibration.check_weight]`` and ``[calibration.back_to_back]``):

- **check weight**: the balance is tared with the empty collector on its pan, the operator
  puts the check weight on it, ``readings`` stable readings are averaged, and the operator
  takes it off. The mean must be the weight's mass within ``tolerance_g``: a balance whose mass
  scale is off (an adjustment gone, a wrong one) fails it by that fraction of the mass.
- **back to back**: the operator mounts both accelerometers on a reference exciter (a
  calibrator, or the table beside a reference accelerometer) at ``reference_frequency_hz`` and
  ``reference_gamma``; each sensor's Γ, as the rig file's sensitivities and conditioner gain
  make it, over the reference's must be 1 within ``tolerance_fraction``. A wrong conditioner
  gain, or a cable, that scales both sensors alike leaves them agreeing with each other (the Γ
  loop's check cannot see it) but fails this.

A failed check stops the run before anything is driven, in one line naming what was read and
what it means (``UserError``); each check's result goes into the manifest's ``calibrations``
block (``checks``) either way.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from labflux.backends.calibration_config import BackToBackConfig, CheckWeightConfig
from labflux.errors import UserError
from labflux.hal import OperatorStep, SetupSI


class CalibrationCheckFailed(UserError):
    """A check before the run found an instrument off its calibration (one line, exit 2)."""

    def __init__(self, message: str, result: dict):
        super().__init__(message)
        self.result = result


def stable_mean_kg(balance, clock, n: int, timeout_s: float) -> float | None:
    """The mean of ``n`` stable readings of ``balance``; None when they did not come within
    ``timeout_s`` of rig time."""
    values: list[float] = []
    deadline = clock.now() + timeout_s
    period_s = 1.0 / balance.rate_hz
    while len(values) < n:
        r = balance.read()
        if r.stable:
            values.append(r.mass_kg)
        elif clock.now() > deadline:
            return None
        clock.sleep(period_s)
    return float(np.mean(values))


def check_weight(config: CheckWeightConfig, balance, operator, clock, setup: SetupSI, readability_g: float) -> dict:
    """The check weight on the balance; the result (a dict for the manifest), or
    ``CalibrationCheckFailed`` when the reading is off by more than the tolerance."""
    mass_kg = config.mass_g * 1e-3
    tolerance_kg = config.tolerance_kg(readability_g)
    timeout_s = 30.0 + 3 * config.readings / balance.rate_hz
    name = f"the {config.mass_g:g} g check weight" + (f" ({config.weight_id})" if config.weight_id else "")
    balance.tare()
    zero = stable_mean_kg(balance, clock, max(1, config.readings // 2), timeout_s)
    operator.perform(
        OperatorStep(
            "check_weight_on",
            f"Calibration check: put {name} on the balance pan beside the empty collector (nothing flowing)",
            setup,
            check={"mass_kg": mass_kg},
        )
    )
    read = stable_mean_kg(balance, clock, config.readings, timeout_s)
    operator.perform(
        OperatorStep("check_weight_off", f"Calibration check: take {name} off the balance pan", setup, check={})
    )
    result: dict[str, Any] = {
        "check": "check_weight",
        "weight_id": config.weight_id,
        "mass_kg": mass_kg,
        "read_kg": read if read is None or zero is None else read - zero,
        "tolerance_kg": tolerance_kg,
    }
    if read is None or zero is None:
        result.update(passed=False, error_kg=None, relative_error=None)
        raise CalibrationCheckFailed(
            f"check weight: the balance gave no stable reading of {name} within {timeout_s:g} s: "
            "nothing is driven; look at the pan (draughts, a touching collector) and run again",
            result,
        )
    read_kg = read - zero
    error_kg = read_kg - mass_kg
    result.update(error_kg=error_kg, relative_error=error_kg / mass_kg, passed=abs(error_kg) <= tolerance_kg)
    if not result["passed"]:
        raise CalibrationCheckFailed(
            f"check weight: the balance read {read_kg * 1e3:.4f} g for {name}, {error_kg * 1e3:+.4f} g "
            f"({error_kg / mass_kg * 100:+.2f} %), beyond the ±{tolerance_kg * 1e3:g} g tolerance: its mass scale "
            "is off; adjust the balance (or check the weight) and run again; nothing is driven",
            result,
        )
    return result


def back_to_back(config: BackToBackConfig, sensors, serials: tuple[str, str], operator, setup: SetupSI) -> dict:
    """Both accelerometers on the reference exciter; the result, or ``CalibrationCheckFailed``
    when either sensor's ratio to the reference is off by more than the tolerance."""
    f, ref = config.reference_frequency_hz, config.reference_gamma
    names = " and ".join(s or "?" for s in serials)
    exciter = "the reference exciter" + (f" ({config.reference_id})" if config.reference_id else "")
    operator.perform(
        OperatorStep(
            "back_to_back_on",
            f"Calibration check: mount both accelerometers ({names}) on {exciter}, running at {f:g} Hz, {ref:g} g peak",
            setup,
            check={"frequency_hz": f, "gamma": ref},
        )
    )
    try:
        sensors.measure(f)  # the first sets the digitizer's range (InfiniiVision: re-ranged after each): not kept
        readings = [sensors.measure(f) for _ in range(config.readings)]
    finally:
        operator.perform(
            OperatorStep(
                "back_to_back_off",
                f"Calibration check: switch {exciter} off and mount both accelerometers back on the vessel rim",
                setup,
                check={},
            )
        )
    gamma_a = float(np.mean([m.gamma_a for m in readings]))
    gamma_b = float(np.mean([m.gamma_b for m in readings]))
    ratio_a, ratio_b = gamma_a / ref, gamma_b / ref
    tol = config.tolerance_fraction
    result = {
        "check": "back_to_back",
        "reference_id": config.reference_id,
        "frequency_hz": f,
        "reference_gamma": ref,
        "gamma_a": gamma_a,
        "gamma_b": gamma_b,
        "ratio_a": ratio_a,
        "ratio_b": ratio_b,
        "tolerance_fraction": tol,
        "passed": all(math.isfinite(r) and abs(r - 1) <= tol for r in (ratio_a, ratio_b)),
    }
    if not result["passed"]:
        common = math.sqrt(ratio_a * ratio_b) - 1
        raise CalibrationCheckFailed(
            f"back-to-back check: the accelerometers read Γ {gamma_a:.4f} and {gamma_b:.4f} on {exciter}'s "
            f"{ref:g} g at {f:g} Hz (ratios {ratio_a:.4f}, {ratio_b:.4f}; tolerance ±{tol * 100:g} %): a gain "
            f"error of {common * 100:+.2f} % common to both, which their agreement cannot show; check [digitizer] "
            "conditioner_gain, the sensitivities and the cables, then run again; nothing is driven",
            result,
        )
    return result
