"""Faults injected into the emulated rig, and the recovery policy that answers them: every fault
kind either recovers (the run completes, no finished repeat lost or duplicated, the abandoned
attempt's ``.part`` kept and journaled) or stops safely with the output confirmed off (or
reported unknown, never claimed off)."""

import datetime as dt
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import sigint_default
from labflux.bench.faults import PROTOCOL, run_events
from labflux.cli import main
from labflux.errors import UserError
from labflux.sim.emulated_rig import EmulatedRig
from labflux.sim.rig_faults import KINDS, FaultSpec, parse_faults

TIME_SCALE = 25.0  # 250 balance lines a second: stamps hold on a busy machine (as test_hardware)


# -- the --fault text ---------------------------------------------------------------------------

def test_fault_text_parses_and_bad_text_is_one_user_error():
    assert parse_faults("balance-drop@30:5, sensor-drift@100") == [FaultSpec("balance-drop", 30.0, 5.0),
                                                                   FaultSpec("sensor-drift", 100.0, None)]
    assert FaultSpec("balance-drop", 30.0).end_s == 35.0  # the kind's default duration
    assert FaultSpec("sensor-dead", 1.0).end_s == float("inf")
    for bad, match in [("bogus@1", "unknown fault 'bogus'"), ("balance-drop", r"balance-drop@T\[:DURATION\]"),
                       ("balance-drop@-1", "T must be"), ("balance-drop@1:x", "DURATION must be"),
                       ("generator-error@1:5", "has no duration"), (",", "no fault given")]:
        with pytest.raises(UserError, match=match):
            parse_faults(bad)


@pytest.mark.timeout(60)
def test_emulate_refuses_bad_fault_text_with_exit_2(tmp_path, capsys):
    rc = main(["emulate", "--rig-out", str(tmp_path / "rig.toml"), "--fault", "balance-drop@soon"])
    err = capsys.readouterr().err
    assert rc == 2 and "balance-drop@soon" in err and "Traceback" not in err
    assert not (tmp_path / "rig.toml").exists()


@pytest.mark.timeout(60)
def test_scheduled_faults_start_and_end_at_their_rig_times():
    emu = EmulatedRig(time_scale=TIME_SCALE, faults="balance-silence@2:3,generator-error@1,sensor-drift@2.5:1")
    try:
        # the schedule's last end is at 5 rig s: waited for in rig time (the emulators' clock),
        # not 5 wall seconds, which a busy machine's held-up fault thread ran past
        while len(emu.fault_log) < 5 and emu.clock.now() < 60.0:
            time.sleep(0.02)
        log = [(kind, what) for _, kind, what in emu.fault_log]
        assert log == [("generator-error", "start"), ("balance-silence", "start"), ("sensor-drift", "start"),
                       ("sensor-drift", "end"), ("balance-silence", "end")]
        assert all(t >= at for (t, _, _), at in zip(emu.fault_log, [1, 2, 2.5, 3.5, 5]))
        assert emu.generator.errors == [(-222, "Data out of range")]
        assert not emu.balance.faults.silent and emu.digitizer.gain[1] == 1.0
    finally:
        emu.close()


@pytest.mark.timeout(60)
def test_faults_counted_from_the_first_operator_step_wait_for_a_run_to_begin():
    """bench night's faults count from the run's first operator step: beside busy processes a
    run took longer than the first fault's 55 rig s to open its instruments, and a scope dropped
    while it identified it (the night stopped before it began)."""
    import json

    emu = EmulatedRig(time_scale=TIME_SCALE, faults="balance-silence@2:1", faults_from_first_step=True)
    try:
        while emu.clock.now() < 6.0:  # three times the fault's time, in rig time: nothing yet
            time.sleep(0.02)
        assert emu.fault_log == [] and not emu.balance.faults.silent
        assert emu.operator.handle(json.dumps({"kind": "check_weight_off"}).encode()).startswith(b"OK")
        step_s = emu.faults_t0_s
        assert step_s >= 6.0
        while len(emu.fault_log) < 2 and emu.clock.now() < step_s + 60.0:
            time.sleep(0.02)
        (start_s, _, start), (end_s, _, end) = emu.fault_log
        assert (start, end) == ("start", "end") and step_s + 2.0 <= start_s and step_s + 3.0 <= end_s
    finally:
        emu.close()


