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


def shipped_scene(relative: str) -> Path:
    """A shipped scene file by its path below ``protocols/scenes`` (e.g. ``liggghts_discharge.toml``)."""
    return scenes_dir() / relative
