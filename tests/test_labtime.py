"""One lab time (acquiring + settling + taring + operator steps) everywhere: the planner's
estimate, the run's progress bar, ``labflux watch``, ``protocols list`` and the dry run agree,
and a finished run's lab time done is what its journal says happened."""

import io
import re
from pathlib import Path

import pytest
from rich.console import Console

from conftest import run_labflux
from labflux.protocol import labtime
from labflux.protocol.plan import make_plan
from labflux.protocol.spec import load_protocol
from labflux.rigspec import RigSpec
from labflux.running.prepare import prepare_run
from labflux.running.progress import NullProgress, RichProgress
from labflux.running.session import execute_run
from labflux.store import read_journal
from labflux.watch import read_frame
from labflux.watch.render import header_lines
from labflux.web.catalog import RunRef
from labflux.web.views import row_json


class Recording(NullProgress):
    """A progress display that keeps what the runner told it."""

    def start(self, plan, done_lab_s=0.0, **costs):
        self.total_s, self.done_s = plan.duration_s, done_lab_s

    def run_complete(self):
        self.completed = True

    def advance(self, lab_s):
        self.done_s += lab_s


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    prepared = prepare_run("quickstart", overrides={"acquisition_s": 10, "repeats": 2})
    shown = Recording()
    done = execute_run(prepared, out=out, progress=shown)
    return prepared.plan, done.run_dir, shown


def test_a_finished_runs_lab_time_done_is_what_its_journal_says_happened(finished):
    plan, run_dir, shown = finished
    events = read_journal(run_dir / "journal.jsonl")
    steps = [e for e in events if e["event"] == "step_done"]
    acquired = [e for e in steps if e["kind"] == "acquire"]
    operator = [e for e in steps if e["kind"] not in ("acquire", "skipped")]
    happened_s = sum(
        10.0 + labtime.TARE_S + e["settle_s"] if e["settle_s"] else 10.0 + labtime.TARE_S for e in acquired
    ) + sum(labtime.OPERATOR_STEP_S[e["kind"]] for e in operator)
    frame = read_frame(run_dir)
    assert frame.lab_done_s == pytest.approx(happened_s)
    assert shown.done_s == pytest.approx(happened_s)  # the progress bar counted the same
    assert frame.lab_estimate_s == shown.total_s == plan.duration_s  # and against the same estimate
    assert frame.eta_s == 0.0


def test_the_plan_counts_acquiring_settling_taring_and_operator_steps():
    plan = make_plan(load_protocol("quickstart"), RigSpec())
    proto = plan.protocol
    lab = labtime.LabTime()
    drive = None
    for step in plan.steps:
        if hasattr(step, "kind"):
            lab.add_operator_step(step.kind)
            drive = None
            continue
        p = plan.points[step.point]
        new = (p.frequency_hz, p.gamma) != drive
        if step.repeat == 0:
            settle = labtime.planned_settle_s(p.vibrated, new, proto.settle.hold_s)
            drive = (p.frequency_hz, p.gamma) if p.vibrated else None
        lab.add_repeat(proto.acquisition_s, settle)
    assert lab.acquiring_s == plan.acquisition_total_s
    assert lab.operator_s == plan.operator_total_s
    assert lab.total_s == pytest.approx(plan.duration_s)


@pytest.mark.timeout(60)
def test_protocols_list_and_the_dry_run_state_the_same_lab_time():
    plan = make_plan(load_protocol("quickstart"), RigSpec())
    shown = labtime.format_lab_time(plan.duration_s)
    listed = run_labflux("protocols", "list", timeout=60)
    dry = run_labflux("run", "quickstart", "--dry-run", timeout=60)
    assert listed.returncode == 0 and dry.returncode == 0, listed.stderr + dry.stderr
    row = next(line for line in listed.stdout.splitlines() if line.strip("│ ").startswith("quickstart"))
    assert shown in row and labtime.format_lab_time(plan.acquisition_total_s) in row
    assert re.search(rf"Estimated lab time \({re.escape(labtime.MEANING)}\): {re.escape(shown)} ", dry.stdout)


class Sampling(RichProgress):
    """The progress bar, asked at each repeat's start what is left, beside ``labflux watch``'s
    frame and the web's JSON of the run folder as it stands then, and the rig's clock then
    (the last finished step's ``rig_state``)."""

    def __init__(self):
        super().__init__(Console(file=io.StringIO(), width=120))
        self.run_dir = None
        self.samples = []

    def repeat_started(self, point, repeat):
        super().repeat_started(point, repeat)
        done = [e for e in read_journal(self.run_dir / "journal.jsonl") if e["event"] == "step_done"]
        rig_now_s = done[-1]["rig_state"]["t_s"] if done else 0.0
        frame = read_frame(self.run_dir)
        web = row_json(RunRef(self.run_dir.name, self.run_dir, self.run_dir.parent), frame)
        self.samples.append((rig_now_s, self.eta().rig_left_s, frame.rig_left_s, web["rig_left_s"]))


@pytest.mark.timeout(120)
def test_the_bar_watch_and_the_web_give_one_eta_within_10_percent_of_the_real_finish_in_rig_time(tmp_path):
    # the simulated operator acts at once: its steps' planned minutes (a third of the quick
    # start's lab time) cost no rig time, and no ETA may count them
    prepared = prepare_run("quickstart")
    assert prepared.plan.operator_total_s > 0.3 * prepared.plan.duration_s
    shown = Sampling()
    done = execute_run(prepared, out=tmp_path, progress=shown, announce=lambda d: setattr(shown, "run_dir", Path(d)))
    steps = [e for e in read_journal(done.run_dir / "journal.jsonl") if e["event"] == "step_done"]
    finish_rig_s = steps[-1]["rig_state"]["t_s"]
    assert len(shown.samples) == prepared.plan.n_acquisitions
    for rig_now_s, bar_s, watch_s, web_s in shown.samples:
        real_left_s = finish_rig_s - rig_now_s
        assert watch_s == pytest.approx(bar_s) and web_s == pytest.approx(bar_s)  # one function
        assert bar_s == pytest.approx(real_left_s, rel=0.10), (rig_now_s, bar_s, real_left_s)
    frame = read_frame(done.run_dir)
    assert frame.rig_left_s == 0.0 and frame.eta_s == 0.0  # complete