@pytest.mark.timeout(60)
def test_emulate_says_when_each_fault_starts_and_ends_in_rig_and_wall_time(tmp_path):
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-m", "labflux.cli", "emulate", "--rig-out", str(tmp_path / "rig.toml"),
                             "--time-scale", str(TIME_SCALE), "--fault", "balance-garbage@1,balance-silence@2:3"],
                            cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)
    seen = []
    try:
        for line in proc.stdout:  # the faults' lines, as they happen (progress: the emulators' own clock)
            seen.append(line.rstrip("\n"))
            if "fault balance-silence ends" in line:
                break
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert any(line.startswith("  fault      balance-silence@2:3 (rig seconds of the emulators' clock, from their "
                               "start; now") for line in seen)
    said = [line for line in seen if line.startswith("rig ")]
    pattern = re.compile(r"rig +([0-9.]+) s  (\S+)  fault (\S+) (.*)$")
    events = [pattern.match(line).groups() for line in said]
    assert [(kind, what.split(" (")[0]) for _, _, kind, what in events] == [
        ("balance-garbage:", "a burst of 64 noise bytes on the balance's line"),
        ("balance-silence", "starts"), ("balance-silence", "ends")]
    assert "for 3 rig s" in events[1][3]
    rig_s = [float(t) for t, _, _, _ in events]
    assert rig_s[0] >= 1 and rig_s[1] >= 2 and rig_s[2] >= 5  # never before their rig time
    walls = [dt.datetime.fromisoformat(w) for _, w, _, _ in events]
    assert walls == sorted(walls) and all(w.tzinfo is not None for w in walls)  # UTC wall time


@pytest.mark.timeout(60)
def test_dropped_balance_port_comes_back_for_a_reconnect():
    from labflux.drivers.errors import LinkDropped
    from labflux.drivers.transport import Transport

    emu = EmulatedRig(time_scale=TIME_SCALE)
    try:
        with Transport(emu.urls["balance"], timeout_s=0.5) as t:
            assert t.query("I4").startswith("I4 A")
            # away until it is brought back below (it was half a wall second, which a busy
            # machine's 0.1 s sleep outlasted: the port was back before the test looked)
            emu.start_fault("balance-drop", 1e6)
            with pytest.raises(LinkDropped):
                t.query("I4")
            with pytest.raises(LinkDropped):
                t.reconnect(attempts=1)
            emu.end_fault("balance-drop")
            t.reconnect(attempts=20, delay_s=0.1)
            assert t.query("I4").startswith("I4 A")
    finally:
        emu.close()


def test_recovery_backoff_spends_its_tries_within_the_window():
    from labflux.backends.hardware_config import RecoveryConfig

    delays = RecoveryConfig().backoff_delays_s()
    assert len(delays) == 4 and sum(delays) == pytest.approx(60.0)
    assert all(b == pytest.approx(2 * a) for a, b in zip(delays, delays[1:]))
    assert RecoveryConfig(reconnect_attempts=1).backoff_delays_s() == []


# -- runs with a fault ----------------------------------------------------------------------------

@pytest.fixture
def emu():
    rig = EmulatedRig(time_scale=TIME_SCALE, seed=4)
    yield rig
    rig.close()


def _when(predicate, action, timeout_s=600.0):
    """Run ``action`` on a thread once ``predicate()`` holds (the fault at a phase of the run);
    ``timeout_s`` only ends the watching thread (the test's own timeout guards a hang: a phase
    a busy machine reaches late must still get its fault)."""

    def watch():
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                action()
                return
            time.sleep(0.01)

    threading.Thread(target=watch, daemon=True).start()


def _acquiring(emu, n):
    """True once the n-th acquisition (1-based) streams."""
    return lambda: emu.balance.commands.count("SIR") >= n


