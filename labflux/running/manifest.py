"""A run's manifest when it starts: the resolved protocol, the rig, the backend, versions, times.

``provenance`` is ``labflux.provenance.collect()`` (the code, the environment, the host);
``commit`` repeats its source commit (None unless labflux is its own checkout) for readers of
the manifests before it; ``calibrations`` is the rig's (the certificates in force, the checks
made before the run; empty on the simulated rig)."""

from __future__ import annotations

from labflux import provenance as _provenance
from labflux.hal import Rig
from labflux.protocol.plan import Plan
from labflux.store import utc_now
from labflux.version import __version__


def new_manifest(plan: Plan, protocol_path: str, protocol_sha256: str, rig: Rig, flux_model: str) -> dict:
    provenance = _provenance.collect()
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
        # the operator steps' grouping the plan was made with: a resume plans with the same
        "visits": plan.rig.visits.model_dump(mode="json") if plan.rig is not None else None,
        # what of it is operator steps, and whether they cost rig time (a person does them):
        # every ETA counts with both (labflux.protocol.labtime.eta)
        "estimated_operator_s": plan.operator_total_s,
        "operator_spends_rig_time": bool(rig.operator.waits_for_person),
        "started_utc": utc_now(),
        "finished_utc": None,
        "commit": (provenance["source"] or {}).get("commit"),
        "provenance": provenance,
        "calibrations": rig.calibrations or {"certificates": [], "checks": []},
    }
