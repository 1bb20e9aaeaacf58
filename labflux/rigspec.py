"""What any rig declares about itself: the safety envelope, the vessel, the balance.

The planner checks a protocol against these before anything is driven. Files written for
people use lab units with the unit in the key (``max_stroke_mm``); properties give SI.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflux import physics


class _Model(BaseModel):
    #: inf and nan are no limit of a rig: refused as not finite
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Envelope(_Model):
    """Set-points the rig may be driven at (paper: f 6–400 Hz, Γ 1.25–10, A ≤ 12 mm, D/d ≥ 3.6)."""

    # the upper bounds are what no vibration exciter for a granular bed gives (physical sense,
    # not this rig: a rig file may widen the built-in values up to them, and is told so)
    max_stroke_mm: float = Field(12.0, gt=0, le=100, description="peak displacement limit A_max")
    min_frequency_hz: float = Field(6.0, gt=0, le=10_000)
    max_frequency_hz: float = Field(400.0, gt=0, le=10_000)
    min_gamma: float = Field(1.25, gt=0, le=100)
    max_gamma: float = Field(10.0, gt=0, le=100)
    max_vmax_m_s: float = Field(2.0, gt=0, le=20, description="peak velocity limit of the shaker")
    min_hole_to_grain_ratio: float = Field(
        physics.MIN_HOLE_TO_GRAIN_RATIO,
        ge=physics.HOLE_TO_GRAIN_RATIO_RANGE[0],
        le=physics.HOLE_TO_GRAIN_RATIO_RANGE[1],
    )

    @model_validator(mode="after")
    def _ordered(self):
        if self.min_frequency_hz >= self.max_frequency_hz:
            raise ValueError("min_frequency_hz must be below max_frequency_hz")
        if self.min_gamma > self.max_gamma:
            raise ValueError("min_gamma must not exceed max_gamma")
        return self

    def wider_than_built_in(self) -> list[str]:
        """Each limit this envelope sets beyond the built-in one (the paper's rig), in words:
        ``max_stroke_mm = 20 (built-in 12)``; empty when it is no wider."""
        built_in = Envelope()
        out = []
        for name in type(self).model_fields:
            mine, theirs = getattr(self, name), getattr(built_in, name)
            if (mine > theirs) if name.startswith("max_") else (mine < theirs):
                out.append(f"{name} = {mine:g} (built-in {theirs:g})")
        return out

    def max_gamma_at(self, frequency_hz: float) -> float:
        """The largest Γ the envelope allows at f: Γ_max, the stroke (Γ = A_max ω²/g) and the
        peak-velocity limit (Γ = v_max ω/g), whichever binds. The Γ loop clamps its drive to it."""
        return min(
            self.max_gamma,
            physics.gamma_from_amplitude(frequency_hz, self.max_stroke_mm * 1e-3),
            self.max_vmax_m_s / physics.peak_velocity_m_s(frequency_hz, 1.0),  # v_max is linear in Γ
        )

    def min_frequency_for_gamma_hz(self, gamma: float) -> float:
        """Lowest frequency at which Γ fits the stroke and the velocity limit (the inverse of
        ``max_gamma_at`` below Γ_max): f ≥ √(Γ g / A_max) / 2π and f ≥ Γ g / (2π v_max)."""
        return max(
            self.min_frequency_hz,
            physics.frequency_from_amplitude(self.max_stroke_mm * 1e-3, gamma),
            physics.frequency_from_vmax(self.max_vmax_m_s, gamma),
        )

    def drive_problems(self, frequency_hz: float, gamma: float) -> list[str]:
        """Why a vibrated set-point is outside the envelope (empty when it is inside)."""
        out = []
        if not math.isfinite(frequency_hz) or not (self.min_frequency_hz <= frequency_hz <= self.max_frequency_hz):
            out.append(f"f = {frequency_hz:g} Hz is outside {self.min_frequency_hz:g}–{self.max_frequency_hz:g} Hz")
        if not math.isfinite(gamma) or not (self.min_gamma <= gamma <= self.max_gamma):
            out.append(f"Γ = {gamma:g} is outside {self.min_gamma:g}–{self.max_gamma:g}")
        if not out:
            a_mm = physics.amplitude_m(frequency_hz, gamma) * 1e3
            if a_mm > self.max_stroke_mm * (1 + 1e-9):
                out.append(
                    f"amplitude {a_mm:.3g} mm exceeds the {self.max_stroke_mm:g} mm stroke "
                    f"(Γ = {gamma:g} needs f ≥ {physics.frequency_from_amplitude(self.max_stroke_mm * 1e-3, gamma):.3g} Hz)"
                )
            v = physics.peak_velocity_m_s(frequency_hz, gamma)
            if v > self.max_vmax_m_s * (1 + 1e-9):
                out.append(f"peak velocity {v:.3g} m/s exceeds {self.max_vmax_m_s:g} m/s")
        return out

    def setup_problems(self, hole_diameter_m: float, grain_diameter_m: float) -> list[str]:
        ratio = hole_diameter_m / grain_diameter_m
        if ratio < self.min_hole_to_grain_ratio:
            return [f"D/d = {ratio:.3g} is below {self.min_hole_to_grain_ratio:g} (grains would not flow unvibrated)"]
        return []


class VesselSpec(_Model):
    """The vessel and the bed depths data may be taken at (paper: 152 mm, 20–90 layers)."""

    diameter_mm: float = Field(physics.VESSEL_DIAMETER_M * 1e3, gt=0, le=5000)
    min_layers: float = Field(20.0, gt=0, le=100_000)
    max_layers: float = Field(90.0, gt=0, le=100_000)

    @model_validator(mode="after")
    def _ordered(self):
        if self.min_layers >= self.max_layers:
            raise ValueError("min_layers must be below max_layers")
        return self


class BalanceSpec(_Model):
    """The balance as the planner needs it: capacity, readability, update rate."""

    capacity_g: float = Field(6200.0, gt=0, le=1e7)
    readability_g: float = Field(0.01, gt=0, le=1e4)
    rate_hz: float = Field(10.0, ge=2.0, le=20.0)
    collector_mass_g: float = Field(250.0, ge=0, le=1e7, description="the empty collector on the pan")
    load_margin_fraction: float = Field(0.05, ge=0, lt=1, description="capacity kept free")


class QualitySpec(_Model):
    """The quality gates every finished repeat passes before it counts (``labflux.running.quality``).

    Hard gates (the repeat is not kept): no flow where the model expects flow (a fitted Φ below
    ``no_flow_fraction`` of the model's, or a reading frozen for ``frozen_s`` while grains should
    fall), a bed budget that does not close by more than ``budget_layers`` layers, a mass gain
    that does not match Φ × time within the balance's noise. Soft findings (the repeat counts,
    flagged): Φ outside [1/``model_factor``, ``model_factor``] × the model's (the model is a guide,
    not the truth), the point's repeats scattering in excess of their errors by more than
    ``scatter_excess_fraction`` of Φ (the repeat-excess test, ``repeat_excess_p`` below 0.01).

    The scatter gate (``labflux.analysis.quality.outlier_finding``): a repeat further than
    ``scatter_sigmas`` σ from the median of its point's other repeats, σ its own stated error,
    the median's, the others' scatter and ``scatter_floor_fraction`` of Φ in quadrature, is
    redone, up to the rig's redo limit (``[recovery] max_redos_per_repeat``; 3 on a simulated
    rig). On hardware a repeat outside the model band is redone once after the operator looked.
    A repeat still outside after its redos: ``after_redos`` says whether the run stops (the
    repeat set aside, acquired again by ``--resume``) or keeps it, flagged.

    The timing gate (a hardware balance's stream, dated by its cadence): a repeat whose lines
    came with a silence longer than ``timing_gap_periods`` line periods between two arrivals
    (a host that did not read the port: the lines then come late, in a burst), or with more
    than ``timing_lost_fraction`` of the balance's lines lost or merged, is flagged; more than
    ``timing_hard_lost_fraction`` lost (a link that sick is not trusted, though the fit keeps a
    lost line's mass in the increment over its two intervals), lines already dated moved by
    ``timing_regrid_periods`` or more,
    or a balance sending at a rate more than 2 % off ``rate_hz`` is hard: the fit cannot be trusted."""

    model_factor: float = Field(2.0, gt=1, le=1000, description="Φ further than this factor from the model's: flagged")
    no_flow_fraction: float = Field(0.05, gt=0, lt=1, description="Φ below this fraction of the model's: no flow")
    frozen_s: float = Field(3.0, gt=0, le=3600, description="a reading unchanged this long while grains fall: no flow")
    budget_layers: float = Field(3.0, gt=0, le=100, description="bed budget off by more layers: grains went elsewhere")
    mass_gain_sigmas: float = Field(6.0, gt=0, le=100, description="mass gain off Φ × time by more σ: a mismatch")
    scatter_excess_fraction: float = Field(0.1, gt=0, le=10, description="repeats' excess scatter over Φ: flagged")
    scatter_sigmas: float = Field(
        5.0, ge=2, le=1000, description="a repeat this many σ from the median of its point's others: redone"
    )
    scatter_floor_fraction: float = Field(
        0.02, ge=0, le=1, description="repeat-to-repeat scatter of Φ a bed has beyond a repeat's stated error"
    )
    after_redos: Literal["stop", "flag"] = Field(
        "stop", description="a repeat still outside the scatter gate or the model band after its redos: stop or flag"
    )
    # the timing gate (hardware balances: lines dated by the balance's cadence, ``drivers.cadence``)
    timing_gap_periods: float = Field(
        10.0, gt=1, le=1000, description="a silence between two lines' arrivals of more line periods: flagged"
    )
    timing_lost_fraction: float = Field(
        0.02, ge=0, le=1, description="more of the balance's lines lost (or merged) than this fraction: flagged"
    )
    timing_hard_lost_fraction: float = Field(
        0.05, ge=0, le=1, description="more lines lost than this fraction: the link cannot be trusted (hard)"
    )
    timing_regrid_periods: float = Field(
        1.0, gt=0, le=1000, description="lines already dated moved by this many line periods or more: hard"
    )


class VisitsSpec(_Model):
    """``[visits]``: when a person is at the bench, and how the planner groups what they do there.

    ``batch``: at every visit the planner does all the vessel and the collector will need soon
    (the vessel topped up to its full depth, the collector emptied) instead of only what forces
    the visit, so the next one comes as late as the rig allows; it changes no point, no
    acquisition and their order, only the bed's depth at them (which the analysis refers to one
    depth anyway). ``hours``: the hours a person is present (``"08:00-20:00"``; empty: always);
    a visit due outside them waits, with the shaker off, until they begin. ``max_unattended_h``:
    the longest the rig should acquire with nobody present (the dry run names a stretch longer
    than that). ``start``: the clock time a dry run's timetable starts at (empty: now)."""

    batch: bool = Field(False, description="do at every visit what the next ones would need")
    hours: str = Field("", description='when a person is present, "HH:MM-HH:MM" (empty: always)')
    max_unattended_h: float = Field(14.0, gt=0, le=24 * 14, description="longest stretch acquiring with nobody there")
    start: str = Field("", description='the timetable\'s start, "HH:MM" (empty: now)')

    @model_validator(mode="after")
    def _clock_times(self):
        if self.hours:
            parse_hours(self.hours)
        if self.start:
            parse_clock(self.start)
        return self

    @property
    def hours_s(self) -> tuple[float, float] | None:
        """The hours a person is present as seconds after midnight (start, end), None: always."""
        return parse_hours(self.hours) if self.hours else None


def parse_clock(text: str) -> float:
    """``"08:30"`` → seconds after midnight; ValueError naming the text otherwise."""
    try:
        hh, mm = text.strip().split(":")
        h, m = int(hh), int(mm)
    except ValueError:
        raise ValueError(f"{text!r} is not a clock time HH:MM") from None
    if not (0 <= h <= 24 and 0 <= m < 60) or (h == 24 and m):
        raise ValueError(f"{text!r} is not a clock time HH:MM")
    return float(h * 3600 + m * 60)


def parse_hours(text: str) -> tuple[float, float]:
    """``"08:00-20:00"`` → (28800, 72000); the end after the start (no span over midnight)."""
    try:
        begin, end = text.split("-")
    except ValueError:
        raise ValueError(f"{text!r} is not hours HH:MM-HH:MM") from None
    span = parse_clock(begin), parse_clock(end)
    if span[1] <= span[0]:
        raise ValueError(f"{text!r}: the hours must end after they begin, on the same day")
    return span


class NotifySpec(_Model):
    """``[notify]``: where a run tells people what it needs, beside ``--notify CMD``.

    ``urls``: notification channels as apprise URLs (``mailto://``, ``matrix://``, ``slack://``,
    ``ntfy://``, ``json://host/path`` for a lab's own endpoint, ...; ``pip install
    'labflux[notify]'``). Each message names the run, what to do and, with ``page_url`` (the
    address ``labflux serve`` is reached at), the run's page. ``step_due_min``: how many minutes
    of rig time before an operator step its notice goes out (0: none). A channel that fails is
    logged and changes nothing."""

    urls: list[str] = Field(default_factory=list, max_length=20, description="apprise URLs of the channels")
    step_due_min: float = Field(5.0, ge=0, le=24 * 60, description="notice of the next operator step, minutes ahead")
    page_url: str = Field("", max_length=500, description="where labflux serve is reached, for the run's page")


class UncertaintySpec(_Model):
    """``[uncertainty]``: the Type B inputs of each point's uncertainty budget
    (``labflux.analysis.budget``), standard uncertainties as the GUM has them; the defaults and
    their sources are in docs/user-guide.md ("Uncertainty budget and export"). A calibration record of the instrument (its
    certificate: U / k) takes the place of a default where the rig has one."""

    balance_scale_relative_u: float = Field(
        1e-4, ge=0, lt=1, description="the balance's mass scale (sensitivity), relative standard uncertainty"
    )
    gamma_relative_u: float = Field(
        0.01, ge=0, lt=1, description="Γ from the accelerometers' calibration, relative standard uncertainty"
    )
    hole_diameter_tolerance_mm: float = Field(
        0.1, ge=0, le=50, description="± the hole's diameter tolerance (rectangular: u = a/√3)"
    )
    grain_diameter_relative_tolerance: float = Field(
        0.05, ge=0, lt=1, description="± the grains' mean diameter tolerance over d (rectangular: u = a d/√3)"
    )
    coverage_factor: float = Field(2.0, ge=1, le=10, description="k of the expanded uncertainty U = k u_c")


class RigSpec(_Model):
    envelope: Envelope = Envelope()
    vessel: VesselSpec = VesselSpec()
    balance: BalanceSpec = BalanceSpec()
    #: ``[quality]``: the gates' tolerances (documented defaults)
    quality: QualitySpec = QualitySpec()
    #: ``[visits]``: attendance and the grouping of operator steps (documented defaults)
    visits: VisitsSpec = VisitsSpec()
    #: ``[notify]``: the channels that tell people what a run needs (none by default)
    notify: NotifySpec = NotifySpec()
    #: ``[uncertainty]``: the budget's Type B inputs (documented defaults)
    uncertainty: UncertaintySpec = UncertaintySpec()
