"""The emergency stop: ``labflux instrument shaker off`` and ``labflux stop RUN_DIR`` (and
``labflux.shaker_off``, ``labflux.stop`` from Python) while a run holds the generator. The run
is asked to stop, ramps down and off, records it, and the asker says off only once the
generator answers so; a holder that does not answer (SIGSTOPped) is reported as unknown, never
a refusal."""

from __future__ import annotations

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

import labflux
from conftest import ROOT, labflux_cmd, sigint_default
from labflux.cli import main
from labflux.drivers.emulators.base import TcpServer
from labflux.drivers.emulators.generator import GeneratorEmulator
from labflux.safety import stop_request as stop_mod
from labflux.sim.emulated_rig import EmulatedRig

pytestmark = pytest.mark.timeout(120)  # a hang guard only: every wait below counts the run's progress


@pytest.fixture
def bench(tmp_path, monkeypatch):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    emu = EmulatedRig(time_scale=25.0, seed=4)
    rig = emu.write_rig(tmp_path / "rig.toml")
    yield emu, rig, tmp_path
    emu.close()


def _start_run(rig: Path, out: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"}
    return subprocess.Popen(labflux_cmd("run", "quickstart", "--backend", "hardware", "--rig", rig, "--acquisition-s",
                                        "10", "--repeats", "2", "--out", out, "--quiet"),
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)


def _driven_run(emu, rig, tmp_path) -> tuple[subprocess.Popen, Path]:
    """A hardware run over the emulators, once it drives the shaker (its manifest names it)."""
    out = tmp_path / "runs"
    proc = _start_run(rig, out)
    while True:
        assert proc.poll() is None, proc.communicate()
        dirs = list(out.glob("quickstart-*")) if out.exists() else []
        manifest = _manifest(dirs[0]) if dirs else {}
        if manifest.get("status") == "running" and manifest.get("pid") == proc.pid and emu.generator.state.output:
            return proc, dirs[0]
        time.sleep(0.02)


def _kill_with_its_guardian(proc, run_dir: Path) -> None:
    """kill -9 of the run and of its guardian (tests/test_guardian.py: the guardian alone would
    switch the output off): no shutdown, the generator left driven, the manifest says running."""
    os.kill(_manifest(run_dir)["guardian_pid"], signal.SIGKILL)
    proc.kill()
    proc.communicate(timeout=60)


def _manifest(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "manifest.json").read_text())
    except (OSError, ValueError):
        return {}


def _ended(proc) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=60)
    return proc.returncode, out, err


def _answered_off(pid: int, line: str) -> bool:
    """The run's answer confirmed off, by its shutdown's ramp or, when a busy machine kept its
    loop from its next beat past the listener's grace, by the listener's off at once (either
    way the generator said off; which one depends on the machine's load, not on the product)."""
    return re.search(
        rf"process {pid} answered: (run stopped: shaker (ramped down and off|off: its output had been switched off "
        r"at once)|the holder's loop did not stop within [0-9.]+ s; its stop listener sent the output off at once: "
        r"off \(confirmed by the generator\))", line) is not None


def _cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_instrument_shaker_off_stops_the_run_holding_the_generator(bench, capsys):
    emu, rig, tmp_path = bench
    proc, run_dir = _driven_run(emu, rig, tmp_path)
    try:
        rc, out, err = _cli(capsys, "instrument", "--rig", rig, "shaker", "off")
    except BaseException:
        proc.send_signal(signal.SIGTERM)
        raise
    run_rc, _, run_err = _ended(proc)
    assert rc == 0, err
    assert f"held by labflux process {proc.pid}" in out and "asking it to stop" in out
    assert f"process {proc.pid} answered ({run_dir})" in out and "(its output state: off)" in out
    assert "(confirmed)" in out.splitlines()[-1]  # the generator itself asked once the run let go
    assert not emu.generator.state.output
    assert "in use by" not in out + err  # never refused
    assert run_rc == 130 and "Run stopped on request" in run_err and "--resume" in run_err
    manifest = _manifest(run_dir)
    assert manifest["status"] == "interrupted" and manifest["shaker_state"] == "off"
    assert "stopped on request (labflux instrument shaker off" in manifest["reason"]
    events = [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines()]
    assert events[-1]["event"] == "interrupted" and events[-1]["shaker_state"] == "off"


@pytest.fixture
def slow_bench(tmp_path, monkeypatch):
    """The emulators at the rig's own pace (× 1): a settle outlasts the stop listener's grace."""
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    emu = EmulatedRig(time_scale=1.0, seed=4)
    rig = emu.write_rig(tmp_path / "rig.toml")
    yield emu, rig, tmp_path
    emu.close()


