"""The protocols and DEM scenes that ship with labflux, found wherever it is installed.

They live in the repository's ``protocols/`` folder and install as the package data of
``labflux.protocols``, so ``labflux run quickstart`` works from any directory, in a clone or
from a wheel. A name that is also a path on disk is read from disk (a path always wins).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from labflux.errors import UserError


def protocols_dir() -> Path:
    """The folder of the shipped protocol files."""
    return Path(str(resources.files("labflux.protocols")))


def scenes_dir() -> Path:
    """The folder of the shipped DEM scene files (``paper_beads/`` below it)."""
    return protocols_dir() / "scenes"


def shipped_protocols() -> dict[str, Path]:
    """Shipped protocol name → file, in name order."""
    return {p.stem: p for p in sorted(protocols_dir().glob("*.toml"))}


def resolve_protocol(name_or_path: str | Path) -> Path:
    """A protocol file on disk, or a shipped protocol by name (``quickstart`` or ``quickstart.toml``).

    Raises ``UserError`` naming the shipped protocols when it is neither.
    """
    path = Path(name_or_path)
    if path.exists():
        return path
    shipped = shipped_protocols()
    stem = path.name[:-5] if path.name.endswith(".toml") else path.name
    # "protocols/quickstart.toml" from outside a clone means the shipped one as well
    if stem in shipped and (path.parent == Path(".") or path.parent.name == "protocols"):
        return shipped[stem]
    raise UserError(
        f"{name_or_path}: no such protocol file, and no shipped protocol of that name "
        f"(shipped: {', '.join(shipped) or 'none'}; `labflux protocols list` describes them)"
    )


def shipped_rigs() -> dict[str, Path]:
    """Shipped rig file name → file (``protocols/rigs/``: simulated rigs for rehearsals)."""
    return {p.stem: p for p in sorted((protocols_dir() / "rigs").glob("*.toml"))}


def resolve_rig(name_or_path: str | Path) -> Path:
    """A rig file on disk, or a shipped rig by name; an unknown name is returned as it is, for
    the rig file's reader to say it does not exist."""
    path = Path(name_or_path)
    if path.exists():
        return path
    stem = path.name[:-5] if path.name.endswith(".toml") else path.name
    return shipped_rigs().get(stem, path) if len(path.parts) == 1 else path


def shipped_scenes() -> dict[str, Path]:
    """Shipped scene name (its file's stem) → file, every folder below ``protocols/scenes``."""
    return {p.stem: p for p in sorted(scenes_dir().rglob("*.toml"))}


def resolve_scene(name_or_path: str | Path) -> Path:
    """A scene file on disk, or a shipped scene by name (``liggghts_discharge``) or by its path
    in a clone (``protocols/scenes/paper_beads/...toml``). An unknown name is returned as it is,
    for the scene reader to say it does not exist."""
    path = Path(name_or_path)
    if path.exists():
        return path
    parts = path.parts
    if "scenes" in parts:  # protocols/scenes/... from outside a clone
        inside = scenes_dir().joinpath(*parts[parts.index("scenes") + 1 :])
        if inside.exists():
            return inside
    stem = path.name[:-5] if path.name.endswith(".toml") else path.name
    shipped = shipped_scenes()
    if len(parts) == 1 and stem in shipped:
        return shipped[stem]
    return path
