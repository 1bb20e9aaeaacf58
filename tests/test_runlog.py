"""run.log in the run folder (UTC and rig-clock times, --log-level), warnings in the journal as
records, and --notify telling a command when a run ends or waits for the operator."""

from __future__ import annotations

import io
import json
import re
import sys

import pytest

from conftest import SMALL_PROTOCOL, ConsoleAtTheSimulatedRig, run_labflux


def _only_run(out):
    (run,) = out.iterdir()
    return run


@pytest.mark.timeout(120)
def test_run_log_has_each_step_with_utc_and_rig_times(tmp_path, write_protocol):
    proto = write_protocol(SMALL_PROTOCOL)
    assert run_labflux("run", proto, "--out", tmp_path / "runs", "--quiet").returncode == 0
    lines = (_only_run(tmp_path / "runs") / "run.log").read_text().splitlines()
    stamp = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}\+00:00  rig +\d+\.\d\d s  INFO ")
    assert lines and all(stamp.match(line) for line in lines), lines[:3]
    text = "\n".join(lines)
    assert "started small on the sim backend" in text and "operator step 0 (prepare)" in text
    assert len(re.findall(r"point \d repeat \d: Γ settled at 4 in", text)) == 6  # 2 drives × 3 repeats
    assert len(re.findall(r"point \d repeat \d: Φ = ", text)) == 9 and text.endswith("complete: 3 points, summary written")
    rig_times = [float(re.search(r"rig +(\d+\.\d\d) s", line).group(1)) for line in lines]
    assert rig_times == sorted(rig_times) and rig_times[-1] > 9 * 20  # the virtual clock, not the wall's


@pytest.mark.timeout(120)
def test_warnings_go_to_the_log_and_the_journal_and_the_level_filters(tmp_path, write_protocol):
    proto = write_protocol(SMALL_PROTOCOL)
    rig = tmp_path / "mismatch.toml"
    rig.write_text("[sim_shaker]\nsensor_mismatch_fraction = 0.07\n")  # past the 5 % warning, under the 10 % abort
    res = run_labflux("run", proto, "--rig", rig, "--out", tmp_path / "runs", "--quiet", "--repeats", "1",
                      "--log-level", "warning")
    assert res.returncode == 0, res.stderr
    run = _only_run(tmp_path / "runs")
    log_lines = (run / "run.log").read_text().splitlines()
    assert log_lines and all(" WARNING labflux.control: sensors disagree" in line for line in log_lines)
    records = [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()]
    logged = [r for r in records if r["event"] == "log"]
    assert len(logged) == len(log_lines) and logged[0]["level"] == "warning"
    assert logged[0]["logger"] == "labflux.control" and "sensors disagree" in logged[0]["message"]


NOTIFY_SCRIPT = """import sys
with open(sys.argv[1], "a") as fh:
    fh.write(" ".join(sys.argv[2:]) + "\\n")
sys.exit(int(sys.argv[3] == "complete" and "FAIL" in sys.argv[1]))
"""


@pytest.mark.timeout(120)
def test_notify_is_told_how_the_run_ended_and_a_failing_command_changes_nothing(tmp_path, write_protocol):
    proto = write_protocol(SMALL_PROTOCOL)
    script = tmp_path / "notify.py"
    script.write_text(NOTIFY_SCRIPT)
    told = tmp_path / "told.txt"
    res = run_labflux("run", proto, "--out", tmp_path / "runs", "--quiet", "--repeats", "1",
                      "--notify", f"{sys.executable} {script} {told}")
    assert res.returncode == 0, res.stderr
    run = _only_run(tmp_path / "runs")
    assert told.read_text().splitlines() == [f"{run} complete"]
    failing = tmp_path / "FAIL.txt"  # the script exits 1 for this file
    res = run_labflux("run", proto, "--out", tmp_path / "runs2", "--quiet", "--repeats", "1",
                      "--notify", f"{sys.executable} {script} {failing}")
    assert res.returncode == 0, res.stderr  # the run's outcome is its own
    log_text = (_only_run(tmp_path / "runs2") / "run.log").read_text()
    assert "--notify" in log_text and "exit status 1" in log_text


def test_a_console_operator_step_tells_notify_it_is_waiting(tmp_path):
    import tomllib

    from labflux.backends.operators import ConsoleOperator
    from labflux.protocol.plan import make_plan
    from labflux.protocol.spec import ProtocolSpec
    from labflux.running.manifest import new_manifest
    from labflux.running.runner import Runner
    from labflux.sim.rig import build_sim_rig
    from labflux.store import RunStore

    protocol = ProtocolSpec.model_validate(tomllib.loads(SMALL_PROTOCOL)).with_overrides(repeats=1, acquisition_s=10)
    rig = build_sim_rig()
    person = io.StringIO("\n" * 10)  # Enter, for every prompt
    console = ConsoleOperator(stream_in=person, stream_out=io.StringIO())
    rig.operator = ConsoleAtTheSimulatedRig(console, rig.state)  # the person also does what the step says
    plan = make_plan(protocol, rig.state.config)
    store = RunStore.create(tmp_path, protocol.name, new_manifest(plan, "small", "x", rig, "continuum"))
    told = []
    Runner(plan, rig, store, notify=told.append).run()
    assert told == ["waiting-for-operator"] * len(plan.operator_steps) and told
