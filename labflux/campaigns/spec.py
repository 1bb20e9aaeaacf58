"""A campaign file: the protocols to run, in order, with their overrides, on one rig.

```toml
name = "paper"
backend = "sim"              # or "hardware" (then rig is required)
# rig = "rig.toml"           # relative to this file
[[run]]
protocol = "quickstart"      # a shipped name, or a file relative to this file
repeats = 3                  # overrides, as labflux run's options: seed, acquisition_s, repeats
[[run]]
protocol = "fig1_hole_diameter"
[visits]                     # optional: replaces the rig file's [visits] for every run
batch = true
hours = "08:00-20:00"
```
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from labflux.errors import UserError
from labflux.rigspec import VisitsSpec
from labflux.shipped import shipped_protocols
from labflux.tomlfile import load_model


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class CampaignRun(_Model):
    protocol: str = Field(description="a shipped protocol's name or a protocol file, relative to the campaign file")
    seed: int | None = Field(None, ge=0, le=2**32 - 1, description="the protocol's seed, overridden")
    acquisition_s: float | None = Field(None, gt=0, le=86400, description="each repeat's acquisition, overridden")
    repeats: int | None = Field(None, ge=1, le=1000, description="repeats a point, overridden")
    note: str | None = Field(None, max_length=500, description="kept in the run's manifest and summary")

    @property
    def overrides(self) -> dict:
        return {"seed": self.seed, "acquisition_s": self.acquisition_s, "repeats": self.repeats}


class CampaignSpec(_Model):
    name: str = Field(min_length=1, max_length=120, description="the campaign's name, in its folder's name")
    backend: Literal["sim", "hardware"] = "sim"
    rig: str | None = Field(None, description="the rig file, relative to the campaign file")
    runs: list[CampaignRun] = Field(alias="run", min_length=1, max_length=1000)
    visits: VisitsSpec | None = None

    @field_validator("name")
    @classmethod
    def _a_folder_name(cls, name: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
            raise ValueError("letters, digits, '_', '-' and '.' only (it names the campaign's folder)")
        return name


def resolve(reference: str, base: Path) -> str:
    """A protocol or rig reference as a run takes it: a shipped name as it is, a file as an
    absolute path (relative to the campaign file's folder)."""
    name = reference[:-5] if reference.endswith(".toml") else reference
    if "/" not in reference and name in shipped_protocols():
        return name
    path = (base / reference).resolve()
    if not path.is_file():
        raise UserError(f"{reference}: no such protocol file (relative to {base}) and no shipped protocol of that name")
    return str(path)


def load_campaign(path: str | Path) -> tuple[CampaignSpec, bytes]:
    """The campaign file, checked (one message per problem, naming the field), and its bytes."""
    path = Path(path)
    spec = load_model(path, CampaignSpec, what="campaign file")
    if spec.backend == "hardware" and spec.rig is None:
        raise UserError(f'{path}: backend = "hardware" needs rig = "RIG.toml"')
    return spec, path.read_bytes()


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