@pytest.mark.parametrize("command", ["shaker off", "stop"])
def test_an_emergency_off_during_a_settle_tells_one_story(slow_bench, capsys, command):
    # issue 31: asked during a settle (no beat for longer than the listener's grace), the run's
    # listener answered "the output state is UNKNOWN" before the run's shutdown confirmed off,
    # and the asker printed that, then "output was already off (confirmed)"
    emu, rig, tmp_path = slow_bench
    proc, run_dir = _driven_run(emu, rig, tmp_path)
    try:
        argv = ("instrument", "--rig", rig, "shaker", "off") if command == "shaker off" else ("stop", run_dir)
        rc, out, err = _cli(capsys, *argv)
    except BaseException:
        proc.send_signal(signal.SIGTERM)
        raise
    run_rc, _, run_err = _ended(proc)
    lines = out.splitlines()
    assert rc == 0 and err == "", (out, err)
    assert "unknown" not in out.lower(), out  # confirmed off: never UNKNOWN on the way
    if command == "shaker off":
        assert "asking it to stop" in lines[0] and f"process {proc.pid} answered" in lines[1]
        assert lines[-1].startswith(f"output off, as process {proc.pid} left it") and "(confirmed)" in lines[-1]
    else:
        assert f"process {proc.pid} answered: " in lines[0]
        assert lines[-1].startswith("its manifest: status interrupted, output off")
    assert not emu.generator.state.output and run_rc == 130 and "--resume" in run_err
    assert _manifest(run_dir)["shaker_state"] == "off"


def test_labflux_stop_stops_a_run_by_its_folder(bench, capsys):
    emu, rig, tmp_path = bench
    proc, run_dir = _driven_run(emu, rig, tmp_path)
    try:
        rc, out, err = _cli(capsys, "stop", run_dir)
    except BaseException:
        proc.send_signal(signal.SIGTERM)
        raise
    run_rc, _, _ = _ended(proc)
    assert rc == 0, err
    assert _answered_off(proc.pid, out), out
    assert "its manifest: status interrupted, output off (stopped on request (labflux stop" in out
    assert not emu.generator.state.output and run_rc == 130
    # asked again, a stopped run is nothing to stop, and says its recorded state
    rc, out, err = _cli(capsys, "stop", run_dir)
    assert rc == 0 and "not running (status interrupted)" in out and "output is off" in out


def test_a_holder_that_does_not_answer_is_reported_unknown_never_refused(bench, capsys):
    emu, rig, tmp_path = bench
    proc, run_dir = _driven_run(emu, rig, tmp_path)
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        rc, out, err = _cli(capsys, "instrument", "--rig", rig, "shaker", "off", "--wait-s", "0.5")
        assert rc == 3
        assert f"process {proc.pid} did not answer within 0.5 s" in out
        assert "sending the off over the port past its lock" in out
        assert "UNKNOWN" in err and "switch the amplifier off by hand" in err and "(confirmed)" not in out + err
        assert "UNKNOWN" not in out and len(err.splitlines()) == 1  # said once, last: never confirmed
        assert "in use by" not in out + err and "Traceback" not in err
        rc, out, err = _cli(capsys, "stop", run_dir, "--wait-s", "0.5")
        assert rc == 3 and f"asked process {proc.pid} to stop; it did not answer within 0.5 s" in out
        assert "the run's state and the output are not confirmed" in out and "UNKNOWN" in err
        assert "UNKNOWN" not in out and len(err.splitlines()) == 1
        assert f"still held by labflux process {proc.pid}: sending the off over the port past its lock" in out
    finally:
        os.kill(proc.pid, signal.SIGCONT)
    # the request stays: the run stops as soon as it runs again, output off and confirmed (its rig
    # clock jumped while it was stopped: a settle may time out first, and that fault stops it)
    run_rc, _, run_err = _ended(proc)
    manifest = _manifest(run_dir)
    assert (run_rc, manifest["status"]) in ((130, "interrupted"), (3, "failed")), run_err
    assert manifest["shaker_state"] == "off"
    assert not emu.generator.state.output


