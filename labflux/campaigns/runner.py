"""A campaign run: each protocol in its order, in one folder, resumable from its journal.

The campaign folder (``<out>/<name>-<UTC time>/``) holds ``campaign.toml`` (the file as it was
run), ``campaign.jsonl`` (``labflux.campaigns.journal``) and ``runs/``, each protocol's run folder.
A run is an ordinary labflux run (``labflux.running``): it keeps its own journal and resumes
from it. Resuming the campaign skips the runs that completed, resumes the one that stopped
(whatever stopped it: Ctrl-C, a fault, kill -9) and starts the rest. A run that stops stops the
campaign, with the rig left as the run left it, and the command that resumes the campaign said.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from labflux.campaigns.journal import RUNS_FOLDER, TIMETABLE_NAME, CampaignEvent, CampaignJournal
from labflux.campaigns.spec import CampaignSpec, digest, load_campaign, resolve
from labflux.errors import UserError
from labflux.protocol import visits as visits_of
from labflux.protocol.labtime import format_lab_time
from labflux.protocol.spec import load_protocol
from labflux.rigspec import VisitsSpec
from labflux.running.prepare import PreparedRun, prepare_run
from labflux.safefile import atomic_write_bytes
from labflux.store.reader import read_manifest

COPY_NAME = "campaign.toml"


@dataclass
class CampaignEntry:
    index: int
    protocol: str  #: a shipped name, or an absolute path
    overrides: dict
    note: str | None


@dataclass
class Campaign:
    """A campaign file, checked and resolved (its protocols and rig as runs take them)."""

    spec: CampaignSpec
    source: Path
    data: bytes
    rig: str | None
    entries: list[CampaignEntry]

    @classmethod
    def load(cls, path: str | Path) -> Campaign:
        path = Path(path)
        spec, data = load_campaign(path)
        base = path.resolve().parent
        rig = str((base / spec.rig).resolve()) if spec.rig else None
        entries = [CampaignEntry(i, resolve(r.protocol, base), r.overrides, r.note) for i, r in enumerate(spec.runs)]
        return cls(spec, path, data, rig, entries)

    def prepare(self, entry: CampaignEntry, resume: Path | None = None) -> PreparedRun:
        return prepare_run(
            entry.protocol,
            backend=self.spec.backend,
            rig=self.rig,
            resume=resume,
            overrides=entry.overrides,
            note=entry.note if resume is None else None,
            visits=self.spec.visits,
        )


@dataclass
class CampaignResult:
    path: Path
    run_dirs: list[Path] = field(default_factory=list)
    status: str = "complete"


#: The version of ``TIMETABLE_NAME``'s shape.
TIMETABLE_SCHEMA = 1


@dataclass
class CampaignTimetable:
    """What the dry run says of a campaign: a line a run, the campaign's line, its timetable of
    visits (a line a visit) and the timetable's summary."""

    run_lines: list[str]
    campaign_line: str
    visit_lines: list[str]
    visits_summary: str | None

    def lines(self) -> list[str]:
        out = [*self.run_lines, self.campaign_line]
        if self.visit_lines:
            out += ["Timetable of visits:", *("  " + line for line in self.visit_lines)]
        if self.visits_summary:
            out.append(self.visits_summary)
        return out

    def to_json(self) -> dict:
        return {
            "schema": TIMETABLE_SCHEMA,
            "runs": self.run_lines,
            "campaign": self.campaign_line,
            "visits": self.visit_lines,
            "summary": self.visits_summary,
        }


