"""The campaigns ``labflux serve`` shows: a folder directly under a served folder holding a
``campaign.jsonl`` (``labflux.campaigns.journal``), its runs (``runs/``) with their status, the
timetable of visits its runner wrote as it started (``timetable.json``: the web does not plan),
and whether it runs now (the process its journal names last is alive)."""

from __future__ import annotations

import json
import os
import pathlib
import shlex

from labflux.campaigns.journal import JOURNAL_NAME, TIMETABLE_NAME, CampaignEvent, CampaignJournal
from labflux.errors import DataError, UserError
from labflux.safety.stop_request import process_alive
from labflux.store.reader import read_manifest
from labflux.web.catalog import RUN_ID_RE, _inside


def campaign_folders(roots) -> list[tuple[str, pathlib.Path, pathlib.Path]]:
    """(id, folder, served root) of each campaign under the served folders."""
    found: dict[str, tuple[str, pathlib.Path, pathlib.Path]] = {}
    for root in roots:
        try:
            names = sorted(e.name for e in os.scandir(root) if e.is_dir(follow_symlinks=False))
        except OSError:
            continue
        for name in names:
            path = pathlib.Path(root) / name
            if name in found or not RUN_ID_RE.fullmatch(name) or not _inside(path, pathlib.Path(root)):
                continue
            journal = path / JOURNAL_NAME
            if journal.is_file() and not journal.is_symlink():
                found[name] = (name, path, pathlib.Path(root))
    return list(found.values())


def find_campaign(roots, campaign_id: str) -> pathlib.Path | None:
    return next((path for cid, path, _ in campaign_folders(roots) if cid == campaign_id), None)


def _last_pid(events: list[dict]) -> int | None:
    pid = None
    for e in events:
        if e.get("event") in (CampaignEvent.STARTED, CampaignEvent.RESUMED) and isinstance(e.get("pid"), int):
            pid = e["pid"]
    return pid


def campaign_status(folder: pathlib.Path) -> tuple[str, dict]:
    """("complete" | "running" | "stopped" | "unreadable", the journal's state as JSON)."""
    journal = CampaignJournal(folder)
    try:
        events = journal.events()
        state = journal.state()
    except DataError as exc:
        return "unreadable", {"error": str(exc)}
    if state.finished:
        status = "complete"
    else:
        pid = _last_pid(events)
        status = "running" if pid is not None and process_alive(pid) else "stopped"
    return status, {"state": state, "events": events}


def campaign_json(campaign_id: str, folder: pathlib.Path) -> dict:
    """One campaign: its name, status, runs (status and progress from their manifests), the
    timetable of visits, and the command that resumes it when it stopped."""
    status, read = campaign_status(folder)
    if status == "unreadable":
        return {"id": campaign_id, "status": status, "error": read["error"], "runs": [], "timetable": None}
    state = read["state"]
    started = state.started
    planned = started.get("runs") or []
    runs = []
    for index, protocol in enumerate(planned):
        rel = state.run_dirs.get(index)
        run = {"index": index, "protocol": pathlib.Path(str(protocol)).stem, "run_id": None, "status": "not started"}
        if rel:
            run["run_id"] = pathlib.Path(rel).name
            try:
                run["status"] = str(read_manifest(folder / rel).get("status") or "unknown")
            except (UserError, OSError, ValueError):
                run["status"] = "unreadable"
        elif index in state.starting:
            run["status"] = "starting"
        runs.append(run)
    source = started.get("source")
    resume = (
        shlex.join(["labflux", "campaign", "run", str(source), "--resume", str(folder)])
        if status == "stopped" and source
        else None
    )
    return {
        "id": campaign_id,
        "name": started.get("name"),
        "status": status,
        "runs": runs,
        "timetable": read_timetable(folder),
        "resume_command": resume,
    }


def read_timetable(folder: pathlib.Path) -> dict | None:
    """The timetable the runner wrote (None: a campaign started before it wrote one)."""
    path = folder / TIMETABLE_NAME
    if path.is_symlink():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def resume_campaign_words(folder: pathlib.Path) -> list[str]:
    """The words after ``labflux`` that resume the campaign (its file as it was given, from
    the campaign's start, and ``--resume`` its folder)."""
    started = CampaignJournal(folder).state().started
    source = started.get("source")
    if not source:
        raise ValueError("the campaign's journal does not say which file it started with")
    return ["campaign", "run", str(source), "--resume", str(folder)]