def test_instrument_shaker_off_ends_a_shaker_set_hold_in_another_terminal(bench, capsys):
    emu, rig, tmp_path = bench
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    hold = subprocess.Popen(labflux_cmd("instrument", "--rig", rig, "shaker", "set", "--frequency-hz", "60", "--gamma",
                                        "2", "--seconds", "86400"),
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)
    try:
        assert hold.stdout.readline().startswith("settled at f = 60 Hz")
        rc, out, err = _cli(capsys, "instrument", "--rig", rig, "shaker", "off")
    except BaseException:
        hold.send_signal(signal.SIGTERM)
        raise
    hold_out, hold_err = hold.communicate(timeout=60)
    assert rc == 0, err
    assert f"process {hold.pid} answered: instrument shaker set ramped down: output off" in out
    assert "(confirmed)" in out.splitlines()[-1] and not emu.generator.state.output
    assert hold.returncode == 130 and "stop requested by process" in hold_err
    assert "ramped down and off (confirmed by the generator)" in hold_out


def test_labflux_stop_of_a_killed_run_switches_its_generator_off_itself(bench, capsys):
    emu, rig, tmp_path = bench
    proc, run_dir = _driven_run(emu, rig, tmp_path)
    _kill_with_its_guardian(proc, run_dir)
    assert emu.generator.state.output and _manifest(run_dir)["status"] == "running"
    rc, out, err = _cli(capsys, "stop", run_dir)
    assert rc == 0, err
    assert f"its process {proc.pid} is gone but the manifest says running (killed?)" in out
    assert "sending the off over the run's generator port" in out
    assert "ramped down from" in out.splitlines()[-1] and "(confirmed)" in out.splitlines()[-1]
    assert "UNKNOWN" not in out + err  # the generator confirmed it: no alarm on the way
    assert not emu.generator.state.output


def test_labflux_stop_stops_a_simulated_run_too(tmp_path, monkeypatch):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"}
    proc = subprocess.Popen(labflux_cmd("run", "quickstart", "--speed", "20", "--out", tmp_path / "runs", "--quiet"),
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)
    try:
        while True:  # until its first repeat is done
            assert proc.poll() is None, proc.communicate()
            dirs = list((tmp_path / "runs").glob("quickstart-*"))
            journal = dirs[0] / "journal.jsonl" if dirs else None
            if journal is not None and journal.exists() and '"step_done"' in journal.read_text():
                break
            time.sleep(0.05)
        res = subprocess.run(labflux_cmd("stop", dirs[0]), capture_output=True, text=True, env=env, cwd=ROOT,
                             timeout=60, preexec_fn=sigint_default)
    except BaseException:
        proc.send_signal(signal.SIGTERM)
        raise
    run_rc, _, _ = _ended(proc)
    assert res.returncode == 0, res.stderr
    assert "its manifest: status interrupted, output off" in res.stdout and run_rc == 130
    assert _manifest(dirs[0])["shaker_state"] == "off"


def test_a_listener_whose_loop_does_not_stop_switches_the_output_off_itself(tmp_path, monkeypatch):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    asked, offs = [], []
    listener = stop_mod.StopListener(asked.append, lambda: offs.append(1) or "off", grace_s=0.2, poll_s=0.02).start()
    try:
        outcome = stop_mod.ask_to_stop(os.getpid(), "a test", answer_s=5, finish_s=5)
    finally:
        listener.close()
    assert asked and asked[0]["reason"] == "a test" and offs == [1]
    assert outcome.answered and outcome.state == "off" and "did not stop within 0.2 s" in outcome.detail


def test_a_listener_that_cannot_confirm_leaves_the_final_word_to_the_holders_shutdown(tmp_path, monkeypatch):
    # issue 31: the listener's own "unknown" (its off not confirmed: the link already closed by
    # the shutdown) was the answer read, though the shutdown confirmed off just after
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    offs = []
    listener = stop_mod.StopListener(lambda request: None, lambda: offs.append(1) or "unknown", grace_s=0.1,
                                     poll_s=0.02)

    def shutdown_confirms_off_after_the_listeners_off():
        while not offs:
            time.sleep(0.01)
        time.sleep(0.3)
        listener.close("off", "run stopped: shaker ramped down and off, files closed")

    listener.on_request = lambda request: threading.Thread(target=shutdown_confirms_off_after_the_listeners_off).start()
    listener.start()
    try:
        outcome = stop_mod.ask_to_stop(os.getpid(), "a test", answer_s=5, finish_s=5)
    finally:
        listener.close()
    assert offs == [1]
    assert outcome.state == "off" and outcome.detail == "run stopped: shaker ramped down and off, files closed"


