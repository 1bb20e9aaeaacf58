"""Protocol files: TOML validated by pydantic models (lab units, the unit in each key).

A protocol names one or more setups (hole plate and grains) and one or more sweeps; every
sweep runs on every setup unless it lists the setups it applies to::

    name = "quickstart"
    acquisition_s = 120        # per repeat (default 120)
    repeats = 5                # per point (default 5)
    seed = 1

    [[setup]]
    hole_diameter_mm = 6.4
    grain_diameter_mm = 0.91

    [[sweep]]
    kind = "frequency_gamma"   # every frequency at every Γ
    gammas = [4.0]
    frequencies_hz = [30, 80, 200]

Sweep kinds: ``unvibrated`` (Φ0), ``frequency_gamma`` (``frequencies_hz`` list or
``{start, stop, count, spacing}`` span; ``within_stroke = true`` starts each Γ's span at the
lowest frequency the stroke allows), ``amplitude`` (``gamma``, ``amplitudes_mm``) and
``vmax`` (``gammas``, ``vmax_m_s``), and ``vmax_adaptive`` (``gammas`` ≥ 2, a ``vmax_m_s``
range ``{start, stop}``, ``alpha_rel_error``, ``max_lab_hours``): the points are chosen as the run
goes, each where it most reduces α's uncertainty (``labflux.protocol.design``); such a sweep is
its protocol's only one and measures its own Φ0.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, ClassVar, Literal, get_args

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveFloat,
    StrictBool,
    StrictInt,
    ValidationError,
    field_validator,
    model_validator,
)

from labflux import physics
from labflux.errors import UserError
from labflux.shipped import resolve_protocol
from labflux.store.contract import SUMMARY_COLUMNS
from labflux.tomlfile import load_model


class _Model(BaseModel):
    #: inf and nan are no value of a protocol (a frequency, a duration, Γ): refused as not finite
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True, allow_inf_nan=False)


class Span(_Model):
    """``count`` values from ``start`` to ``stop`` inclusive, log- or linearly spaced."""

    start: PositiveFloat
    stop: PositiveFloat
    count: int = Field(ge=1, le=1000)
    spacing: Literal["log", "linear"] = "log"

    @model_validator(mode="after")
    def _ordered(self):
        if self.stop < self.start:
            raise ValueError(f"stop ({self.stop:g}) is below start ({self.start:g})")
        return self

    def values(self, start: float | None = None) -> list[float]:
        lo = self.start if start is None else max(start, self.start)
        if self.count == 1:
            return [lo]
        if self.spacing == "log":
            return [float(v) for v in np.geomspace(lo, self.stop, self.count)]
        return [float(v) for v in np.linspace(lo, self.stop, self.count)]


Values = Annotated[list[PositiveFloat], Field(min_length=1)] | Span


def _values(v: Values) -> list[float]:
    return v.values() if isinstance(v, Span) else [float(x) for x in v]


#: Each physical value of a setup and where it must lie (``labflux.physics``), with its unit.
_SETUP_RANGES = {
    "hole_diameter_mm": (physics.HOLE_DIAMETER_RANGE_MM, "mm"),
    "grain_diameter_mm": (physics.GRAIN_DIAMETER_RANGE_MM, "mm"),
    "particle_density_kg_m3": (physics.PARTICLE_DENSITY_RANGE_KG_M3, "kg/m³"),
    "bulk_density_kg_m3": (
        (
            physics.PARTICLE_DENSITY_RANGE_KG_M3[0] * physics.PACKING_FRACTION_RANGE[0],
            physics.PARTICLE_DENSITY_RANGE_KG_M3[1] * physics.PACKING_FRACTION_RANGE[1],
        ),
        "kg/m³",
    ),
}


class Setup(_Model):
    """A hole plate and a batch of grains: values a real hole and real grains can have."""

    model_config = ConfigDict(allow_inf_nan=True)  # inf is refused below, with the range it is outside
    hole_diameter_mm: float
    grain_diameter_mm: float
    bulk_density_kg_m3: float = physics.BULK_DENSITY_KG_M3
    particle_density_kg_m3: float = physics.PARTICLE_DENSITY_KG_M3
    label: str | None = Field(None, max_length=100)

    @field_validator(*_SETUP_RANGES)
    @classmethod
    def _physical(cls, value: float, info):
        (lo, hi), unit = _SETUP_RANGES[info.field_name]
        if not (math.isfinite(value) and lo <= value <= hi):
            raise ValueError(f"must be a finite number from {lo:g} to {hi:g} {unit}")
        return value

    @model_validator(mode="after")
    def _a_bed_that_can_be(self):
        lo, hi = physics.HOLE_TO_GRAIN_RATIO_RANGE
        ratio = self.hole_diameter_mm / self.grain_diameter_mm
        if not lo < ratio <= hi:
            raise ValueError(
                f"hole_diameter_mm / grain_diameter_mm = {ratio:.4g}: the hole must hold more than "
                f"{lo:g} and at most {hi:g} grain diameters"
            )
        fraction = self.bulk_density_kg_m3 / self.particle_density_kg_m3
        flo, fhi = physics.PACKING_FRACTION_RANGE
        if not flo <= fraction <= fhi:
            raise ValueError(
                f"bulk_density_kg_m3 ({self.bulk_density_kg_m3:g}) must be {flo:g} to {fhi:g} of "
                f"particle_density_kg_m3 ({self.particle_density_kg_m3:g}): a bed of grains is below "
                f"the density of its solid (packing fraction {fraction:.3g})"
            )
        return self

    @property
    def hole_diameter_m(self) -> float:
        return self.hole_diameter_mm * 1e-3

    @property
    def grain_diameter_m(self) -> float:
        return self.grain_diameter_mm * 1e-3

    @property
    def name(self) -> str:
        return self.label or f"D{self.hole_diameter_mm:g}mm_d{self.grain_diameter_mm:g}mm"


class _Sweep(_Model):
    setups: list[int] | None = Field(None, description="indices of the setups this sweep runs on")


class UnvibratedSweep(_Sweep):
    kind: Literal["unvibrated"]


class FrequencyGammaSweep(_Sweep):
    kind: Literal["frequency_gamma"]
    gammas: Annotated[list[PositiveFloat], Field(min_length=1)]
    frequencies_hz: Values
    within_stroke: bool = Field(False, description="start each Γ's span at the stroke's lowest frequency")


class AmplitudeSweep(_Sweep):
    kind: Literal["amplitude"]
    gamma: PositiveFloat
    amplitudes_mm: Values


class VmaxSweep(_Sweep):
    kind: Literal["vmax"]
    gammas: Annotated[list[PositiveFloat], Field(min_length=1)]
    vmax_m_s: Values


class VmaxRange(_Model):
    """The v_max an adaptive sweep may choose from, ``start`` to ``stop`` [m/s]."""

    start: PositiveFloat
    stop: PositiveFloat

    @model_validator(mode="after")
    def _ordered(self):
        if self.stop <= self.start:
            raise ValueError(f"stop ({self.stop:g}) must be above start ({self.start:g})")
        return self


class VmaxAdaptiveSweep(_Sweep):
    """Φ/Φ0 against v_max at Γ ≥ 2 with the points chosen as the run goes, for α of Eqn 5.

    It starts from Φ0 and ``initial_points`` log-spaced v_max over the range, each measured
    ``min_repeats`` times; after every acquisition it fits Eqn 5 and takes the acquisition (a
    new v_max, another repeat of a point, or of Φ0) that most reduces α's variance per lab
    second, keeping points on the plateau (s/d ≥ ``plateau_gap_ratio``) out of α's fit. It stops
    when α's relative error is at most ``alpha_rel_error`` or ``max_lab_hours`` are spent.
    """

    kind: Literal["vmax_adaptive"]
    gammas: Annotated[list[Annotated[float, Field(ge=2.0)]], Field(min_length=1)] = Field(
        description="accelerations to choose from (Γ ≥ 2: a fluidized bed, where Eqn 5 holds)"
    )
    vmax_m_s: VmaxRange
    alpha_rel_error: float = Field(0.01, gt=0, lt=1, description="stop when α's relative standard error is this")
    max_lab_hours: float = Field(4.0, gt=0, le=200, description="stop when the sweep has used this much lab time")
    initial_points: int = Field(3, ge=1, le=20, description="log-spaced v_max measured before the first choice")
    min_repeats: int = Field(3, ge=2, le=20, description="repeats of a new point (its std needs several)")
    plateau_gap_ratio: float = Field(
        physics.PLATEAU_GAP_RATIO, gt=0, le=2, description="s/d at which the plateau starts (paper: 0.4)"
    )


Sweep = Annotated[
    UnvibratedSweep | FrequencyGammaSweep | AmplitudeSweep | VmaxSweep | VmaxAdaptiveSweep,
    Field(discriminator="kind"),
]
#: The sweeps a protocol may have, one class a kind (its ``kind`` literal), read from ``Sweep``.
SWEEP_CLASSES: tuple[type[BaseModel], ...] = get_args(get_args(Sweep)[0])
#: The sweep kinds, read from the classes: ``("unvibrated", "frequency_gamma", ...)``.
SWEEP_KINDS: tuple[str, ...] = tuple(get_args(c.model_fields["kind"].annotation)[0] for c in SWEEP_CLASSES)


class SettleSpec(_Model):
    """When Γ counts as settled before an acquisition."""

    tolerance_db: float = Field(0.1, gt=0, le=3)
    hold_s: float = Field(1.0, ge=0, le=60)
    timeout_s: float = Field(30.0, gt=0, le=600)


#: The longest protocol name (the run folder's name starts with it; a file name has ≤ 255 bytes).
NAME_MAX_CHARS = 120

#: A ``[metadata]`` value: text, a number or a flag.
MetadataValue = StrictBool | StrictInt | float | str
METADATA_KEY = re.compile(r"[a-z][a-z0-9_]*")


class ProtocolSpec(_Model):
    #: names the run folder (``<name>-<UTC time>``): a file name's length at most
    name: str = Field(min_length=1, max_length=NAME_MAX_CHARS)
    description: str = Field("", max_length=10_000)
    seed: int = Field(0, ge=0, le=2**63 - 1, description="seed")
    acquisition_s: float = Field(120.0, gt=0, le=3600, description="acquisition time per repeat [s]")
    repeats: int = Field(5, ge=1, le=100, description="repeats per point")
    transient_s: float = Field(2.0, ge=0, description="start of each m(t) left out of the flux fit")
    setups: Annotated[list[Setup], Field(min_length=1, alias="setup")]
    sweeps: Annotated[list[Sweep], Field(min_length=1, alias="sweep")]
    settle: SettleSpec = SettleSpec()
    #: What the lab records beside the data (``[metadata]``: operator, bead_batch,
    #: humidity_percent, notes, ...): kept in the manifest and as summary columns
    metadata: dict[str, MetadataValue] = Field(default_factory=dict)

    #: Names pydantic puts into error locations for union members; hidden from people.
    loc_tags: ClassVar[frozenset[str]] = frozenset(SWEEP_KINDS)

    @field_validator("name")
    @classmethod
    def _a_folder_name(cls, name: str):
        if any(ch in name for ch in "/\\") or not name.isprintable():
            raise ValueError("no control characters, NUL or slashes: it names the run folder")
        return name

    @model_validator(mode="after")
    def _consistent(self):
        if self.transient_s >= self.acquisition_s:
            raise ValueError(
                f"transient_s ({self.transient_s:g} s) must be shorter than acquisition_s ({self.acquisition_s:g} s)"
            )
        for key in self.metadata:
            if not METADATA_KEY.fullmatch(key):
                raise ValueError(f"metadata.{key}: a key is lowercase letters, digits and _ (e.g. humidity_percent)")
            if key in SUMMARY_COLUMNS:
                raise ValueError(f"metadata.{key}: the summary has a column of that name; choose another key")
        adaptive = [i for i, sweep in enumerate(self.sweeps) if isinstance(sweep, VmaxAdaptiveSweep)]
        if adaptive and len(self.sweeps) > 1:
            raise ValueError(
                f"sweep[{adaptive[0]}]: a vmax_adaptive sweep is its protocol's only sweep "
                f"(it measures its own Φ0 and chooses its points); put the other sweeps in another protocol"
            )
        for i, sweep in enumerate(self.sweeps):
            for s in sweep.setups or []:
                if not 0 <= s < len(self.setups):
                    raise ValueError(f"sweep[{i}].setups: no setup {s} (there are {len(self.setups)}, from 0)")
        return self

    #: Fields a run may override: the one list (``labflux run`` makes its options
    #: ``--seed/--acquisition-s/--repeats`` of it, ``with_overrides`` and a resume read it).
    overridable: ClassVar[tuple[str, ...]] = ("seed", "acquisition_s", "repeats")

    def with_overrides(self, names: dict[str, str] | None = None, **overrides) -> ProtocolSpec:
        """This protocol with some fields replaced (a value of None keeps the file's).

        A bad value raises ``UserError`` naming the option as the person gave it: ``names``
        maps a field to that (``{"repeats": "--repeats"}``); by default the field's own name.
        """
        names = names or {}
        unknown = sorted(set(overrides) - set(self.overridable))
        if unknown:
            raise UserError(f"cannot override {', '.join(unknown)} (only {', '.join(self.overridable)})")
        given = {k: v for k, v in overrides.items() if v is not None}
        for key, value in given.items():
            problem = _range_problem(key, type(self).model_fields[key], value)
            if problem:
                raise UserError(f"{names.get(key, key)} must be {problem} (got {value:g})")
        data = {**self.model_dump(by_alias=True), **given}
        try:
            return ProtocolSpec.model_validate(data)
        except ValidationError as exc:
            err = exc.errors()[0]
            msg = err["msg"].removeprefix("Value error, ")
            options = ", ".join(names.get(k, k) for k in given) or "the protocol"
            raise UserError(f"{options}: {msg}") from None


def _range_problem(name: str, info, value) -> str | None:
    """The allowed range of a numeric field in words, when ``value`` is outside it."""
    bounds = {
        type(m).__name__: getattr(m, type(m).__name__.lower())
        for m in info.metadata
        if type(m).__name__ in ("Ge", "Gt", "Le", "Lt")
    }
    unit = " s" if name.endswith("_s") else ""
    try:
        ok = math.isfinite(value)
    except TypeError:
        return None
    ok = ok and all(
        (
            value >= bounds["Ge"] if "Ge" in bounds else True,
            value > bounds["Gt"] if "Gt" in bounds else True,
            value <= bounds["Le"] if "Le" in bounds else True,
            value < bounds["Lt"] if "Lt" in bounds else True,
        )
    )
    if ok:
        return None
    lo = ("[", bounds["Ge"]) if "Ge" in bounds else ("(", bounds["Gt"]) if "Gt" in bounds else None
    hi = ("]", bounds["Le"]) if "Le" in bounds else (")", bounds["Lt"]) if "Lt" in bounds else None
    if lo and hi and lo[0] == "[" and hi[0] == "]" and float(lo[1]).is_integer() and float(hi[1]).is_integer():
        return f"between {lo[1]:g} and {hi[1]:g}{unit}"
    if lo and hi:
        return f"in {lo[0]}{lo[1]:g}, {hi[1]:g}{hi[0]}{unit}"
    if lo:
        return f"{'≥' if lo[0] == '[' else '>'} {lo[1]:g}{unit}"
    if hi:
        return f"{'≤' if hi[0] == ']' else '<'} {hi[1]:g}{unit}"
    return "a finite number"  # a field without bounds, given inf or nan


def load_protocol(path_or_name: str | Path) -> ProtocolSpec:
    """A protocol file, or a shipped protocol by name (``quickstart``)."""
    return load_model(resolve_protocol(path_or_name), ProtocolSpec, what="protocol file")


__all__ = [
    "ProtocolSpec",
    "Setup",
    "Sweep",
    "SWEEP_KINDS",
    "SettleSpec",
    "Span",
    "VmaxAdaptiveSweep",
    "VmaxRange",
    "load_protocol",
    "_values",
]