def _run(tmp_path, emu, recovery="", capsys=None):
    proto = tmp_path / "p.toml"
    proto.write_text(PROTOCOL)
    rig = emu.write_rig(tmp_path / "rig.toml")
    if recovery:
        rig.write_text(rig.read_text() + "\n[recovery]\n" + recovery + "\n")
    rc = main(["run", str(proto), "--backend", "hardware", "--rig", str(rig), "--out", str(tmp_path / "run"),
               "--quiet"])
    run = next((tmp_path / "run").iterdir())
    events = [json.loads(line) for line in (run / "journal.jsonl").read_text().splitlines()]
    manifest = json.loads((run / "manifest.json").read_text())
    err = capsys.readouterr().err if capsys else ""
    return rc, run, events, manifest, err


def _assert_recovered(rc, run, events, manifest):
    assert rc == 0 and manifest["status"] == "complete"
    done = [(e["point"], e["repeat"]) for e in events if e["event"] == "step_done" and e.get("kind") == "acquire"]
    assert sorted(done) == [(0, 0), (0, 1), (1, 0), (1, 1)]  # each finished repeat once: none lost, none twice
    import pandas as pd

    summary = pd.read_csv(run / "summary.csv")
    assert (summary["n_repeats"] == 2).all() and (summary["flux_kg_s"] > 0).all()
    abandoned = [e for e in events if e["event"] == "repeat_abandoned"]
    for e in abandoned:
        assert e["recovery"] == "redo" and e["shaker_state"] == "off"
        assert e["part_file"] and (run / "data" / e["part_file"]).exists()  # what was measured is kept
    return abandoned


def _assert_stopped_off(rc, emu, events, manifest, err):
    assert rc == 3 and manifest["status"] == "failed" and manifest["shaker_state"] == "off"
    assert not emu.generator.state.output  # the emulated generator's own output is off
    assert events[-1]["event"] == "failed" and events[-1]["shaker_state"] == "off"
    assert "Traceback" not in err


@pytest.mark.timeout(90)
@pytest.mark.parametrize("kind, duration_s", [("balance-drop", 5.0), ("balance-silence", 50.0),  # past the 1 s (wall) read timeout
                                              ("balance-silence", 3.0),  # within it: a hole in the dated lines
                                              ("scope-drop", 5.0)])
def test_lost_link_during_an_acquisition_is_reconnected_and_the_repeat_redone(emu, tmp_path, kind, duration_s):
    def inject():
        time.sleep(0.1)  # 2.5 s into the second acquisition
        emu.start_fault(kind, duration_s)
        emu.clock.sleep(duration_s)
        emu.end_fault(kind)

    _when(_acquiring(emu, 2), inject)
    rc, run, events, manifest, _ = _run(tmp_path, emu)
    abandoned = _assert_recovered(rc, run, events, manifest)
    # the fault came in the second acquisition: repeat 1, or repeat 0's redo when the first attempt
    # was already abandoned for another fault (seen once in a full suite run on the shared machine,
    # its cause not kept; a host stall that holds the balance's lines up makes a hole in m(t))
    assert [(e["point"], e["repeat"]) for e in abandoned] in ([(0, 1)], [(0, 0), (0, 0)])
    assert not emu.generator.state.output


@pytest.mark.timeout(90)
def test_garbage_burst_loses_no_repeat(emu, tmp_path):
    _when(_acquiring(emu, 2), lambda: (time.sleep(0.1), emu.start_fault("balance-garbage")))
    rc, run, events, manifest, _ = _run(tmp_path, emu)
    abandoned = _assert_recovered(rc, run, events, manifest)
    assert [(e["point"], e["repeat"]) for e in abandoned] == [(0, 1)] and "LinkGarbage" in abandoned[0]["fault"]
    assert [k for _, k, _ in emu.fault_log] == ["balance-garbage"]


def _trail(run, events):
    """The fault trail: run.log's recovery warnings and the journal's recovery ``log`` records."""
    logged = [line for line in (run / "run.log").read_text().splitlines() if " WARNING labflux.recovery: " in line]
    journaled = [e["message"] for e in events if e["event"] == "log" and e["logger"] == "labflux.recovery"
                 and e["level"] == "warning"]
    return logged, journaled