def test_a_holder_that_never_confirms_gives_no_final_state_never_a_guess(tmp_path, monkeypatch):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    listener = stop_mod.StopListener(lambda request: None, lambda: "unknown", grace_s=0.1, poll_s=0.02).start()
    try:
        outcome = stop_mod.ask_to_stop(os.getpid(), "a test", answer_s=5, finish_s=0.5)
    finally:
        listener.close()
    assert outcome.answered and outcome.state is None
    assert "not confirmed by the generator yet" in outcome.detail


def test_a_stale_request_of_an_earlier_process_is_not_obeyed(tmp_path, monkeypatch):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    request, _ = stop_mod._paths(os.getpid())
    request.parent.mkdir(parents=True)
    request.write_text(json.dumps({"id": "old", "from_pid": 1, "reason": "long ago"}))
    os.utime(request, (time.time() - 3600, time.time() - 3600))
    asked = []
    listener = stop_mod.StopListener(asked.append, None, poll_s=0.02).start()
    try:
        outcome = stop_mod.ask_to_stop(os.getpid(), "now", answer_s=5, finish_s=0.1)
    finally:
        listener.close()
    assert [a["reason"] for a in asked] == ["now"] and outcome.answered


def test_labflux_stop_of_a_folder_that_is_not_a_run_is_one_line_exit_2(tmp_path):
    res = subprocess.run([sys.executable, "-m", "labflux.cli", "stop", str(tmp_path)], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=60, preexec_fn=sigint_default)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "not a labflux run folder" in res.stderr


# -- from Python: labflux.stop and labflux.shaker_off -------------------------------------------

def test_labflux_stop_from_python_stops_a_run_by_its_folder(bench):
    emu, rig, tmp_path = bench
    proc, run_dir = _driven_run(emu, rig, tmp_path)
    try:
        report = labflux.stop(run_dir)
    except BaseException:
        proc.send_signal(signal.SIGTERM)
        raise
    run_rc, _, run_err = _ended(proc)
    assert report.state == "off" and report.exit_status == 0 and report.off is None, (report.lines, run_err)
    assert _answered_off(proc.pid, report.lines[0]), (report.lines, run_err)  # the run confirmed it
    assert not emu.generator.state.output and run_rc == 130
    manifest = _manifest(run_dir)
    assert manifest["status"] == "interrupted" and manifest["shaker_state"] == "off"
    assert "stopped on request (labflux.stop (process" in manifest["reason"]  # who asked, in the run's record


def test_labflux_stop_from_python_of_a_killed_run_switches_its_generator_off_itself(bench):
    emu, rig, tmp_path = bench
    proc, run_dir = _driven_run(emu, rig, tmp_path)
    _kill_with_its_guardian(proc, run_dir)
    assert emu.generator.state.output
    report = labflux.stop(run_dir)
    assert report.state == "off" and report.off is not None and report.off.state == "off"
    assert any("sending the off over the run's generator port" in line for line in report.lines)
    assert "(confirmed)" in report.lines[-1] and not emu.generator.state.output


@pytest.fixture
def generator(tmp_path, monkeypatch):
    """A lone emulated generator, its output on, and a rig file whose [generator] names it (its
    [balance] is not valid: the emergency off reads the generator's table only)."""
    from labflux.drivers.generator import ScpiGenerator
    from labflux.drivers.transport import Transport

    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    emu = GeneratorEmulator(model="33522B")
    with TcpServer(emu).start() as server:
        with Transport(server.url, timeout_s=0.3) as t:
            g = ScpiGenerator(t, channel=1)
            g.prepare(40.0, 4.0)
            g.set_vpp(2.0)
            g.output(True)
        rig = tmp_path / "rig.toml"
        rig.write_text(f'[generator]\nport = "{server.url}"\ntimeout_s = 0.3\n\n[balance]\nport = ""\n')
        yield emu, rig


@pytest.mark.timeout(60)
def test_labflux_shaker_off_from_python_says_off_once_the_generator_confirms(generator):
    emu, rig = generator
    assert emu.state.output
    report = labflux.shaker_off(rig)
    assert report.state == "off" and report.exit_status == 0
    assert "ramped down from 2 Vpp and switched off (confirmed)" in report.lines[-1]
    assert not emu.state.output


@pytest.mark.timeout(60)
def test_labflux_shaker_off_from_python_never_says_off_when_the_generator_does_not_answer(generator):
    emu, rig = generator
    emu.faults.silent = True
    report = labflux.shaker_off(rig, wait_s=0.5)
    assert report.state == "unknown" and report.exit_status == 3
    assert "did not answer" in report.lines[-1] and "UNKNOWN" in report.lines[-1]
    assert "switch the amplifier off by hand" in report.lines[-1]
    assert not any("confirmed" in line for line in report.lines)


