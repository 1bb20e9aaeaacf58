"""One lab time (acquiring + settling + taring + operator steps) everywhere: the planner's
estimate, the run's progress bar, ``labflux watch``, ``protocols list`` and the dry run agree,
and a finished run's lab time done is what its journal says happened."""

import re

import pytest

from conftest import run_labflux
from labflux.protocol import labtime
from labflux.protocol.plan import make_plan
from labflux.protocol.spec import load_protocol
from labflux.rigspec import RigSpec
from labflux.running.prepare import prepare_run
from labflux.running.progress import NullProgress
from labflux.running.session import execute_run
from labflux.store import read_journal
from labflux.watch import read_frame


class Recording(NullProgress):
    """A progress display that keeps what the runner told it."""

    def start(self, plan, done_lab_s=0.0):
        self.total_s, self.done_s = plan.duration_s, done_lab_s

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
    happened_s = (sum(10.0 + labtime.TARE_S + e["settle_s"] if e["settle_s"] else 10.0 + labtime.TARE_S
                      for e in acquired)
                  + sum(labtime.OPERATOR_STEP_S[e["kind"]] for e in operator))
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