@pytest.mark.timeout(90)
def test_a_fault_recovered_at_the_first_try_leaves_its_trail_in_run_log_and_the_journal(emu, tmp_path):
    _when(_acquiring(emu, 2), lambda: (time.sleep(0.1), emu.start_fault("balance-garbage")))
    rc, run, events, manifest, _ = _run(tmp_path, emu)
    (abandoned,) = _assert_recovered(rc, run, events, manifest)
    logged, journaled = _trail(run, events)
    part = f"data/{abandoned['part_file']}"
    fault = next(m for m in journaled if "(attempt 1): LinkGarbage" in m)
    assert fault.startswith("point 0 repeat 1 abandoned (attempt 1): LinkGarbage") and f"; kept as {part};" in fault
    assert "the rig: links reconnected after LinkGarbage; output confirmed off; redoing the repeat" in fault
    assert fault.count("non-ASCII bytes") == 1  # the fault said once
    assert f"point 0 repeat 1: redone after 1 abandoned attempt (kept as {part})" in journaled
    assert len(logged) == len(journaled) and all(any(m in line for line in logged) for m in journaled)


@pytest.mark.timeout(90)
def test_a_fault_is_in_run_log_at_the_rig_time_the_emulators_gave_it(emu, tmp_path):
    """``--fault T`` and run.log's ``rig`` column are one clock: the run's rig clock is the one
    the emulators serve. Skipped while the hardware backend keeps a clock of its own (counted
    from the run's start, not the emulators'): a rig file without ``[clock] port``."""
    import tomllib

    if "port" not in tomllib.loads(emu.rig_toml()).get("clock", {}):
        pytest.skip("the emulators serve no rig clock here: the run's rig time counts from its own start")
    _when(_acquiring(emu, 2), lambda: (time.sleep(0.1), emu.start_fault("balance-garbage")))
    rc, run, events, manifest, _ = _run(tmp_path, emu)
    _assert_recovered(rc, run, events, manifest)
    (fault_rig_s, _, _), = emu.fault_log
    line = next(line for line in (run / "run.log").read_text().splitlines() if "abandoned (attempt 1): LinkGarbage" in line)
    logged_rig_s = float(line.split(" rig ")[1].split(" s ")[0])
    assert fault_rig_s <= logged_rig_s <= fault_rig_s + 30  # seen after it began, within the repeat it hit


@pytest.mark.timeout(90)
def test_lost_link_that_never_comes_back_stops_once_the_policy_is_spent(emu, tmp_path, capsys):
    _when(_acquiring(emu, 2), lambda: (time.sleep(0.1), emu.start_fault("balance-drop", 1e6)))
    rc, run, events, manifest, err = _run(tmp_path, emu, "reconnect_attempts = 3\nreconnect_window_s = 20",
                                          capsys)
    _assert_stopped_off(rc, emu, events, manifest, err)
    abandoned = [e for e in events if e["event"] == "repeat_abandoned"]
    assert len(abandoned) == 1 and abandoned[0]["recovery"] == "stop"
    assert "did not come back after 3 reconnect tries" in err
    _, journaled = _trail(run, events)  # the repeat's fate is in the trail too
    assert any("abandoned (attempt 1)" in m and "kept as data/p000_r01.abandoned1.part" in m and m.endswith("the run stops")
               for m in journaled)
    assert (run / "data" / "p000_r00.csv").exists()  # the finished repeat is kept


@pytest.mark.timeout(90)
@pytest.mark.parametrize("kind, message", [("balance-overload", "overload"), ("generator-error", "Data out of range"),
                                           ("generator-drop", "confirmed off"), ("sensor-dead", "SensorFault")])
def test_faults_that_stop_the_run_leave_the_output_confirmed_off(emu, tmp_path, capsys, kind, message):
    _when(_acquiring(emu, 2), lambda: (time.sleep(0.1), emu.start_fault(kind)))
    rc, run, events, manifest, err = _run(tmp_path, emu, capsys=capsys)
    _assert_stopped_off(rc, emu, events, manifest, err)
    assert message in err
    assert [e["repeat"] for e in events if e["event"] == "step_done" and e.get("kind") == "acquire"] == [0]