@pytest.mark.timeout(60)
def test_bad_input_to_the_python_emergency_stop_is_one_line(tmp_path):
    sim_rig = ROOT / "protocols" / "rigs" / "dem_rehearsal.toml"  # a simulated rig's file: no generator
    for call, expected in [
        (lambda: labflux.shaker_off(tmp_path / "nowhere.toml"), f"{tmp_path / 'nowhere.toml'}: no such rig file"),
        (lambda: labflux.shaker_off(tmp_path), "is a folder, not a rig file"),
        (lambda: labflux.shaker_off(sim_rig), f"{sim_rig}: no [generator] table: not a hardware rig file"),
        (lambda: labflux.stop(tmp_path), "not a labflux run folder"),
        (lambda: labflux.stop(tmp_path, wait_s=0), "wait_s must be in (0, 600] s"),
        (lambda: labflux.shaker_off(sim_rig, wait_s=float("nan")), "wait_s must be in (0, 600] s"),
    ]:
        with pytest.raises(labflux.UserError) as err:
            call()
        assert len(str(err.value).splitlines()) == 1 and expected in str(err.value)


def test_a_listener_names_its_run_and_its_log_says_who_asked_and_why_its_off_failed(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))

    def off_fails():
        raise RuntimeError("the link is busy")

    run_dir = tmp_path / "run"
    listener = stop_mod.StopListener(lambda request: None, off_fails, run_dir=run_dir, grace_s=0.1, poll_s=0.02)
    with caplog.at_level("WARNING", logger=stop_mod.log.name):
        listener.start()
        try:
            outcome = stop_mod.ask_to_stop(os.getpid(), "a test", answer_s=5, finish_s=0.5)
        finally:
            listener.close()
    assert outcome.answered and outcome.state is None and outcome.run_dir == str(run_dir)  # never a guess
    assert f"stop requested by process {os.getpid()}: a test" in caplog.text
    assert "stop request: switching the output off failed: the link is busy" in caplog.text


def test_a_port_whose_lock_names_no_process_is_said_so_and_a_port_that_cannot_open_is_unknown(tmp_path):
    import socket

    from labflux.drivers.errors import PortInUse
    from labflux.safety.emergency import OffReport, _past_the_holder

    with socket.socket() as s:  # a port nothing listens on once closed
        s.bind(("127.0.0.1", 0))
        port = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    from labflux.backends.hardware_config import GeneratorConfig

    section = GeneratorConfig(port=port, timeout_s=0.2)
    busy = PortInUse(f"{port} is held")
    busy.holder = {"command": "run"}  # a lock file that names no process
    report = OffReport()
    assert _past_the_holder(section, busy, report, 0.2, 0.2, "a test") is None
    assert report.lines[0] == f"{port}: held by a labflux process the lock file does not name; sending the off over the port past its lock"
    assert "the output state is UNKNOWN; switch the amplifier off by hand" in report.lines[-1]
    assert report.state == "unknown" and report.holder_pid is None
    gone = 2**22 + 7  # no such process
    busy.holder = {"pid": gone, "command": "run"}
    report = OffReport()
    assert _past_the_holder(section, busy, report, 0.2, 0.2, "a test") is None
    assert report.lines[:2] == [f"{port}: held by labflux process {gone} (run); asking it to stop", f"process {gone} is gone"]
    assert report.holder_pid == gone and "UNKNOWN" in report.lines[-1]


def test_the_guardian_s_off_leaves_a_port_another_process_holds_and_a_holder_that_answered_gets_its_time(monkeypatch):
    from labflux.backends.hardware_config import GeneratorConfig
    from labflux.drivers.errors import DriverError, PortInUse
    from labflux.safety import emergency

    opened = []

    def held(section, take_lock=True):
        opened.append(take_lock)
        if not take_lock:
            raise DriverError("connection refused")
        busy = PortInUse(f"{section.port} is held")
        busy.holder = {"pid": 4242, "command": "run"}
        raise busy

    monkeypatch.setattr(emergency, "_open", held)
    section = GeneratorConfig(port="tcp://127.0.0.1:9", timeout_s=0.2)
    report = emergency.generator_off(section, leave_holder=True)
    assert report.held_by == 4242 and report.state == "unknown"
    assert report.lines == ["tcp://127.0.0.1:9: held by labflux process 4242 (run)"] and opened == [True]
    opened.clear()
    report = emergency.generator_off(section, answer_s=0.2, holder_answered=True)  # it answered: it may let go
    assert opened[0] is True and opened.count(True) > 1 and opened[-1] is False  # tried again, then past its lock
    assert report.lines[0] == "tcp://127.0.0.1:9: still held by labflux process 4242, which answered: waiting for it to let go"
    assert report.lines[1] == "process 4242 still holds tcp://127.0.0.1:9: sending the off over the port past its lock"
    assert report.state == "unknown" and "UNKNOWN" in report.lines[-1]


