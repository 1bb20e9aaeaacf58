"""A run as an RO-Crate (the ``rocrate`` library): a folder with the run's files and
``ro-crate-metadata.json`` describing the run as a Process Run (Workflow Run Crate profiles,
https://w3id.org/ro/wfrun/process/0.5):

- the run is a ``CreateAction``: ``instrument`` the software that acquired it (labflux, its
  version, commit and dirty state, Python's and each dependency's version where the run
  recorded them) and the protocol (``protocol.json``, the resolved protocol, a ``HowTo``: the
  plan); ``object`` the protocol and the rig as the run recorded it; ``result`` every file of
  the run; ``startTime``, ``endTime``, ``actionStatus`` from its manifest;
- the journal (``journal.jsonl``) is what happened, one typed record a line;
- each operator step done and each confirmation the journal records is an ``Action`` (its kind,
  its message, when, and who confirmed where the journal says), listed in the root's
  ``mentions`` with the run's action;
- the instruments (``IndividualProduct``: the identities the run read, the sensors' serial
  numbers) with their calibration certificates (``CreativeWork``) where the run recorded them;
- the export itself is a second ``CreateAction`` by the exporting labflux and rocrate.

Only the files the run journaled a digest for are put in the crate (each with its SHA-256),
and ``labflux verify`` is not needed to trust them: the digest travels with each.
"""

from __future__ import annotations

import datetime as _dt
import json
import pathlib
import tempfile

from labflux.analysis.runs import Run
from labflux.store import read_journal
from labflux.store.contract import JOURNAL_NAME, MANIFEST_NAME, SUMMARY_CSV_NAME, SUMMARY_PARQUET_NAME
from labflux.store.integrity import recorded_digests
from labflux.store.records import OperatorConfirmed, OperatorStepDone, OperatorStepExtra, read_record
from labflux.version import __version__

PROCESS_RUN_CRATE = "https://w3id.org/ro/wfrun/process/0.5"
PROTOCOL_FILE_NAME = "protocol.json"

_FORMATS = {".csv": "text/csv", ".parquet": "application/vnd.apache.parquet", ".json": "application/json"}
_DESCRIPTIONS = {
    MANIFEST_NAME: "the run's manifest: resolved protocol, rig, backend, provenance, times, status",
    JOURNAL_NAME: "what happened: the run's journal, one typed record a line, each with the hash of the one before",
    SUMMARY_CSV_NAME: "one row a point: Φ, the repeats' error and the uncertainty budget (CSV)",
    SUMMARY_PARQUET_NAME: "one row a point: Φ, the repeats' error and the uncertainty budget (Parquet)",
    "run.log": "the run's log for people",
}


def _software(crate, m: dict):
    """The labflux that acquired the run, as its manifest says, with what it depended on."""
    from rocrate.model.softwareapplication import SoftwareApplication

    prov = m.get("provenance") or {}
    source = prov.get("source") or {}
    props: dict[str, object] = {
        "name": "labflux",
        "softwareVersion": str(prov.get("labflux_version") or m.get("labflux_version") or "unknown"),
        "description": "instrument control and acquisition of the granular-flux experiment",
    }
    commit = source.get("commit") or m.get("commit")
    if commit:
        props["identifier"] = f"git:{commit}"
        dirty = source.get("dirty")
        props["labflux:dirty"] = dirty if isinstance(dirty, bool) else "not recorded"
        if source.get("diff_sha256"):
            props["labflux:diff_sha256"] = source["diff_sha256"]
    requirements = []
    python = prov.get("python") or {}
    if python.get("version"):
        requirements.append(
            crate.add(
                SoftwareApplication(
                    crate,
                    "#python",
                    properties={
                        "name": f"Python ({python.get('implementation') or 'CPython'})",
                        "softwareVersion": python["version"],
                    },
                )
            )
        )
    for name, version in sorted((prov.get("dependencies") or {}).items()):
        if version:
            requirements.append(
                crate.add(
                    SoftwareApplication(
                        crate, f"#dependency-{name}", properties={"name": name, "softwareVersion": str(version)}
                    )
                )
            )
    if not requirements:
        props["description"] = f"{props['description']} (the run recorded no versions of its dependencies)"
    app = crate.add(SoftwareApplication(crate, "#labflux-acquiring", properties=props))
    if requirements:
        app["softwareRequirements"] = requirements
    return app


