"""Scene files: a DEM setup in TOML (lab units in the keys), validated by pydantic.

A scene says what the grains are, the container (periodic box with a floor and an optional
hole), how it is filled, the drive, the stopping rule and the observables. ``load_scene``
reads a file through ``labflux.tomlfile``: one UserError, a line per problem naming the file
and the field.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflux import physics
from labflux.shipped import resolve_scene
from labflux.sim.dem import contact
from labflux.tomlfile import read_toml, validate_model


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Grains(_Model):
    diameter_mm: float = Field(gt=0.05, le=20.0)
    size_spread: float = Field(0.0, ge=0.0, le=0.5, description="relative half-width of a uniform spread of d")
    density_kg_m3: float = Field(physics.PARTICLE_DENSITY_KG_M3, gt=100.0, le=20000.0)
    youngs_modulus_pa: float = Field(gt=1.0e4, le=1.0e12)
    poisson_ratio: float = Field(0.3, ge=0.0, lt=0.5)
    restitution: float = Field(0.9, gt=0.0, le=1.0)
    friction: float = Field(0.5, ge=0.0, le=2.0)


class Container(_Model):
    box_x_mm: float = Field(gt=0.0)
    box_y_mm: float = Field(gt=0.0)
    hole_diameter_mm: float = Field(0.0, ge=0.0, description="0: closed floor")
    lateral: Literal["periodic", "cylinder"] = Field("periodic", description="periodic box, or a cylinder wall in it")
    cylinder_diameter_mm: float | None = Field(None, gt=0.0, description="with lateral = 'cylinder', about the hole")
    sink_depth_mm: float = Field(8.0, gt=0.0, description="grains are counted this far below the floor")
    insert_low_mm: float | None = Field(None, description="reinsertion slab above the floor (default: above the fill)")
    insert_high_mm: float | None = None
    insert_speed_m_s: float = Field(0.3, ge=0.0)
    insert_every_steps: int = Field(1000, ge=1)

    @property
    def hole_diameter_m(self) -> float:
        """The hole in SI, the one conversion from the scene file's lab unit (a scene is a file
        people write, in mm); the engine and its checks use this."""
        return self.hole_diameter_mm * 1e-3

    @model_validator(mode="after")
    def _hole_fits(self):
        if self.hole_diameter_mm >= min(self.box_x_mm, self.box_y_mm):
            raise ValueError("hole_diameter_mm must be smaller than the box")
        if (self.insert_low_mm is None) != (self.insert_high_mm is None):
            raise ValueError("give both insert_low_mm and insert_high_mm, or neither")
        if (
            self.insert_low_mm is not None
            and self.insert_high_mm is not None
            and self.insert_high_mm <= self.insert_low_mm
        ):
            raise ValueError("insert_high_mm must exceed insert_low_mm")
        if self.lateral == "cylinder":
            if self.cylinder_diameter_mm is None:
                raise ValueError("lateral = 'cylinder' needs cylinder_diameter_mm")
            if self.cylinder_diameter_mm > min(self.box_x_mm, self.box_y_mm):
                raise ValueError("cylinder_diameter_mm must fit in the box")
            if self.hole_diameter_mm >= self.cylinder_diameter_mm:
                raise ValueError("hole_diameter_mm must be smaller than cylinder_diameter_mm")
        elif self.cylinder_diameter_mm is not None:
            raise ValueError("cylinder_diameter_mm needs lateral = 'cylinder'")
        return self

    @property
    def cylinder_m(self) -> float:
        if self.lateral != "cylinder" or self.cylinder_diameter_mm is None:  # the second with the first
            return 0.0
        return self.cylinder_diameter_mm * 1e-3


class Fill(_Model):
    """Initial grains: a jittered simple-cubic lattice (the LIGGGHTS bed scene's start) or
    random non-overlapping places (LIGGGHTS ``insert/pack``), lowest sites first."""

    method: Literal["lattice", "random"] = "lattice"
    volume_fraction: float = Field(0.35, gt=0.0, le=0.45, description="random fill density")
    lattice_spacing_mm: float | None = Field(None, gt=0.0, description="default: a packing fraction of 0.35")
    jitter_mm: float = Field(0.0, ge=0.0)
    z_low_mm: float = Field(0.5, ge=0.0)
    z_high_mm: float = Field(gt=0.0)
    count: int | None = Field(
        None, ge=1, description="keep only the lowest `count` sites (before a cylinder cuts the fill)"
    )
    seed: int = 123457


class Vibration(_Model):
    frequency_hz: float | None = Field(None, gt=0.0)
    gamma: float | None = Field(None, gt=0.0, le=50.0)
    amplitude_mm: float | None = Field(None, gt=0.0)
    vmax_m_s: float | None = Field(None, gt=0.0)
    frame: Literal["vessel", "floor"] = "vessel"

    @model_validator(mode="after")
    def _two_of(self):
        given = [k for k in ("frequency_hz", "gamma", "amplitude_mm", "vmax_m_s") if getattr(self, k) is not None]
        if len(given) != 2:
            raise ValueError(f"give exactly two of frequency_hz, gamma, amplitude_mm, vmax_m_s (got {given or 'none'})")
        return self

    def resolved(self) -> tuple[float, float]:
        """(frequency [Hz], amplitude [m])."""
        f, gm, a, vm = self.frequency_hz, self.gamma, self.amplitude_mm, self.vmax_m_s
        a = a * 1e-3 if a is not None else None
        if f is not None and gm is not None:
            return f, physics.amplitude_m(f, gm)
        if f is not None and a is not None:
            return f, a
        if f is not None and vm is not None:
            return f, physics.amplitude_from_vmax(f, vm)
        if gm is not None and vm is not None:
            f = physics.frequency_from_vmax(vm, gm)
            return f, physics.amplitude_from_vmax(f, vm)
        if gm is not None and a is not None:
            return physics.frequency_from_amplitude(a, gm), a
        # amplitude and vmax
        assert a is not None and vm is not None  # two of the four are given (_two_of)
        return physics.frequency_from_amplitude_and_vmax(a, vm), a


class Run(_Model):
    dt_s: float | None = Field(None, description="default: the cheapest stable step for the scene")
    skin_mm: float | None = Field(None, gt=0.0, description="default 0.2 d")
    settle_s: float = Field(0.0, ge=0.0, description="hole closed, not vibrated")
    duration_s: float | None = Field(None, gt=0.0, description="flow time after the settle")
    target_precision: float | None = Field(None, gt=0.0, lt=1.0, description="stop when SE(Φ)/Φ reaches this")
    max_duration_s: float = Field(10.0, gt=0.0)
    threads: int | None = Field(None, ge=1, le=256)
    g_m_s2: float = Field(physics.G_M_S2, ge=0.0)

    @model_validator(mode="after")
    def _one_stop(self):
        if self.duration_s is not None and self.target_precision is not None:
            raise ValueError("give duration_s or target_precision, not both")
        return self


class Observe(_Model):
    flux: bool = True
    packing_profile: bool = False
    base_contact_phase: bool = False
    kinetic_energy: bool = False
    snapshots_every_s: float = Field(0.0, ge=0.0)


class Scene(_Model):
    name: str = "scene"
    description: str = ""
    grains: Grains
    container: Container
    fill: Fill
    vibration: Vibration | None = None
    run: Run = Run()
    observe: Observe = Observe()

    @model_validator(mode="after")
    def _walls_clear_of_images(self):
        c = self.container
        if c.lateral == "cylinder" and c.cylinder_diameter_mm is not None:  # the second with the first
            need = c.cylinder_diameter_mm + 2.0 * self.grains.diameter_mm * (1 + self.grains.size_spread)
            if min(c.box_x_mm, c.box_y_mm) < need:
                raise ValueError(
                    f"the box must exceed the cylinder by two grain diameters ({need:g} mm), "
                    "so grains never meet a periodic image through the wall"
                )
        return self

    # ---- derived quantities ------------------------------------------------------------
    @property
    def d_m(self) -> float:
        return self.grains.diameter_mm * 1e-3

    def lattice_spacing_m(self) -> float:
        """The lattice fill's site spacing: the file's, or a packing fraction of 0.35 of the
        largest grains (``lattice_spacing_mm``'s default)."""
        if self.fill.lattice_spacing_mm:
            return self.fill.lattice_spacing_mm * 1e-3
        return self.d_m * (1 + self.grains.size_spread) * (math.pi / 6 / 0.35) ** (1 / 3)

    def impact_speed_m_s(self) -> float:
        """Fastest contact the scene should see: insertion fall, drive, a grain-sized drop."""
        g = self.run.g_m_s2 or physics.G_M_S2
        v = math.sqrt(2 * g * max(self.fill.z_high_mm - self.fill.z_low_mm, 1.0) * 1e-3 * 0.1) + 0.1
        c = self.container
        if c.insert_low_mm is not None and c.insert_high_mm is not None:  # both or neither
            v = max(v, c.insert_speed_m_s + math.sqrt(2 * g * 0.5 * (c.insert_high_mm - c.insert_low_mm) * 1e-3))
        if c.hole_diameter_mm > 0:
            v = max(v, math.sqrt(2 * g * c.hole_diameter_mm * 1e-3))
        if self.vibration is not None:
            f, a = self.vibration.resolved()
            v = max(v, 2.0 * physics.peak_velocity_from_amplitude(f, a))
        return v

    def time_scales(self) -> contact.TimeScales:
        gr = self.grains
        rmin = 0.5 * self.d_m * (1.0 - gr.size_spread)
        return contact.time_scales(
            rmin, gr.density_kg_m3, gr.youngs_modulus_pa, gr.poisson_ratio, self.impact_speed_m_s()
        )

    def base_dt(self, where: str = "scene") -> float:
        """dt given (and checked) or the cheapest stable one, before fitting it to the drive."""
        ts = self.time_scales()
        dt = self.run.dt_s if self.run.dt_s is not None else ts.default_dt_s()
        contact.check_dt(dt, ts, f"{where}: [run] dt_s")
        return dt

    def resolved_dt(self, where: str = "scene") -> float:
        """dt of the run: given (and checked) or the cheapest stable one; a whole fraction of the
        drive period when vibrated."""
        ts = self.time_scales()
        dt = self.run.dt_s if self.run.dt_s is not None else ts.default_dt_s()
        contact.check_dt(dt, ts, f"{where}: [run] dt_s")
        if self.vibration is not None:
            f, _ = self.vibration.resolved()
            period = 1.0 / f
            steps = math.ceil(period / dt * (1 - 1e-12))
            dt = period / steps
        return dt

    def hash(self) -> str:
        """Stable hash of everything that changes the physics (not the name or the threads)."""
        data = self.model_dump(exclude={"name": True, "description": True, "run": {"threads"}})
        blob = json.dumps(data, sort_keys=True, default=float).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def parse_scene(data: dict, where: str = "scene") -> Scene:
    """A scene from a parsed table (a file's, or one built in code): every problem one line
    naming ``where`` and the field; an unstable dt is refused here too."""
    scene = validate_model(data, Scene, where)
    scene.resolved_dt(str(where))  # refuse an unstable dt up front
    return scene


def load_scene(path: str | Path) -> Scene:
    """A scene file, or a shipped scene by name, checked as ``parse_scene`` checks it
    (``labflux.tomlfile``'s messages)."""
    p = resolve_scene(path)
    return parse_scene(read_toml(p, "scene file"), str(p))