def test_a_stop_listener_left_open_never_keeps_python_from_ending(tmp_path, monkeypatch):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    stop_mod.StopListener(lambda request: None).start().close()  # in this process too: closed at once
    code = "from labflux.safety.stop_request import StopListener; StopListener(lambda r: None).start(); print('left open')"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=60,
                         preexec_fn=sigint_default)  # the timeout: a backstop for a process that never ends
    assert res.returncode == 0 and res.stdout.strip() == "left open", res.stderr


def test_a_generator_whose_output_stays_on_after_the_off_is_said_on_never_silent(monkeypatch):
    """A stuck output relay (``OUTP?`` answers 1 after ``OUTP OFF``): the generator answered, and
    its answer is that the output is still ON; the person is told that, not that it was silent."""
    from labflux.backends.hardware_config import GeneratorConfig
    from labflux.safety import emergency
    from scripted_link import ScriptedLink

    def stuck_on(command: str):
        answers = {"*IDN?": "Agilent Technologies,33522B,MY00000001,4.00", "SYST:ERR?": '+0,"No error"',
                   "OUTP1?": "1", "SOUR1:VOLT?": "+2.000000000000000E+00"}
        return [answers[command]] if command in answers else []

    link = ScriptedLink(stuck_on, timeout_s=0.05)
    monkeypatch.setattr(emergency, "_open", lambda section, take_lock=True: link)
    report = emergency.generator_off(GeneratorConfig(port="tcp://127.0.0.1:9", timeout_s=0.05))
    assert report.state == "unknown" and report.exit_status == 3
    (line,) = report.lines
    assert line.startswith("tcp://127.0.0.1:9: the generator answered that its output is still ON (")
    assert line.endswith("); sent OUTP OFF once more, unconfirmed: switch the amplifier off by hand")
    assert "did not answer" not in line and link.commands[-1] == "OUTP1 OFF"  # the off sent once more


# -- labflux stop of a run folder, in process: each way a run is found, asked and answered -------------------
#: the scripted generator's port (never opened: the link is a script)
_PORT = "tcp://127.0.0.1:9"


def _scripted_generator(output: str = "0"):
    """A generator over a script whose ``OUTP?`` answers ``output`` (0: off)."""
    from scripted_link import ScriptedLink

    answers = {"*IDN?": "Agilent Technologies,33522B,MY00000001,4.00", "SYST:ERR?": '+0,"No error"',
               "OUTP1?": output, "SOUR1:VOLT?": "+2.000000000000000E+00"}
    return ScriptedLink(lambda command: [answers[command]] if command in answers else [], timeout_s=0.05)


@pytest.fixture
def run_record(tmp_path, monkeypatch):
    """``run_record(**manifest)``: the store of a run folder whose manifest says ``manifest`` (a
    simulated run unless it says otherwise); the stop's files in the test's own folder."""
    from labflux.store import RunStore

    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    stores = []

    def make(**manifest):
        stores.append(RunStore.create(tmp_path / "runs", "demo",
                                      {"protocol": {"name": "demo"}, "backend": "sim", **manifest}))
        return stores[-1]

    yield make
    for store in stores:
        store.close()


def _on_hardware(port: str = _PORT) -> dict:
    return {"backend": "hardware", "rig": {"config": {"generator": {"port": port, "timeout_s": 0.05}}}}


def _here(pid: int) -> dict:
    import socket

    return {"status": "running", "pid": pid, "host": socket.gethostname()}


def test_labflux_stop_of_a_run_that_is_not_running_reports_its_record(run_record):
    from labflux.safety.stop_run import stop_run

    done = run_record(status="complete").run_dir  # a complete run records no shaker_state: its end switched off
    report = stop_run(done, answer_s=0.2, finish_s=0.2)
    assert report.state == "off" and report.exit_status == 0 and report.generator is None
    assert report.lines == [f"{done}: not running (status complete): nothing to stop; its record says the output is off"]
    killed = run_record(status="interrupted", shaker_state="unknown", **_on_hardware()).run_dir
    report = stop_run(killed, answer_s=0.2, finish_s=0.2)
    assert report.state == "unknown" and report.generator == {"port": _PORT, "timeout_s": 0.05}  # the off may go there
    assert report.lines[-1] == report.unknown_line
    simulated = run_record(status="interrupted", shaker_state="unknown").run_dir
    assert stop_run(simulated, answer_s=0.2, finish_s=0.2).generator is None  # no port to send an off over