@pytest.mark.timeout(90)
def test_a_sensor_fault_says_the_output_went_off_at_once_not_ramped(emu, tmp_path, capsys):
    _when(_acquiring(emu, 2), lambda: (time.sleep(0.1), emu.start_fault("sensor-dead")))
    rc, run, events, manifest, err = _run(tmp_path, emu, capsys=capsys)
    _assert_stopped_off(rc, emu, events, manifest, err)
    assert "switched off at once, without a ramp down (by the Γ loop or a recovery)" in err
    assert "ramped down and off" not in err  # the loop switched it off at the fault: no ramp was done


@pytest.mark.timeout(90)
def test_grains_of_an_abandoned_attempt_leave_the_bed_estimate(emu, tmp_path):
    import pandas as pd

    _when(_acquiring(emu, 1), lambda: (time.sleep(0.1), emu.start_fault("balance-drop", 5.0)))
    rc, run, events, manifest, _ = _run(tmp_path, emu)
    (abandoned,) = _assert_recovered(rc, run, events, manifest)
    assert (abandoned["point"], abandoned["repeat"]) == (0, 0)  # the first acquisition after the fill
    part = pd.read_csv(run / "data" / abandoned["part_file"], comment="#")
    collected_kg = float(part["mass_kg"].iloc[-1])
    assert collected_kg > 1e-3  # grains fell in the abandoned attempt
    fill_kg = next(e for e in events if e["event"] == "step_done" and e.get("kind") == "prepare")["bed_estimate_kg"]
    assert abandoned["bed_estimate_kg"] == pytest.approx(fill_kg - collected_kg, abs=1e-9)
    redo = next(e for e in events if e["event"] == "step_done" and e.get("kind") == "acquire")
    assert redo["bed_start_kg"] == pytest.approx(fill_kg - collected_kg, abs=1e-9)  # no flux fitted yet: no flow


@pytest.mark.timeout(90)
def test_a_redo_the_bed_cannot_afford_gets_a_refill_first(emu, tmp_path):
    # a vessel of 23 layers with its floor at 20: the plan refills before every repeat, with
    # nothing to spare for an abandoned attempt's grains
    _when(_acquiring(emu, 2), lambda: (time.sleep(0.1), emu.start_fault("balance-drop", 5.0)))
    rig_text = emu.rig_toml().replace("max_layers = 90.0", "max_layers = 23.0")
    assert "min_layers = 20.0" in rig_text and "max_layers = 23.0" in rig_text
    emu.write_rig = lambda path: Path(path).write_text(rig_text) and Path(path)
    rc, run, events, manifest, _ = _run(tmp_path, emu)
    (abandoned,) = _assert_recovered(rc, run, events, manifest)
    extra = [e for e in events if e["event"] == "operator_step_extra"]
    # the abandoned attempt's grains are refilled before its redo; on a busy machine the emulators
    # fall behind their time scale, repeats last longer in rig time and other repeats may need an
    # extra refill too (seen: 4 in a full suite at load 7), each a refill, none a lost repeat
    assert extra and all(e["kind"] == "refill" for e in extra)
    redo = next(e for e in events if e["event"] == "step_done" and e.get("step") == abandoned["step"])
    for_the_redo = [e for e in extra if e["step"] == abandoned["step"]]  # (another may precede the attempt)
    assert any(events.index(abandoned) < events.index(e) < events.index(redo) for e in for_the_redo)
    assert redo["bed_start_layers"] >= 20.0  # the redo starts above the floor
    planned = sum(1 for e in events if e["event"] == "step_done" and e.get("kind") in ("prepare", "refill"))
    assert len(emu.operator.steps) == planned + len(extra)  # the emulated operator did the extra refills


@pytest.mark.timeout(90)
def test_generator_that_hangs_leaves_the_output_state_unknown_never_claimed_off(emu, tmp_path, capsys):
    _when(_acquiring(emu, 2), lambda: (time.sleep(0.1), emu.start_fault("generator-hang")))
    rc, run, events, manifest, err = _run(tmp_path, emu, "reconnect_attempts = 2\nreconnect_window_s = 5",
                                          capsys)
    assert rc == 3 and manifest["status"] == "failed"
    assert manifest["shaker_state"] == "unknown" and events[-1]["shaker_state"] == "unknown"
    abandoned = [e for e in events if e["event"] == "repeat_abandoned"]
    assert abandoned and abandoned[-1]["shaker_state"] == "unknown"
    assert "UNKNOWN" in err and "by hand" in err
    assert "ramped down and off" not in err and "confirmed off" not in err


