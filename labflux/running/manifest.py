"""A run's manifest when it starts: the resolved protocol, the rig, the backend, versions, times."""

from __future__ import annotations

import subprocess
from pathlib import Path

from labflux.hal import Rig
from labflux.protocol.plan import Plan
from labflux.store import utc_now
from labflux.version import __version__


def new_manifest(plan: Plan, protocol_path: str, protocol_sha256: str, rig: Rig, flux_model: str) -> dict:
    return {
        "labflux_version": __version__,
        "status": "planned",
        "backend": rig.backend,
        "flux_model": flux_model,
        "seed": plan.protocol.seed,
        "protocol_path": protocol_path,
        "protocol_sha256": protocol_sha256,
        "protocol": plan.protocol.model_dump(mode="json"),
        "rig": rig.description,
        "n_points": len(plan.points),
        "n_acquisitions": plan.n_acquisitions,
        "estimated_lab_s": plan.duration_s,
        # what of it is operator steps, and whether they cost rig time (a person does them):
        # every ETA counts with both (labflux.protocol.labtime.eta)
        "estimated_operator_s": plan.operator_total_s,
        "operator_spends_rig_time": bool(rig.operator.waits_for_person),
        "started_utc": utc_now(),
        "finished_utc": None,
        "commit": _git_commit(),
    }


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=2
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None
