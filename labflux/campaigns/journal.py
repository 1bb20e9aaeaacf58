"""The campaign's journal: ``campaign.jsonl`` in the campaign folder, one JSON line an event,
appended and synced before the campaign goes on, so a campaign killed anywhere resumes.

Events: ``campaign_started`` (the file's digest, the runs resolved), ``run_starting`` (before a
run's folder exists), ``run_started`` (its folder), ``run_finished`` (its status),
``campaign_stopped`` (why), ``campaign_finished``. A last line torn by a crash is kept aside as
``campaign.jsonl.torn`` and dropped, never completed.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path

from labflux.errors import DataError
from labflux.safefile import atomic_write_bytes, open_append

JOURNAL_NAME = "campaign.jsonl"
#: The campaign folder's folder of run folders.
RUNS_FOLDER = "runs"
#: The campaign's timetable of visits, written by the runner as the campaign starts (JSON: the
#: dry run's lines; ``labflux serve`` shows it, as it does not plan).
TIMETABLE_NAME = "timetable.json"


class CampaignEvent(StrEnum):
    STARTED = "campaign_started"
    RESUMED = "campaign_resumed"
    RUN_STARTING = "run_starting"
    RUN_STARTED = "run_started"
    RUN_FINISHED = "run_finished"
    STOPPED = "campaign_stopped"
    FINISHED = "campaign_finished"


@dataclass
class CampaignState:
    """What the journal says: each run's folder (relative to the campaign folder) and status."""

    started: dict = field(default_factory=dict)
    run_dirs: dict[int, str] = field(default_factory=dict)
    statuses: dict[int, str] = field(default_factory=dict)
    starting: set[int] = field(default_factory=set)
    finished: bool = False


class CampaignJournal:
    def __init__(self, folder: Path):
        self.path = Path(folder) / JOURNAL_NAME

    def _seal(self) -> None:
        """A torn last line (no newline: the crash came mid-write) kept aside, then dropped."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return
        if not data or data.endswith(b"\n"):
            return
        whole, _, torn = data.rpartition(b"\n")
        atomic_write_bytes(self.path.with_name(JOURNAL_NAME + ".torn"), torn)
        atomic_write_bytes(self.path, whole + b"\n" if whole else b"")

    def append(self, event: CampaignEvent, **fields) -> None:
        self._seal()
        line = json.dumps({"event": str(event), "utc": datetime.now(UTC).isoformat(), **fields}, sort_keys=True)
        with open_append(self.path) as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())

    def events(self) -> list[dict]:
        try:
            lines = self.path.read_bytes().split(b"\n")
        except FileNotFoundError:
            return []
        if lines and lines[-1]:
            lines = lines[:-1]  # torn: not an event
        out = []
        for n, line in enumerate(lines, 1):
            if not line:
                continue
            try:
                record = json.loads(line)
            except ValueError:
                raise DataError(f"{self.path}: line {n} is not JSON: the campaign journal is damaged") from None
            if not isinstance(record, dict) or "event" not in record:
                raise DataError(f"{self.path}: line {n} is not a campaign event")
            out.append(record)
        return out

    def state(self) -> CampaignState:
        state = CampaignState()
        for e in self.events():
            kind, index = e["event"], e.get("index", -1)
            if kind == CampaignEvent.STARTED:
                state.started = e
            elif kind == CampaignEvent.RUN_STARTING:
                state.starting.add(int(index))
            elif kind == CampaignEvent.RUN_STARTED:
                state.run_dirs[int(index)] = str(e["run_dir"])
            elif kind == CampaignEvent.RUN_FINISHED:
                state.statuses[int(index)] = str(e["status"])
            elif kind == CampaignEvent.FINISHED:
                state.finished = True
        return state
