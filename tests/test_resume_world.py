"""Issue 21 §2: a hardware resume checks the world it comes back to. The instruments' identities
are in the manifest from the start and compared at the resume, the balance's reading is compared
with the journal's last, and the operator confirms the setup, told what changed; a change the
operator does not confirm stops with exit 2 naming it, nothing driven."""

import json
import types

import pytest

from labflux.backends.operators import EmulatorOperator
from labflux.cli import main
from labflux.running.world_check import collector_difference, identity_differences
from labflux.sim.emulated_rig import EmulatedRig
from labflux.store.records import RepeatRecord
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


# -- like with like (issue 30): a fresh rig's untared reading is not the journal's tared one ---------


def test_the_collector_is_compared_raw_with_raw_and_a_lost_tare_is_named():
    # the case: the journal's last repeat ended at 14.9 g on a tare of 250 g (the empty
    # collector); a fresh balance holds no tare and reads the collector's 250 g untared
    fresh = collector_difference(0.0149, 0.250, 0.600, 1e-5, last_raw_kg=0.2649, tare_kg=0.0)
    assert fresh is not None and fresh.startswith("collector: ")
    assert "250.0 g untared, less than the 264.9 g untared" in fresh and "0.0 g now, 250.0 g at the stop" in fresh
    # a journal from before the raw reading was recorded: an untared balance now is not comparable
    old = collector_difference(0.0149, 0.250, 0.600, 1e-5, last_raw_kg=None, tare_kg=0.0)
    assert old is not None and "holds no tare now" in old and "cannot be compared" in old
    # the same rig: the balance kept its tare, the collector as the run left it
    assert collector_difference(0.0149, 0.0150, 0.600, 1e-5, last_raw_kg=0.2649, tare_kg=0.250) is None
    # tared again on the same collector: the raw reading agrees, the new tare is named
    retared = collector_difference(0.0149, 0.0, 0.600, 1e-5, last_raw_kg=0.2649, tare_kg=0.2649)
    assert retared is not None and retared.startswith("balance: ") and "as the run left it" in retared
    # grains beyond what the bed held, raw with raw: another collector or vessel
    assert "collector or vessel" in collector_difference(0.0149, 0.0149 + 0.7, 0.600, 1e-5, 0.2649, 0.250)


class _Balance:
    readability_kg = 1e-5

    def __init__(self, net_kg, tare_kg):
        self.net_kg, self.tare_kg = net_kg, tare_kg

    def read(self):
        return types.SimpleNamespace(mass_kg=self.net_kg)

    def tare_weight_kg(self):
        return self.tare_kg


def _world_check(balance, last: RepeatRecord):
    """A ``WorldCheck`` over fakes: a hardware rig whose operator's answers are kept."""
    from labflux.running.bed import BedDepth
    from labflux.running.heartbeat import Heartbeat
    from labflux.running.state import RunState
    from labflux.running.world_check import WorldCheck

    prompts, journaled = [], []
    operator = types.SimpleNamespace(label="operator", waits_for_person=False,
                                     confirm=lambda message: prompts.append(message) or True)
    rig = types.SimpleNamespace(backend="hardware", description={"instruments": None}, balance=balance,
                                operator=operator)
    store = types.SimpleNamespace(run_dir="run", journal=lambda event, sync=False, **f: journaled.append((event, f)),
                                  update_manifest=lambda **changes: None)
    setup = types.SimpleNamespace(hole_diameter_m=6.4e-3, grain_diameter_m=0.91e-3)
    plan = types.SimpleNamespace(steps=[types.SimpleNamespace(point=0)], points=[types.SimpleNamespace(setup=setup)])
    state = RunState(bed=BedDepth(rig, 0.152), repeats={last.key: last}, first_new_step=0)
    progress = types.SimpleNamespace(note=lambda text: None)
    WorldCheck(plan, rig, store, state, progress, Heartbeat(), lambda status: None).check({})
    return prompts[0], dict(journaled)