def test_labflux_stop_of_a_running_run_it_cannot_ask_says_why_and_never_off(run_record):
    import socket

    from labflux.safety.stop_run import stop_run

    unnamed = run_record(status="running").run_dir
    report = stop_run(unnamed, answer_s=0.2, finish_s=0.2)
    assert report.state == "unknown" and report.lines == [
        f"{unnamed}: running, but its manifest does not say which process runs it (a labflux before the emergency "
        "stop): not asked", report.unknown_line]
    elsewhere = run_record(status="running", pid=os.getpid(), host="another-host").run_dir
    report = stop_run(elsewhere, answer_s=0.2, finish_s=0.2)
    assert report.state == "unknown" and report.lines == [
        f"{elsewhere}: runs on another-host, not on this machine: not asked",
        f"the output state is UNKNOWN here: run labflux stop {elsewhere} on another-host"]
    gone = 2**22 + 7
    killed = run_record(status="running", pid=gone, host=socket.gethostname()).run_dir
    report = stop_run(killed, answer_s=0.2, finish_s=0.2)
    assert report.state == "unknown" and report.lines[0] == (
        f"{killed}: its process {gone} is gone but the manifest says running (killed?): the output was not confirmed off")


def test_labflux_stop_of_a_run_that_does_not_answer_sends_the_off_past_its_lock_without_asking_again(
    run_record, monkeypatch
):
    from labflux.backends.hardware_config import GeneratorConfig
    from labflux.drivers.errors import PortInUse
    from labflux.safety import emergency
    from labflux.safety.stop_run import stop_run

    holder = subprocess.Popen(["sleep", "600"], start_new_session=True, preexec_fn=sigint_default)  # hung: no answer
    opened: list[bool] = []

    def held_by_the_run(section, take_lock=True):
        opened.append(take_lock)
        if take_lock:
            busy = PortInUse(f"{section.port} is held")
            busy.holder = {"pid": holder.pid, "command": "run"}
            raise busy
        return _scripted_generator("0")

    monkeypatch.setattr(emergency, "_open", held_by_the_run)
    try:
        run = run_record(**_here(holder.pid), **_on_hardware()).run_dir
        report = stop_run(run, answer_s=0.3, finish_s=0.3, generator_model=GeneratorConfig)
    finally:
        holder.kill()
        holder.wait()
    assert report.unanswered and not report.answered
    assert report.lines[0].startswith(f"{run}: asked process {holder.pid} to stop; it did not answer within 0.3 s")
    assert report.lines[1:3] == [
        f"sending the off over the run's generator port {_PORT}",
        f"{_PORT}: still held by labflux process {holder.pid}: sending the off over the port past its lock"]
    assert opened == [True, False]  # never asked a second time
    assert report.state == "off" and report.off.state == "off" and report.lines[-1].endswith("(confirmed) [33522B]")


@pytest.mark.parametrize("model", [False, True], ids=["no generator model", "its generator model"])
def test_labflux_stop_of_a_run_that_said_stopping_but_gave_no_final_state(run_record, monkeypatch, model):
    from labflux.backends.hardware_config import GeneratorConfig
    from labflux.drivers.errors import PortInUse
    from labflux.safety import emergency
    from labflux.safety.stop_run import stop_run

    opened: list[bool] = []

    def let_go_once_asked(section, take_lock=True):  # the run lets go of the port as it ends
        opened.append(take_lock)
        if len(opened) == 1:
            busy = PortInUse(f"{section.port} is held")
            busy.holder = {"pid": os.getpid(), "command": "run"}
            raise busy
        return _scripted_generator("0")

    monkeypatch.setattr(emergency, "_open", let_go_once_asked)
    run = run_record(**_here(os.getpid()), **_on_hardware()).run_dir
    listener = stop_mod.StopListener(lambda request: None, None, run_dir=run, grace_s=30, poll_s=0.02).start()
    try:  # its loop never stops: "stopping", and no final word
        report = stop_run(run, answer_s=20, finish_s=0.3, generator_model=GeneratorConfig if model else None)
    finally:
        listener.close()
    assert report.answered and not report.unanswered
    assert report.lines[0] == (f"{run}: process {os.getpid()} said it was stopping (stopping) but gave no final "
                               "state within 0.3 s: the output was not confirmed off")
    if not model:
        assert report.state == "unknown" and report.lines[1:] == [report.unknown_line] and opened == []
        return
    assert report.lines[2] == f"{_PORT}: still held by labflux process {os.getpid()}, which answered: waiting for it to let go"
    assert opened == [True, True]  # not asked again: given its time to let go, then the port taken
    assert report.state == "off" and report.lines[-1] == (
        f"output off, as process {os.getpid()} left it; sent OUTP OFF again (confirmed) [33522B]")