def test_an_operator_step_a_person_does_counts_in_what_is_left_a_simulated_one_does_not():
    # done: 300 s of lab time, 100 s of it an operator step; the plan counted 310 s for them
    common = dict(estimated_s=1000.0, estimated_operator_s=400.0, done=labtime.Done(300.0, 100.0, 310.0))
    person = labtime.eta(**common, operator_spends_rig_time=True, spent_rig_s=300.0, wall_s=600.0)
    sim = labtime.eta(**common, operator_spends_rig_time=False, spent_rig_s=200.0, wall_s=20.0)
    assert person.rig_left_s == 690.0 and person.wall_left_s == pytest.approx(1380.0)
    assert sim.rig_left_s == 390.0 and sim.wall_left_s == pytest.approx(39.0)
    # nothing spent yet: the rig time left is known, the wall time it takes is not
    assert labtime.eta(**common, operator_spends_rig_time=False, spent_rig_s=0.0, wall_s=5.0).wall_left_s is None


@pytest.mark.timeout(120)
def test_a_complete_run_stands_at_100_percent_on_the_bar_watch_and_the_web(tmp_path):
    buf = io.StringIO()
    shown = RichProgress(Console(file=buf, width=160, force_terminal=False))
    done = execute_run(
        prepare_run("quickstart", overrides={"acquisition_s": 10, "repeats": 2}), out=tmp_path, progress=shown
    )
    # the plan counts each settle at its estimate, which the measured settles undercut: done < estimate
    frame = read_frame(done.run_dir)
    assert frame.lab_done_s < frame.lab_estimate_s
    assert "100.0%" in buf.getvalue().splitlines()[-1]
    assert frame.progress == 1.0 and "(100 %)" in header_lines(frame)[2]
    assert row_json(RunRef(done.run_dir.name, done.run_dir, tmp_path), frame)["progress"] == 1.0


def test_a_journals_lab_time_counts_each_step_once_at_its_last_record():
    """A resumed run journals a step again: its lab time done counts the step once, as its last
    record says (the settle it measured, a repeat at rest none); an operator step at its estimate;
    a skipped repeat nothing."""
    def repeat(step, settle_s):
        return {"event": "step_done", "kind": "acquire", "step": step, "point": 0, "repeat": step - 1,
                "flux_kg_s": 5e-3, "file": f"p000_r{step - 1:02d}", "settle_s": settle_s}

    events = [
        {"event": "step_done", "kind": "prepare", "step": 0, "message": "load the grains"},
        repeat(1, 4.0),
        repeat(2, 9.0),  # the attempt that was stopped
        repeat(2, 2.5),  # journaled again by the resume: this one counts
        repeat(3, None),  # a repeat at rest: no settle
        {"event": "step_done", "kind": "skipped", "step": 4, "point": 1, "repeat": 0, "reason": "drained"},
    ]
    lab = labtime.LabTime.of_journal(events, acquisition_s=10.0)
    assert lab.acquiring_s == 30.0 and lab.settling_s == 6.5 and lab.taring_s == 3 * labtime.TARE_S
    assert lab.operator_s == labtime.OPERATOR_STEP_S["prepare"]
    assert lab.total_s == 30.0 + 6.5 + 3 * labtime.TARE_S + labtime.OPERATOR_STEP_S["prepare"]


def test_a_repeat_at_the_set_point_before_is_planned_without_the_ramp():
    assert labtime.planned_settle_s(True, True, 5.0) == labtime.SETTLE_NEW_SETPOINT_S + 5.0
    assert labtime.planned_settle_s(True, False, 5.0) == 5.0  # the same (f, Γ): only the hold
    assert labtime.planned_settle_s(False, True, 5.0) == 0.0  # at rest: no settle


def test_the_eta_after_a_moment_of_rig_time_and_with_under_a_second_left():
    done = labtime.Done(100.0, 0.0, 100.0)
    half = labtime.eta(estimated_s=200.0, estimated_operator_s=0.0, done=done, operator_spends_rig_time=True,
                       spent_rig_s=0.5, wall_s=1.0)
    assert half.rig_left_s == 100.0 and half.wall_left_s == pytest.approx(200.0)  # the pace of half a rig second
    almost = labtime.eta(estimated_s=100.5, estimated_operator_s=0.0, done=done, operator_spends_rig_time=True,
                         spent_rig_s=0.0, wall_s=0.0)
    assert almost.rig_left_s == 0.5 and almost.wall_left_s is None  # something left, at a pace not known yet


def test_progress_is_lab_time_done_over_the_estimate_and_lab_time_reads_in_hours_minutes_seconds():
    assert labtime.progress_fraction(30.0, 120.0, complete=False) == 0.25
    assert labtime.progress_fraction(130.0, 120.0, complete=False) == 1.0
    assert labtime.progress_fraction(0.0, 0.0, complete=False) == 0.0
    assert labtime.format_lab_time(3599.0) == "59 min" and labtime.format_lab_time(3600.0) == "1 h 00 min"
    assert labtime.format_lab_time(125.0, seconds=True) == "2 min 05 s"
    assert labtime.format_lab_time(4380.0) == "1 h 13 min"