def _last_repeat(raw_kg):
    return RepeatRecord(step=3, point=0, repeat=1, flux_kg_s=5e-3, collector_reading_kg=0.0149,
                        collector_raw_kg=raw_kg)


@pytest.mark.parametrize("raw_kg", [0.2649, None], ids=["raw recorded", "a journal before the raw reading"])
def test_a_fresh_rig_reading_untared_250_g_against_the_journals_tared_14_9_g_is_a_change(raw_kg):
    prompt, journaled = _world_check(_Balance(0.250, 0.0), _last_repeat(raw_kg))
    assert "Nothing changed was seen" not in prompt and "Changed since the run stopped: collector: " in prompt
    (line,) = journaled["world_checked"]["changed"]
    assert line.startswith("collector: ") and journaled["world_checked"]["balance_tare_kg"] == 0.0


def test_the_same_rig_on_its_tare_is_nothing_changed():
    prompt, journaled = _world_check(_Balance(0.0150, 0.250), _last_repeat(0.2649))
    assert "Nothing changed was seen" in prompt and journaled["world_checked"]["changed"] == []


class _BalanceSilentOnItsTare(_Balance):
    def tare_weight_kg(self):
        from labflux.drivers.errors import LinkTimeout

        raise LinkTimeout("balance: no reply within 1 s")


def test_a_balance_that_does_not_say_its_tare_at_the_resume_is_named_never_passed():
    # issue 35: beside busy processes the fresh balance's TA went unanswered, and its untared
    # 250 g was compared with the journal's tared 14.9 g: "consistent", the emptied collector not named
    prompt, journaled = _world_check(_BalanceSilentOnItsTare(0.250, 0.0), _last_repeat(0.2649))
    assert "Nothing changed was seen" not in prompt
    (line,) = journaled["world_checked"]["changed"]
    assert line.startswith("collector: the balance did not say its tare (balance: no reply within 1 s)")
    assert "250.0 g" in line and "cannot be compared" in line
    assert journaled["world_checked"]["balance_tare_kg"] is None  # not said: not recorded as 0


def test_the_raw_reading_is_journaled_with_each_repeat_over_an_mt_sics_balance():
    from labflux.drivers.emulators.base import TcpServer
    from labflux.drivers.emulators.mtsics import MtSicsEmulator
    from labflux.drivers.mtsics import MtSicsBalance
    from labflux.drivers.transport import Transport

    emu = MtSicsEmulator(mass_source=lambda: 0.2649, container_kg=0.0)
    with TcpServer(emu).start() as server, Transport(server.url, timeout_s=1.0) as link:
        balance = MtSicsBalance(link)
        assert balance.tare_weight_kg() == 0.0
        balance.tare()
        assert balance.tare_weight_kg() == pytest.approx(0.2649, abs=1e-5)


# -- WorldCheck.check in process, over fakes of the rig, the store and the run's state ---------


class _FakeBed:
    vessel_kg = 1.0
    collector_kg = 0.150

    def layer_kg(self, setup):
        return 0.025


class _AnsweringBalance:
    readability_kg = 1e-5

    def __init__(self, reading_kg):
        self.reading_kg = reading_kg

    def read(self):
        from labflux.errors import LinkLost

        if self.reading_kg is None:
            raise LinkLost("no answer")
        return types.SimpleNamespace(mass_kg=self.reading_kg)