def campaign_timetable(campaign: Campaign) -> CampaignTimetable:
    """Each run's points, lab time and visits, then the campaign's timetable of visits, back to
    back (the second run starting when the first ends); nothing is driven or written."""
    offset_s, total_before, total_after, all_visits = 0.0, 0, 0, []
    start = None
    run_lines: list[str] = []
    for entry in campaign.entries:
        prepared = campaign.prepare(entry)
        plan = prepared.plan
        rig = plan.rig
        assert rig is not None
        if start is None:
            start = visits_of.start_clock_s(rig.visits)
        if plan.adaptive:
            run_lines.append(
                f"{entry.index}. {plan.protocol.name}: adaptive, up to its budget; its visits follow its choices"
            )
            continue
        before, after = visits_of.as_needed_and_batched(
            plan.protocol, rig, prepared.backend.planning_flux_model(), plan=plan
        )
        chosen = after if rig.visits.batch else before
        timed = visits_of.timetable(plan, rig.visits, start + offset_s)
        all_visits += [(offset_s, v) for v in timed.visits]
        run_lines.append(
            f"{entry.index}. {plan.protocol.name}: {len(plan.points)} points, {plan.n_acquisitions} acquisitions, "
            f"lab time {format_lab_time(plan.duration_s)}; visits {len(before.visits)} as needed, "
            f"{len(after.visits)} batched ({len(chosen.visits)} planned)"
        )
        total_before += len(before.visits)
        total_after += len(after.visits)
        offset_s += timed.end_s
    campaign_line = (
        f"Campaign {campaign.spec.name}: {len(campaign.entries)} runs, {format_lab_time(offset_s)} from start to end; "
        f"visits {total_before} with each step when it is needed, {total_after} batched"
    )
    visit_lines: list[str] = []
    summary = None
    if all_visits:
        shifted = [replace(v, due_s=v.due_s + dt, at_s=v.at_s + dt) for dt, v in all_visits]
        spec = campaign.spec.visits or VisitsSpec()
        whole = visits_of.Timetable(shifted, start or 0.0, offset_s, offset_s, spec)
        visit_lines, summary = list(whole.lines()), whole.summary()
    return CampaignTimetable(run_lines, campaign_line, visit_lines, summary)


def dry_run(path: str | Path, say: Callable[[str], None]) -> None:
    """The campaign's ``campaign_timetable``, said line by line; nothing is driven or written."""
    for line in campaign_timetable(Campaign.load(path)).lines():
        say(line)
    say("Dry run: nothing was driven and no files were written.")


def _write_timetable(campaign: Campaign, folder: Path) -> None:
    """The timetable of visits as the campaign starts, for the web page (which does not plan)."""
    table = campaign_timetable(campaign)
    data = json.dumps(table.to_json(), indent=1) + "\n"
    atomic_write_bytes(folder / TIMETABLE_NAME, data.encode("utf-8"))


def _new_folder(out: Path, name: str) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    for n in range(100):
        folder = out / (f"{name}-{stamp}" + (f"-{n}" if n else ""))
        try:
            folder.mkdir()
            return folder
        except FileExistsError:
            continue
    raise UserError(f"{out}: cannot make a new campaign folder for {name}")


def resume_command(campaign: Campaign, folder: Path) -> str:
    return f"labflux campaign run {campaign.source} --resume {folder}"


def _orphan(folder: Path, claimed: set[str], protocol_name: str) -> Path | None:
    """A run folder made before its ``run_started`` was journaled (a campaign killed between)."""
    runs = folder / RUNS_FOLDER
    for candidate in sorted(runs.iterdir()) if runs.is_dir() else []:
        rel = str(candidate.relative_to(folder))
        if rel in claimed or not candidate.is_dir():
            continue
        try:
            manifest = read_manifest(candidate)
        except UserError:
            continue
        if (manifest.get("protocol") or {}).get("name") == protocol_name:
            return candidate
    return None