@pytest.mark.parametrize(("status", "recorded", "said", "state"), [
    ("complete", {}, "output off", "off"),  # it finished as it was asked: a complete run's end switched off
    ("interrupted", {"shaker_state": "off", "reason": "stopped on request"}, "output off (stopped on request)", "off"),
    ("interrupted", {"shaker_state": "unknown"}, "output not confirmed off", "unknown"),
    ("interrupted", {}, "output not confirmed off", "unknown"),  # a record that says nothing says no off
])
def test_labflux_stop_reports_the_end_the_run_recorded_beside_its_answer(run_record, status, recorded, said, state):
    from labflux.safety.stop_run import stop_run

    store = run_record(**_here(os.getpid()), **_on_hardware())
    listener = None

    def shut_down(request):  # the run's shutdown: its record, then its answer (off, confirmed)
        store.update_manifest(status=status, **recorded)
        listener.answer("off", "run stopped: shaker ramped down and off")

    listener = stop_mod.StopListener(shut_down, None, run_dir=store.run_dir, grace_s=30, poll_s=0.02).start()
    try:
        report = stop_run(store.run_dir, answer_s=20, finish_s=20)
    finally:
        listener.close()
    assert report.lines[:2] == [f"{store.run_dir}: process {os.getpid()} answered: run stopped: shaker ramped down and off",
                                f"its manifest: status {status}, {said}"]
    assert report.state == state and report.answered
    assert report.generator == (None if state == "off" else {"port": _PORT, "timeout_s": 0.05})


def test_a_lock_that_names_its_process_but_not_its_command_is_said_with_a_question_mark(tmp_path, monkeypatch):
    from labflux.backends.hardware_config import GeneratorConfig
    from labflux.drivers.errors import PortInUse
    from labflux.safety.emergency import OffReport, _past_the_holder

    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    gone = 2**22 + 7
    busy = PortInUse(f"{_PORT} is held")
    busy.holder = {"pid": gone}  # a lock file of an older labflux: no command
    report = OffReport()
    _past_the_holder(GeneratorConfig(port=_PORT, timeout_s=0.05), busy, report, 0.2, 0.2, "a test")
    assert report.lines[0] == f"{_PORT}: held by labflux process {gone} (?); asking it to stop"


def test_an_answer_of_another_request_read_meanwhile_does_not_end_the_askers_wait_for_its_own(tmp_path, monkeypatch):
    """Two people stop one run at once: the answer file, between the holder's "stopping" and its
    final word to this asker, holds the answer to the other request. This asker waits on for its
    own final word (the holder is alive) and reports it."""
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    _, answer = stop_mod._paths(os.getpid())
    read = stop_mod._read
    foreign_read = threading.Event()

    def asker_reads(path):
        got = read(path)
        if path != answer or got is None:
            return got
        if got.get("id") == "the-other-request":
            foreign_read.set()  # the asker has read the other request's answer: now the holder's final word
        elif got.get("state") == "stopping" and not foreign_read.is_set():  # the other asker's answer replaces it
            stop_mod._write_whole(answer, {"id": "the-other-request", "state": "stopping", "detail": "stopping"})
        return got

    monkeypatch.setattr(stop_mod, "_read", asker_reads)
    listener = None

    def shut_down(request):
        def final_word():
            if foreign_read.wait(60):
                listener.answer("off", "run stopped: shaker ramped down and off")

        threading.Thread(target=final_word, daemon=True).start()

    listener = stop_mod.StopListener(shut_down, None, grace_s=30, poll_s=0.02).start()
    try:
        outcome = stop_mod.ask_to_stop(os.getpid(), "a test", answer_s=20, finish_s=20)
    finally:
        listener.close()
    assert foreign_read.is_set() and outcome.answered
    assert outcome.state == "off" and outcome.detail == "run stopped: shaker ramped down and off"
