"""A person's visits to the bench: operator steps batched without touching the physics, the
timetable with attendance hours, and a resumed run planned with the visits it started with."""

import json
import os
import signal
import time

import pandas as pd
import pytest

from conftest import popen_labflux, run_labflux
from labflux.flux_model import ContinuumFluxModel
from labflux.hal import OperatorStep
from labflux.protocol.plan import AcquireStep, make_plan
from labflux.protocol.spec import load_protocol
from labflux.protocol.visits import as_needed_and_batched, timetable
from labflux.rigspec import RigSpec, VisitsSpec

pytestmark = pytest.mark.timeout(120)


def _plan(name: str, **visits):
    return make_plan(load_protocol(name), RigSpec(visits=VisitsSpec(**visits)), ContinuumFluxModel())


@pytest.mark.parametrize("name", ["fig3_frequency_sweep", "fig4_grain_size", "quickstart"])
def test_batching_changes_no_point_no_acquisition_and_no_order(name):
    as_needed, batched = _plan(name), _plan(name, batch=True)
    assert [p.describe() for p in as_needed.points] == [p.describe() for p in batched.points]
    acquisitions = [(s.point, s.repeat) for s in as_needed.steps if isinstance(s, AcquireStep)]
    assert acquisitions == [(s.point, s.repeat) for s in batched.steps if isinstance(s, AcquireStep)]
    assert len(batched.operator_steps) <= len(as_needed.operator_steps)


@pytest.mark.parametrize("name", ["fig3_frequency_sweep", "fig4_grain_size"])
def test_batching_saves_visits_on_the_long_protocols(name):
    before, after = as_needed_and_batched(load_protocol(name), RigSpec(), ContinuumFluxModel())
    assert len(after.visits) < len(before.visits)
    # a visit is the operator steps between two acquisitions: as many as the plan has
    assert len(before.visits) == len(_plan(name).operator_steps)


def test_each_step_is_planned_at_the_lab_time_the_plan_reaches_it():
    plan = _plan("quickstart")
    assert len(plan.step_start_s) == len(plan.steps) and plan.step_start_s[0] == 0.0
    assert plan.step_start_s == sorted(plan.step_start_s) and plan.step_start_s[-1] < plan.duration_s


def test_a_visit_due_when_nobody_is_there_waits_for_the_hours():
    plan = _plan("fig3_frequency_sweep")
    spec = VisitsSpec(hours="08:00-20:00")
    table = timetable(plan, spec, start_s=8 * 3600)
    assert table.visits[0].at_s == 0.0 and table.clock(0) == "day 1 08:00"
    waited = [v for v in table.visits if v.wait_s > 0]
    assert waited, "a 16 h plan started at 08:00 needs someone after 20:00"
    first = waited[0]
    assert table.clock(first.due_s) >= "day 1 20:00" and table.clock(first.at_s) == "day 2 08:00"
    assert table.end_s == pytest.approx(plan.duration_s + table.waited_s)
    assert all(8 * 3600 <= (8 * 3600 + v.at_s) % 86400 < 20 * 3600 for v in table.visits)
    always = timetable(plan, VisitsSpec(), start_s=8 * 3600)
    assert always.waited_s == 0 and always.end_s == pytest.approx(plan.duration_s)


def test_a_long_stretch_with_nobody_there_is_named():
    plan = _plan("quickstart")  # prepared at 19:58 (10 min), the first refill due 22 min after the start
    start_s = 19 * 3600 + 58 * 60
    table = timetable(plan, VisitsSpec(hours="08:00-20:00", max_unattended_h=0.1), start_s=start_s)
    ((begin, end),) = table.long_unattended
    assert table.clock(begin) == "day 1 20:08" and end - begin > 0.1 * 3600
    assert "longer than max_unattended_h = 0.1" in table.summary()
    relaxed = timetable(plan, VisitsSpec(hours="08:00-20:00", max_unattended_h=1), start_s=start_s)
    assert relaxed.long_unattended == []


@pytest.mark.parametrize("hours", ["20:00-08:00", "8-20", "08:00-25:00"])
def test_hours_that_are_not_hours_are_one_line_and_exit_2(tmp_path, hours):
    rig = tmp_path / "rig.toml"
    rig.write_text(f'[visits]\nhours = "{hours}"\n')
    res = run_labflux("run", "quickstart", "--rig", rig, "--dry-run")
    assert res.returncode == 2 and "Traceback" not in res.stderr and "hours" in res.stderr


def test_the_dry_run_prints_the_timetable(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text('[visits]\nbatch = true\nstart = "09:00"\n')
    res = run_labflux("run", "fig3_frequency_sweep", "--rig", rig, "--dry-run")
    assert res.returncode == 0, res.stderr
    assert "day 1 09:00     10 min  before point 0 repeat 0: Fit the D = 6.4 mm hole plate" in res.stdout
    (counts,) = [line for line in res.stdout.splitlines() if line.startswith("Visits: ")]
    before, after = int(counts.split()[1]), int(counts.split(", ")[1].split()[0])
    assert after < before and "batch = true" in counts


def _summary(run_dir):
    df = pd.read_csv(run_dir / "summary.csv")
    return df.drop(columns=[c for c in df.columns if "utc" in c])


def test_a_resumed_run_plans_with_the_visits_it_started_with(tmp_path):
    """Started batched, resumed with no rig file: the same operator steps, so the same data."""
    rig = tmp_path / "rig.toml"
    rig.write_text("[visits]\nbatch = true\n")
    args = ("run", "quickstart", "--repeats", "3", "--acquisition-s", "60")
    res = run_labflux(*args, "--rig", rig, "--out", tmp_path / "whole", "--quiet")
    assert res.returncode == 0, res.stderr
    (whole,) = (tmp_path / "whole").iterdir()
    assert json.loads((whole / "manifest.json").read_text())["visits"]["batch"] is True
    child = popen_labflux(*args, "--rig", rig, "--out", tmp_path / "cut", "--quiet", "--speed", "40")
    try:
        for _ in range(3000):  # progress, not wall time: until a few repeats are journaled
            journals = list((tmp_path / "cut").glob("*/journal.jsonl"))
            if journals and journals[0].read_text().count('"step_done"') >= 4:
                break
            assert child.poll() is None
            time.sleep(0.01)
        os.kill(child.pid, signal.SIGINT)
        assert child.wait(timeout=60) == 130
    finally:
        if child.poll() is None:
            child.kill()
    (cut,) = (tmp_path / "cut").iterdir()
    res = run_labflux("run", "quickstart", "--resume", cut, "--quiet")  # no --rig: the manifest's visits
    assert res.returncode == 0, res.stderr
    pd.testing.assert_frame_equal(_summary(cut), _summary(whole))
    kinds = [json.loads(line).get("kind") for line in (cut / "journal.jsonl").read_text().splitlines()]
    assert kinds.count("refill") == sum(isinstance(s, OperatorStep) and s.kind == "refill" for s in _batched_steps())


def _batched_steps():
    protocol = load_protocol("quickstart").with_overrides(repeats=3, acquisition_s=60.0)
    return make_plan(protocol, RigSpec(visits=VisitsSpec(batch=True)), ContinuumFluxModel()).steps