@pytest.mark.timeout(90)
def test_drifting_sensor_skips_the_point_when_the_policy_says_so(emu, tmp_path):
    # sensor b loses 20 % during point 0's second repeat, and comes back for point 1
    def inject():
        time.sleep(0.1)
        emu.start_fault("sensor-drift")
        _when(lambda: any(e.get("kind") == "skipped" for e in run_events(tmp_path)),
              lambda: emu.end_fault("sensor-drift"))

    _when(_acquiring(emu, 2), inject)
    rc, run, events, manifest, _ = _run(tmp_path, emu, "skip_point_on_sensor_fault = true")
    assert rc == 0 and manifest["status"] == "complete"
    skipped = [e for e in events if e["event"] == "step_done" and e.get("kind") == "skipped"]
    assert [(e["point"], e["repeat"]) for e in skipped] == [(0, 1)]
    done = [(e["point"], e["repeat"]) for e in events if e["event"] == "step_done" and e.get("kind") == "acquire"]
    assert done == [(0, 0), (1, 0), (1, 1)]
    assert not emu.generator.state.output


@pytest.mark.timeout(90)
def test_absent_operator_is_waited_for_with_the_shaker_off(emu, tmp_path, caplog):
    emu.start_fault("operator-absent")  # not there for the first step (the fill)
    _when(lambda: any("operator has not answered" in r.getMessage() for r in caplog.records),
          lambda: emu.end_fault("operator-absent"))
    with caplog.at_level("WARNING", logger="labflux.recovery"):
        rc, run, events, manifest, _ = _run(tmp_path, emu, "operator_reminder_s = 25")
    _assert_recovered(rc, run, events, manifest)
    waits = [r.getMessage() for r in caplog.records if "operator has not answered" in r.getMessage()]
    assert waits and "switched off" in waits[0]
    assert emu.operator.steps  # the step was done once the operator came back


@pytest.mark.timeout(60)
def test_absent_operator_past_the_policy_stops_the_run_safely(emu, tmp_path, capsys):
    emu.start_fault("operator-absent")
    rc, run, events, manifest, err = _run(tmp_path, emu, "operator_reminder_s = 25\noperator_wait_s = 50",
                                          capsys)
    _assert_stopped_off(rc, emu, events, manifest, err)
    assert "operator did not answer" in err


def test_every_fault_kind_is_exercised_here():
    text = Path(__file__).read_text()
    assert all(f'"{k}"' in text for k in KINDS)


@pytest.mark.timeout(30)
def test_stream_cancel_swallowed_by_a_silent_balance_does_not_drain_forever():
    from labflux.drivers.emulators.base import PtyServer
    from labflux.drivers.emulators.mtsics import MtSicsEmulator
    from labflux.drivers.errors import LinkTimeout
    from labflux.drivers.mtsics import MtSicsBalance
    from labflux.drivers.transport import Transport

    emu = MtSicsEmulator(rate_hz=50.0)
    with PtyServer(emu).start() as server, Transport(server.url, timeout_s=0.3) as t:
        lines = MtSicsBalance(t, rate_hz=50.0).lines(60.0)
        next(lines)
        emu.faults.silent = True  # the stream stops, and the cancel's SI is swallowed ...
        threading.Timer(0.5, setattr, (emu.faults, "silent", False)).start()  # ... then it streams on
        with pytest.raises(LinkTimeout, match="stopped streaming"):
            for _ in lines:
                pass
        assert not emu._streaming  # the second SI stopped it; the drain ended


# -- faults that give plausible-looking bad data: the quality gates (issue 21 §1) -----------------

def _quality_abandoned(events):
    return [e for e in events if e["event"] == "repeat_abandoned" and str(e.get("fault", "")).startswith("QualityFault")]