def _instruments(crate, m: dict) -> list:
    """The rig's instruments as the run recorded them, each with its certificates."""
    from rocrate.model.contextentity import ContextEntity

    rig = m.get("rig") or {}
    config = rig.get("config") or {}
    out = []
    identities = rig.get("instruments") or {}
    if m.get("backend") == "sim" or not identities:
        out.append(
            crate.add(
                ContextEntity(
                    crate,
                    "#instrument-rig",
                    properties={
                        "@type": "IndividualProduct",
                        "name": f"labflux {m.get('backend', '?')} rig",
                        "description": "the simulated rig (labflux.sim): the instruments' physics, no hardware"
                        if m.get("backend") == "sim"
                        else "the rig (the run recorded no instrument identities)",
                    },
                )
            )
        )
    for role, ident in sorted(identities.items()):
        if not isinstance(ident, dict):
            continue
        props = {"@type": "IndividualProduct", "name": role}
        for key, schema_key in (
            ("manufacturer", "manufacturer"),
            ("model", "model"),
            ("serial_number", "serialNumber"),
        ):
            if ident.get(key):
                props[schema_key] = str(ident[key])
        props["labflux:identity"] = json.dumps(ident, ensure_ascii=False, default=str)
        out.append(crate.add(ContextEntity(crate, f"#instrument-{role}", properties=props)))
    for i, sensor in enumerate(config.get("sensors") or []):
        props = {
            "@type": "IndividualProduct",
            "name": f"accelerometer_{'ab'[i] if i < 2 else i}",
            "serialNumber": str(sensor.get("serial_number", "")),
            "labflux:sensitivity_mv_per_g": sensor.get("sensitivity_mv_per_g"),
        }
        if sensor.get("calibrated"):
            props["labflux:calibrated"] = str(sensor["calibrated"])
        out.append(
            crate.add(ContextEntity(crate, f"#instrument-accelerometer_{'ab'[i] if i < 2 else i}", properties=props))
        )
    by_id = {e.id: e for e in out}
    for cert in (m.get("calibrations") or {}).get("certificates") or []:
        if not isinstance(cert, dict):
            continue
        role = str(cert.get("role", "?"))
        entity = crate.add(
            ContextEntity(
                crate,
                f"#certificate-{cert.get('certificate_id', role)}",
                properties={
                    "@type": "CreativeWork",
                    "name": f"calibration certificate {cert.get('certificate_id', '?')}",
                    "identifier": str(cert.get("certificate_id", "")),
                    "publisher": str(cert.get("laboratory", "")),
                    "dateCreated": str(cert.get("calibrated", "")),
                    "expires": str(cert.get("due", "")),
                    "labflux:certificate": json.dumps(cert, ensure_ascii=False, default=str),
                },
            )
        )
        instrument = by_id.get(f"#instrument-{role}")
        if instrument is not None:
            entity["about"] = instrument
            instrument["subjectOf"] = entity
    return out


def _operator_actions(crate, events: list[dict], run_action) -> list:
    """Each operator step done, unforeseen step and confirmation the journal records, an Action."""
    from rocrate.model.contextentity import ContextEntity

    agents: dict[str, object] = {}

    def agent(by: str | None):
        key = by or "operator"
        if key not in agents:
            agents[key] = crate.add(
                ContextEntity(crate, f"#agent-{key}", properties={"@type": "Person", "name": f"the {key}"})
            )
        return agents[key]

    out = []
    for n, ev in enumerate(events):
        rec = read_record(ev)
        if isinstance(rec, OperatorStepDone):
            props = {"@type": "Action", "name": f"operator step: {rec.kind}", "description": rec.message}
        elif isinstance(rec, OperatorStepExtra):
            props = {"@type": "Action", "name": f"unforeseen operator step: {rec.kind}", "description": rec.message}
        elif isinstance(rec, OperatorConfirmed):
            props = {
                "@type": "Action",
                "name": f"operator confirmed step {rec.step}",
                "description": f"confirmation {rec.wait} of the run" + (f", from {rec.address}" if rec.address else ""),
                "agent": agent(rec.by),
            }
        else:
            continue
        if isinstance(ev.get("utc"), str):
            props["endTime"] = ev["utc"]
        props["actionStatus"] = "CompletedActionStatus"
        action = crate.add(ContextEntity(crate, f"#operator-action-{n}", properties=props))
        action["isPartOf"] = run_action
        out.append(action)
    return out


