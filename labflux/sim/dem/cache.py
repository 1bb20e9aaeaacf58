"""The DEM's disk cache: settled beds (by the settle's inputs and dt) and scene results (by
scene hash), under ``cache_dir()`` (``LABFLUX_DEM_CACHE`` moves it); both only from the same
``ENGINE_VERSION``."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from labflux.sim.dem.scene import Scene

if TYPE_CHECKING:
    from labflux.sim.dem.engine import Engine


#: The DEM engine's version, in the settled beds' keys and in every stored result: raised with
#: any change that alters what a scene gives, even in the last bit, so that nothing an older
#: engine computed is reused. 1: the scalar one-pass step; 2: the SIMD pair pass with the hot
#: and cold parts of the list (2026-12-15).
ENGINE_VERSION = 2


def cache_dir() -> Path:
    """Where settled beds and scene results are kept (``LABFLUX_DEM_CACHE`` overrides)."""
    p = Path(os.environ.get("LABFLUX_DEM_CACHE", Path.home() / ".cache" / "labflux" / "dem"))
    p.mkdir(parents=True, exist_ok=True)
    return p


def _settle_key(scene: Scene, dt: float) -> str:
    data = scene.model_dump(
        include={
            "grains": True,
            "fill": True,
            "container": {"box_x_mm", "box_y_mm"},
            "run": {"settle_s", "skin_mm", "g_m_s2"},
        }
    )
    data["dt"] = dt
    data["engine_version"] = ENGINE_VERSION
    if scene.container.lateral == "cylinder":
        data["cylinder_diameter_mm"] = scene.container.cylinder_diameter_mm
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def settled_bed_path(scene: Scene, dt: float, where: Path | None = None) -> Path:
    """The settled bed of ``scene`` at step ``dt`` in ``where`` (default ``cache_dir()``)."""
    return (where or cache_dir()) / f"settled-{_settle_key(scene, dt)}.npz"


def load_settled_bed(path: Path, eng: Engine) -> bool:
    """Put the settled bed at ``path`` into ``eng`` (made from the same scene); False if none."""
    if not path.exists():
        return False
    z = np.load(path)
    eng.x[:], eng.v[:], eng.w[:], eng.whist[:] = z["x"], z["v"], z["w"], z["whist"]
    if "chist" in z:
        eng.chist[:] = z["chist"]
    return True


def store_settled_bed(path: Path, eng: Engine) -> None:
    """Write ``eng``'s grains to ``path`` atomically (two workers settling the same bed each
    write their own temporary file; the last rename wins, and both are the same bed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, x=eng.x, v=eng.v, w=eng.w, whist=eng.whist, chist=eng.chist)
    os.replace(tmp, path)


def results_dir() -> Path:
    """Scene results by scene hash, shared by ``labflux simulate``, the DEM flux model and
    ``labflux bench dem beverloo``: a scene computed once is never computed again."""
    p = cache_dir() / "results"
    p.mkdir(parents=True, exist_ok=True)
    return p


def result_path(scene: Scene, where: Path | None = None) -> Path:
    return (where or results_dir()) / f"{scene.hash()}.json"


def load_cached_result(scene: Scene, where: Path | None = None) -> dict | None:
    """The stored result of ``scene``, or None if there is none from this ``ENGINE_VERSION``."""
    path = result_path(scene, where)
    if not path.exists():
        return None
    try:
        result = json.loads(path.read_text())
    except (OSError, ValueError):  # a torn or foreign file: compute again
        return None
    if not isinstance(result, dict) or result.get("engine_version") != ENGINE_VERSION:
        return None  # another engine's (or a foreign file): computed again, and replaced
    return result


def store_result(scene: Scene, result: dict, where: Path | None = None) -> Path:
    """Write a result atomically (a crash leaves the old file or none, never half a file),
    marked with this ``ENGINE_VERSION``."""
    path = result_path(scene, where)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({**result, "engine_version": ENGINE_VERSION}))
    os.replace(tmp, path)
    return path


def result_dict(res) -> dict:
    """A result (``runner.SceneResult``) as stored and printed: everything but the
    kinetic-energy trace (large)."""
    d = res.to_dict()
    d["observables"] = {k: v for k, v in d["observables"].items() if k != "kinetic_energy_J"}
    return d