def run_campaign(
    path: str | Path,
    *,
    out: str | Path = "campaigns",
    resume: str | Path | None = None,
    execute: Callable[..., Any],
    say: Callable[[str], None] = lambda line: None,
) -> CampaignResult:
    """Run (or resume) a campaign to its end. ``execute(prepared, out=DIR, announce=FN)`` runs
    one prepared run (``labflux.running.session.execute_run`` with the caller's display);
    ``say`` gets the campaign's own lines. Whatever stops a run is raised on, after the
    campaign's journal says so."""
    campaign = Campaign.load(path)
    if resume is None:
        folder = _new_folder(Path(out), campaign.spec.name)
        atomic_write_bytes(folder / COPY_NAME, campaign.data)
        _write_timetable(campaign, folder)
        journal = CampaignJournal(folder)
        journal.append(
            CampaignEvent.STARTED,
            name=campaign.spec.name,
            sha256=digest(campaign.data),
            source=str(campaign.source),
            runs=[e.protocol for e in campaign.entries],
            pid=os.getpid(),
        )
    else:
        folder = Path(resume)
        journal = CampaignJournal(folder)
        started = journal.state().started
        if not started:
            raise UserError(f"--resume {folder}: not a campaign folder (no {journal.path.name} with its start)")
        if started.get("sha256") != digest(campaign.data):
            raise UserError(f"--resume {folder}: {path} is not the campaign file this campaign started with")
        if journal.state().finished:
            raise UserError(f"--resume {folder}: this campaign is already complete")
        journal.append(CampaignEvent.RESUMED, pid=os.getpid())
    say(f"Campaign folder: {folder}")
    result = CampaignResult(folder)
    rig_spec = None  #: the rig as this attempt's last run opened it (its [notify] tells the end)
    for entry in campaign.entries:
        state = journal.state()
        rel = state.run_dirs.get(entry.index)
        run_dir = folder / rel if rel else None
        if run_dir is None and entry.index in state.starting:
            name = load_protocol(entry.protocol).name
            run_dir = _orphan(folder, set(state.run_dirs.values()), name)
            if run_dir is not None:
                journal.append(CampaignEvent.RUN_STARTED, index=entry.index, run_dir=str(run_dir.relative_to(folder)))
        if state.statuses.get(entry.index) == "complete" or (
            run_dir is not None and read_manifest(run_dir).get("status") == "complete"
        ):
            if state.statuses.get(entry.index) != "complete":
                journal.append(CampaignEvent.RUN_FINISHED, index=entry.index, status="complete")
            assert run_dir is not None
            result.run_dirs.append(run_dir)
            say(f"{entry.index}. complete already: {run_dir}")
            continue
        prepared = campaign.prepare(entry, resume=run_dir)
        rig_spec = prepared.backend.spec
        say(f"{entry.index}. {prepared.protocol.name}" + (f" (resumed: {run_dir})" if run_dir else ""))
        if run_dir is None:
            journal.append(CampaignEvent.RUN_STARTING, index=entry.index, protocol=entry.protocol)

        def announce(new_dir: Path, index: int = entry.index, known: Path | None = run_dir) -> None:
            if known is None:
                journal.append(CampaignEvent.RUN_STARTED, index=index, run_dir=str(Path(new_dir).relative_to(folder)))

        try:
            done = execute(prepared, out=folder / RUNS_FOLDER, announce=announce)
        except BaseException as exc:
            why = "interrupted" if isinstance(exc, KeyboardInterrupt) else f"{type(exc).__name__}: {exc}"
            journal.append(CampaignEvent.STOPPED, index=entry.index, why=why[:500])
            say(
                f"Campaign stopped at run {entry.index}. Resume the campaign with:\n  {resume_command(campaign, folder)}"
            )
            result.status = "stopped"
            raise
        finished_dir = Path(done.run_dir)
        journal.append(CampaignEvent.RUN_FINISHED, index=entry.index, status="complete")
        result.run_dirs.append(finished_dir)
    journal.append(CampaignEvent.FINISHED, runs=[str(p.relative_to(folder)) for p in result.run_dirs])
    say(f"Campaign complete: {len(result.run_dirs)} runs in {folder}")
    _tell_the_end(campaign, folder, len(result.run_dirs), rig_spec)
    return result


def _tell_the_end(campaign: Campaign, folder: Path, n_runs: int, rig_spec=None) -> None:
    """The campaign's end, to the rig file's [notify] channels (the runs told their own);
    ``rig_spec``: the rig as the last run of this attempt opened it (None: every run had completed
    before, so the rig file is opened here)."""
    from labflux.running.notify import Notifications  # apprise: only when a campaign has ended

    if rig_spec is None and campaign.entries:
        rig_spec = campaign.prepare(campaign.entries[-1]).backend.spec
    if rig_spec is None or not rig_spec.notify.urls:
        return
    notifications = Notifications(None, rig_spec.notify)
    notifications.tell(f"campaign {campaign.spec.name} complete", f"{n_runs} runs in {folder}")
    notifications.close()