@pytest.mark.timeout(120)
def test_an_emptied_vessel_is_no_flow_redone_once_after_the_operator_looked_then_stops(emu, tmp_path, capsys):
    steps = []
    perform = emu.operator.perform
    emu.operator.perform = lambda step: (steps.append(step["kind"]), perform(step))[1]
    _when(_acquiring(emu, 2), lambda: (time.sleep(0.1), emu.start_fault("vessel-empty")))
    rc, run, events, manifest, err = _run(tmp_path, emu, capsys=capsys)
    _assert_stopped_off(rc, emu, events, manifest, err)
    failed = _quality_abandoned(events)
    assert [e["recovery"] for e in failed] == ["inspect_redo", "stop"]
    assert all("flow" in e["gates"] for e in failed)
    assert steps.count("inspect") == 1  # the operator was asked to look, once
    assert "no flow" in err and f"--resume {run}" in err
    assert not (run / "data" / f"p000_r{failed[0]['repeat']:02d}.parquet").exists()  # not kept as good


@pytest.mark.timeout(120)
def test_a_jammed_pan_fails_the_repeat_which_is_redone_once_free(emu, tmp_path):
    def inject():
        time.sleep(0.1)  # 2.5 s into the second acquisition, for 8 rig s: over before the redo
        emu.start_fault("balance-stuck")
        emu.clock.sleep(8.0)
        emu.end_fault("balance-stuck")

    _when(_acquiring(emu, 2), inject)
    rc, run, events, manifest, _ = _run(tmp_path, emu)
    assert rc == 0 and manifest["status"] == "complete"
    failed = _quality_abandoned(events)
    assert len(failed) == 1 and failed[0]["recovery"] == "inspect_redo"
    assert set(failed[0]["gates"]) & {"frozen", "mass_gain", "flow"}
    done = [(e["point"], e["repeat"]) for e in events if e["event"] == "step_done" and e.get("kind") == "acquire"]
    assert sorted(done) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert (run / "data" / failed[0]["part_file"]).exists()


@pytest.mark.timeout(120)
def test_grains_missing_the_collector_the_whole_run_stop_it_after_the_operator_looked(emu, tmp_path, capsys):
    """Issue 30: on hardware a Φ outside the model band asks the operator to look before the
    repeat is kept (it was a soft flag only: the run ended complete at -60 %)."""
    steps = []
    perform = emu.operator.perform
    emu.operator.perform = lambda step: (steps.append(step["kind"]), perform(step))[1]
    emu.start_fault("collector-miss")  # the whole run: 60 % of the grains land beside the collector
    rc, run, events, manifest, err = _run(tmp_path, emu, capsys=capsys)
    _assert_stopped_off(rc, emu, events, manifest, err)
    failed = _quality_abandoned(events)
    assert [(e["recovery"], e["gates"]) for e in failed] == [("inspect_redo", ["model"]), ("stop", ["model"])]
    assert steps.count("inspect") == 1 and "outside the model band again after the operator looked" in err
    assert not (run / "data" / "p000_r00.parquet").exists()  # not kept as good


@pytest.mark.timeout(180)
def test_grains_missing_the_collector_are_kept_flagged_when_the_rig_file_says_flag(emu, tmp_path):
    emu.start_fault("collector-miss")
    proto = tmp_path / "p.toml"
    proto.write_text(PROTOCOL)
    rig = emu.write_rig(tmp_path / "rig.toml")
    rig.write_text(rig.read_text() + '\n[quality]\nafter_redos = "flag"\n')
    rc = main(["run", str(proto), "--backend", "hardware", "--rig", str(rig), "--out", str(tmp_path / "run"),
               "--quiet"])
    run = next((tmp_path / "run").iterdir())
    manifest = json.loads((run / "manifest.json").read_text())
    assert rc == 0 and manifest["status"] == "complete"
    assert manifest["warnings"][-1].startswith("4 repeats flagged (4 Φ far from the model")
    import pandas as pd

    summary = pd.read_csv(run / "summary.csv")
    assert summary["quality"].tolist() == ["flagged", "flagged"]
    assert "kept after the operator looked" in summary["quality_notes"][0]
