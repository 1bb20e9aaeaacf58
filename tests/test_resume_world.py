"""Issue 21 §2: a hardware resume checks the world it comes back to. The instruments' identities
are in the manifest from the start and compared at the resume, the balance's reading is compared
with the journal's last, and the operator confirms the setup, told what changed; a change the
operator does not confirm stops with exit 2 naming it, nothing driven."""

import json

import pytest

from labflux.backends.operators import EmulatorOperator
from labflux.cli import main
from labflux.running.world_check import collector_difference, identity_differences
from labflux.sim.emulated_rig import EmulatedRig
from resume_helpers import QUICKSTART, TIME_SCALE, events_of, interrupted_run


def test_identity_differences_name_the_instrument_and_the_field():
    was = {"balance": {"model": "MS6002S", "serial_number": "B1"}, "generator": {"model": "33522B"}}
    now = {"balance": {"model": "MS6002S", "serial_number": "B2"}, "generator": {"model": "33522B"}}
    assert identity_differences(was, now) == ["balance serial_number: 'B1' at the start, 'B2' now"]
    assert identity_differences(was, was) == []


def test_the_collector_may_only_have_gained_what_the_bed_could_give():
    assert collector_difference(0.050, 0.060, 1.0, 1e-5) is None
    assert "less than" in collector_difference(0.050, 0.0, 1.0, 1e-5)
    assert "whole bed" in collector_difference(0.050, 2.0, 1.0, 1e-5)
    assert "could not be read" in collector_difference(0.050, None, 1.0, 1e-5)
    assert collector_difference(None, 0.0, 1.0, 1e-5) is None  # nothing acquired yet: nothing to compare


@pytest.mark.timeout(180)
def test_a_resume_against_a_changed_rig_names_the_changes_and_stops_unless_confirmed(tmp_path, monkeypatch, capsys):
    emu = EmulatedRig(time_scale=TIME_SCALE, seed=4)
    try:
        rig_file, run_dir = interrupted_run(tmp_path, emu, monkeypatch)
        manifest = json.loads((run_dir / "manifest.json").read_text())
        assert manifest["rig"]["instruments"]["balance"]["serial_number"]  # recorded at the start
    finally:
        emu.close()
    capsys.readouterr()
    # the instruments came back as fresh emulators: another balance, an empty collector
    fresh = EmulatedRig(time_scale=TIME_SCALE, seed=4)
    try:
        fresh.balance.serial_number = "B999999999"
        fresh.write_rig(rig_file)
        prompts = []
        monkeypatch.setattr(EmulatorOperator, "confirm", lambda self, message: prompts.append(message) or False,
                            raising=False)
        rc = main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--resume", str(run_dir),
                   "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2
        assert "balance serial_number" in err and "B999999999" in err and "not confirmed" in err
        assert "less than the" in err  # the fresh collector reads less than the journal's last
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert "Changed since the run stopped" in prompts[0] and "B999999999" in prompts[0]
        assert not fresh.generator.state.output  # nothing was driven
        events = [e for e in events_of(run_dir) if e["event"] != "file"]  # not the checksums' records
        assert events[-3]["event"] == "world_checked" and events[-2]["event"] == "world_refused"
        # confirmed (wrongly: nobody fitted a plate or poured grains into the fresh emulators'
        # vessel), the run goes on, and the quality gates stop it: no flow, redone once, stopped
        monkeypatch.setattr(EmulatorOperator, "confirm", lambda self, message: True, raising=False)
        rc = main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--resume", str(run_dir),
                   "--quiet"])
        assert rc == 3 and "no flow" in capsys.readouterr().err
        events = events_of(run_dir)
        assert "world_confirmed" in [e["event"] for e in events]
        assert json.loads((run_dir / "manifest.json").read_text())["status"] == "failed"
        assert [e["recovery"] for e in events if e["event"] == "repeat_abandoned"] == ["inspect_redo", "stop"]
    finally:
        fresh.close()


@pytest.mark.timeout(180)
def test_a_resume_against_the_same_rig_asks_the_emulated_operator_and_goes_on(tmp_path, monkeypatch):
    emu = EmulatedRig(time_scale=TIME_SCALE, seed=4)
    try:
        rig_file, run_dir = interrupted_run(tmp_path, emu, monkeypatch)
        steps = []
        perform = emu.operator.perform
        emu.operator.perform = lambda step: (steps.append(step), perform(step))[1]
        assert main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--resume", str(run_dir),
                     "--quiet"]) == 0
        assert steps[0]["kind"] == "inspect" and "Resuming: confirm" in steps[0]["message"]
        assert "D = 6.4 mm" in steps[0]["message"] and "Nothing changed was seen" in steps[0]["message"]
        checked = next(e for e in events_of(run_dir) if e["event"] == "world_checked")
        assert checked["changed"] == []
    finally:
        emu.close()


def test_the_console_operator_confirms_only_with_yes():
    import io

    from labflux.backends.operators import ConsoleOperator

    out = io.StringIO()
    assert ConsoleOperator(io.StringIO("yes\n"), out).confirm("Resuming: confirm") is True
    assert "Resuming: confirm" in out.getvalue() and "Type yes" in out.getvalue()
    assert ConsoleOperator(io.StringIO("\n"), io.StringIO()).confirm("x") is False
    assert ConsoleOperator(io.StringIO(""), io.StringIO()).confirm("x") is False  # input closed: not confirmed