def _world(reading_kg=0.150, serial="B1", answer=True, waits_for_person=True, confirm=True, repeats=None,
           tare_kg=None, vessel_kg=1.0, first_new_step=0):
    from labflux.running.world_check import WorldCheck

    told, journaled, manifests, notified, performed, paused = [], [], [], [], [], []
    setup = types.SimpleNamespace(hole_diameter_m=6.4e-3, grain_diameter_m=0.91e-3)
    other = types.SimpleNamespace(hole_diameter_m=9.6e-3, grain_diameter_m=2e-3)
    plan = types.SimpleNamespace(steps=[types.SimpleNamespace(kind="prepare"), types.SimpleNamespace(point=0)],
                                 points=[types.SimpleNamespace(setup=setup), types.SimpleNamespace(setup=other)])
    operator = types.SimpleNamespace(label="Operator", waits_for_person=waits_for_person,
                                     perform=lambda step: performed.append(step))
    if confirm:
        operator.confirm = lambda message: (told.append(message), answer)[1]
    balance = _AnsweringBalance(reading_kg)
    if tare_kg is not None:
        balance.tare_weight_kg = lambda: tare_kg
    elif reading_kg is None:  # a balance that does not answer: its tare neither
        balance.tare_weight_kg = balance.read
    rig = types.SimpleNamespace(backend="hardware", balance=balance, operator=operator,
                                description={"instruments": {"balance": {"serial_number": serial}}})
    store = types.SimpleNamespace(run_dir="runs/r1",
                                  journal=lambda event, sync=False, **fields: journaled.append((str(event), fields)),
                                  update_manifest=lambda **fields: manifests.append(fields))
    if repeats is None:
        repeats = [RepeatRecord(step=3, point=0, repeat=1, flux_kg_s=5e-3, collector_reading_kg=0.150)]
    bed = _FakeBed()
    bed.vessel_kg = vessel_kg
    state = types.SimpleNamespace(bed=bed, repeats={(r.point, r.repeat): r for r in repeats},
                                  first_new_step=first_new_step)
    beats = types.SimpleNamespace(pause=paused.append, beat=lambda why: None)
    progress = types.SimpleNamespace(note=lambda text: None)
    check = WorldCheck(plan, rig, store, state, progress, beats, notified.append)
    manifest = {"rig": {"instruments": {"balance": {"serial_number": "B1"}}}}
    return check, manifest, types.SimpleNamespace(told=told, journaled=journaled, manifests=manifests,
                                                  notified=notified, performed=performed, paused=paused, setup=setup)


def test_the_world_check_asks_the_operator_with_the_setup_and_journals_what_it_saw():
    check, manifest, seen = _world()
    check.check(manifest)
    assert seen.told == [
        "Resuming: confirm the rig is as the run left it: hole plate D = 6.4 mm, grains d = 0.91 mm, the bed about "
        "40 layers (1000 g), the collector on the balance, 150 g collected since the collector was last emptied "
        "(the balance reads 150.0 g). Nothing changed was seen. "
    ]
    assert [e for e, _ in seen.journaled] == ["world_checked", "world_confirmed"]
    checked = seen.journaled[0][1]
    assert checked["changed"] == [] and checked["balance_reading_kg"] == 0.150
    assert seen.manifests == [{"rig": {"instruments": {"balance": {"serial_number": "B1"}},
                                       "instruments_at_resume": {"balance": {"serial_number": "B1"}}}}]
    assert seen.notified == ["waiting-for-operator"]


def test_a_world_check_not_confirmed_stops_naming_each_change():
    from labflux.running.world_check import SetupNotConfirmed

    check, manifest, seen = _world(reading_kg=0.020, serial="B999", answer=False, waits_for_person=False)
    with pytest.raises(SetupNotConfirmed) as got:
        check.check(manifest)
    message = str(got.value)
    assert message.startswith("--resume runs/r1: the rig is not as the run left it, and this was not confirmed: ")
    assert "balance serial_number: 'B1' at the start, 'B999' now" in message and "less than the 150.0 g" in message
    assert "Changed since the run stopped: balance serial_number" in seen.told[0]
    assert [e for e, _ in seen.journaled] == ["world_checked", "world_refused"]
    assert seen.notified == []  # the operator acts at once: nobody is called