def write_ro_crate(run: Run, target: pathlib.Path) -> None:
    """Write the RO-Crate of ``run`` as the folder ``target`` (new: the caller replaces it whole)."""
    import rocrate
    from rocrate.model.contextentity import ContextEntity
    from rocrate.model.softwareapplication import SoftwareApplication
    from rocrate.rocrate import ROCrate

    m = run.manifest
    events = read_journal(run.path / JOURNAL_NAME)
    crate = ROCrate()
    crate.name = f"labflux run {run.run_id}"
    crate.description = (
        f"The run {run.run_id} of the protocol {run.protocol_name} on the {m.get('backend', '?')} backend: "
        "m(t) of every repeat, a summary with Φ and its uncertainty budget per point, the journal of what happened."
    )
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    crate.root_dataset["datePublished"] = now
    profile = crate.add(
        ContextEntity(
            crate,
            PROCESS_RUN_CRATE,
            properties={"@type": "CreativeWork", "name": "Process Run Crate", "version": "0.5"},
        )
    )
    crate.root_dataset["conformsTo"] = profile

    results = []
    for name, record in sorted(recorded_digests(events).items()):
        source = run.path / name
        if not source.is_file():
            continue
        props = {"name": name, "sha256": record["sha256"], "contentSize": str(source.stat().st_size)}
        props["encodingFormat"] = _FORMATS.get(
            source.suffix, "application/x-ndjson" if name == JOURNAL_NAME else "text/plain"
        )
        props["description"] = _DESCRIPTIONS.get(name, "m(t) of one repeat" if name.startswith("data/") else name)
        results.append(crate.add_file(source, dest_path=name, properties=props))
    for name in (JOURNAL_NAME, "run.log"):  # appended to, so not digested: as they are now
        if (run.path / name).is_file() and not any(f.id == name for f in results):
            results.append(
                crate.add_file(
                    run.path / name,
                    dest_path=name,
                    properties={
                        "name": name,
                        "description": _DESCRIPTIONS[name],
                        "encodingFormat": "application/x-ndjson" if name == JOURNAL_NAME else "text/plain",
                    },
                )
            )
    with tempfile.TemporaryDirectory(prefix="labflux-crate-") as tmp:
        protocol_path = pathlib.Path(tmp) / PROTOCOL_FILE_NAME
        protocol_path.write_text(json.dumps(m.get("protocol") or {}, indent=2, ensure_ascii=False, default=str) + "\n")
        protocol = crate.add_file(
            protocol_path,
            dest_path=PROTOCOL_FILE_NAME,
            properties={
                "@type": ["File", "HowTo"],
                "name": f"protocol {run.protocol_name}",
                "description": f"the plan: the protocol as the run resolved it (from {m.get('protocol_path')}, "
                f"SHA-256 {m.get('protocol_sha256')})",
                "encodingFormat": "application/json",
            },
        )
        rig = crate.add(
            ContextEntity(
                crate,
                "#rig-configuration",
                properties={
                    "@type": "PropertyValue",
                    "name": "rig configuration",
                    "value": json.dumps((m.get("rig") or {}).get("config") or {}, ensure_ascii=False, default=str),
                },
            )
        )
        software = _software(crate, m)
        instruments = _instruments(crate, m)
        status = m.get("status")
        run_action = crate.add_action(
            software,
            identifier=f"#run-{run.run_id}",
            object=[protocol, rig],
            result=results,
            properties={
                "name": f"labflux run {run.run_id}",
                "startTime": m.get("started_utc"),
                "endTime": m.get("finished_utc"),
                "actionStatus": "CompletedActionStatus" if status == "complete" else "FailedActionStatus",
                "description": f"status {status!r}" + (f": {m['reason']}" if m.get("reason") else ""),
            },
        )
        run_action["instrument"] = [software, protocol, *instruments]
        actions = _operator_actions(crate, events, run_action)
        exporter = crate.add(
            SoftwareApplication(
                crate,
                "#labflux-export",
                properties={"name": "labflux export", "softwareVersion": __version__},
            )
        )
        exporter["softwareRequirements"] = crate.add(
            SoftwareApplication(
                crate, "#rocrate", properties={"name": "rocrate (ro-crate-py)", "softwareVersion": rocrate.__version__}
            )
        )
        export_action = crate.add_action(
            exporter,
            identifier="#export",
            object=results,
            properties={"name": "labflux export --to ro-crate", "endTime": now},
        )
        crate.root_dataset["mentions"] = [run_action, *actions, export_action]
        crate.write(target)