def test_a_world_check_with_a_balance_that_does_not_answer_says_so_and_an_operator_without_confirm_inspects(caplog):
    check, manifest, seen = _world(reading_kg=None, confirm=False)
    with caplog.at_level("DEBUG", logger="labflux.resume"):
        check.check(manifest)
    assert "resume: the balance could not be read (no answer)" in caplog.messages
    assert "the balance's tare weight could not be read (no answer)" in caplog.messages
    assert seen.journaled[0][1]["changed"] == [
        "the balance could not be read to compare the collector with the journal's last reading"
    ]
    assert seen.journaled[0][1]["balance_reading_kg"] is None
    assert [s.kind for s in seen.performed] == ["inspect"] and "(the balance reads" not in seen.performed[0].message
    assert seen.performed[0].setup is seen.setup
    assert seen.paused == ["waiting for the operator to confirm the setup"]
    assert seen.journaled[-1][0] == "world_confirmed"


def test_the_simulated_rig_is_not_checked():
    check, manifest, seen = _world()
    check.rig.backend = "sim"
    check.check(manifest)
    assert seen.journaled == [] and seen.told == []


def _changed(**world):
    check, manifest, seen = _world(**world)
    check.check(manifest)
    return seen.journaled[0][1]["changed"]


def test_the_world_check_compares_with_the_last_repeat_raw_with_raw_and_against_the_whole_bed():
    earlier = RepeatRecord(step=1, point=0, repeat=0, flux_kg_s=5e-3, collector_reading_kg=0.100)
    last = RepeatRecord(step=3, point=0, repeat=1, flux_kg_s=5e-3, collector_reading_kg=0.150, collector_raw_kg=0.400)
    (less,) = _changed(reading_kg=0.120, repeats=[last, earlier])  # the last repeat's 150 g, not the earlier 100 g
    assert "less than the 150.0 g tared of the last repeat's end" in less
    (more,) = _changed(reading_kg=1.3, repeats=[earlier])
    assert more.startswith("collector or vessel: the balance reads 1300.0 g tared, more than the last repeat's "
                           "100.0 g and the whole bed's 1000 g together")
    (retared,) = _changed(reading_kg=0.150, repeats=[last], tare_kg=0.300)
    assert retared.startswith("balance: the balance's tare is 300.0 g now, 250.0 g at the stop")


def test_the_setup_prompt_names_the_point_to_come_and_leaves_out_an_unknown_bed():
    check, manifest, seen = _world(vessel_kg=float("nan"))
    check.check(manifest)
    assert "hole plate D = 6.4 mm, grains d = 0.91 mm, the collector" in seen.told[0]
    check, manifest, seen = _world(first_new_step=2)  # every step done: the last point's setup
    check.check(manifest)
    assert "hole plate D = 9.6 mm, grains d = 2 mm, the bed about 40 layers" in seen.told[0]


def test_a_setup_not_confirmed_with_nothing_changed_says_the_operator_did_not_confirm(caplog):
    from labflux.running.world_check import SetupNotConfirmed

    check, manifest, _ = _world(answer=False)
    with pytest.raises(SetupNotConfirmed, match="this was not confirmed: the operator did not confirm the setup$"):
        check.check(manifest)
    check, manifest, _ = _world(serial="B999")
    with caplog.at_level("WARNING", logger="labflux.resume"):
        check.check(manifest)
    assert "resume: balance serial_number: 'B1' at the start, 'B999' now" in caplog.messages


def test_an_instrument_field_gone_or_added_is_a_difference():
    recorded = {"balance": {"serial_number": "B1", "firmware": "2.1"}, "generator": {"model": "33522B"}}
    found = {"balance": {"serial_number": "B1", "model": "XPE"}}
    assert identity_differences(recorded, found) == [
        "balance firmware: '2.1' at the start, None now",
        "balance model: None at the start, 'XPE' now",
        "generator model: '33522B' at the start, None now",
    ]


def test_the_collectors_messages_give_their_grams():
    lost = collector_difference(0.0149, 0.250, 1.0, 1e-5, tare_kg=0.0)
    assert lost.startswith("collector: the balance holds no tare now and reads 250.0 g untared; the journal's last "
                           "reading, 14.9 g, was tared and its tare not recorded: they cannot be compared "
                           "(the balance was zeroed, power-cycled or replaced)")
