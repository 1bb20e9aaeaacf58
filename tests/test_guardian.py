"""The shaker's guardian (``labflux.safety.guardian``, issue 30): a process of its own, started
with every hardware run, that switches the generator off when the run is gone with it on, and
says "off" only once the generator answered ``OUTP?`` 0.

Over the emulators: kill -9 of a hardware run leaves the output confirmed off by the guardian;
a generator that comes back after the run's reconnect window is switched off; a person's stop
(``labflux stop``) ends the guardian. Every wait counts polling rounds of the emulated
generator's state (a hang guard in rounds, not a speed limit)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import threading
import time
from pathlib import Path

import pytest

from conftest import ROOT, labflux_cmd, sigint_default
from labflux.safety import guardian as guardian_mod
from labflux.safety.emergency import OffReport
from labflux.safety.pulse import Pulse, guardian_dir, guardian_log_path, pulse_path, read_pulse
from labflux.safety.stop_request import ask_to_stop
from labflux.sim.emulated_rig import EmulatedRig

pytestmark = pytest.mark.timeout(180)  # a hang guard only: the waits below count polling rounds

#: polling rounds of ``ROUND_S`` a wait may take before the test says what did not happen
ROUNDS = 1200
ROUND_S = 0.05


@pytest.fixture
def bench(tmp_path, monkeypatch):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    emu = EmulatedRig(time_scale=25.0, seed=4)
    rig = emu.write_rig(tmp_path / "rig.toml")
    yield emu, rig, tmp_path
    emu.close()


def _until(what: str, done, rounds: int = ROUNDS):
    for _ in range(rounds):
        value = done()
        if value:
            return value
        time.sleep(ROUND_S)
    raise AssertionError(f"not within {rounds} polling rounds: {what}")


def _start_run(rig: Path, out: Path, repeats: int = 2) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"}
    argv = labflux_cmd("run", "quickstart", "--backend", "hardware", "--rig", rig, "--acquisition-s", "10",
                       "--repeats", str(repeats), "--out", out, "--quiet")
    return subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)


def _manifest(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "manifest.json").read_text())
    except (OSError, ValueError):
        return {}


def _events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "journal.jsonl").read_text().splitlines() if line.strip()]


def _driven_run(emu, rig, tmp_path, repeats: int = 2) -> tuple[subprocess.Popen, Path, int]:
    """A hardware run over the emulators once it drives the shaker, and its guardian's pid."""
    out = tmp_path / "runs"
    proc = _start_run(rig, out, repeats)

    def driven():
        assert proc.poll() is None, proc.communicate()
        dirs = list(out.glob("quickstart-*")) if out.exists() else []
        manifest = _manifest(dirs[0]) if dirs else {}
        if manifest.get("status") == "running" and manifest.get("pid") == proc.pid and emu.generator.state.output:
            return dirs[0], manifest

    try:
        run_dir, manifest = _until("the run drives the shaker", driven)
    except BaseException:
        proc.kill()
        raise
    assert isinstance(manifest.get("guardian_pid"), int), manifest
    return proc, run_dir, manifest["guardian_pid"]


def _gone(pid: int) -> bool:
    return not guardian_mod.holder_alive(pid, None)


def _guardian_records(run_dir: Path) -> list[dict]:
    return [e for e in _events(run_dir) if e["event"] == "guardian_acted"]


def test_kill_9_of_a_hardware_run_leaves_the_output_confirmed_off_by_the_guardian(bench):
    emu, rig, tmp_path = bench
    proc, run_dir, guardian_pid = _driven_run(emu, rig, tmp_path)
    assert os.getsid(guardian_pid) != os.getsid(proc.pid)  # a session of its own: a kill of the run's is not its
    proc.kill()  # kill -9: no shutdown, the generator left driven
    proc.communicate(timeout=60)
    _until("the guardian switches the output off", lambda: not emu.generator.state.output)
    _until("the guardian ends once the output is confirmed off", lambda: _gone(guardian_pid))
    (record,) = _until("the guardian's journal record", lambda: _guardian_records(run_dir))
    assert record["shaker_state"] == "off" and record["tries"] >= 1 and record["guardian_pid"] == guardian_pid
    assert f"the process {proc.pid} that drove the generator is gone" in record["cause"]
    assert "(confirmed)" in record["detail"]
    log = (run_dir / "run.log").read_text()
    assert "labflux.guardian: " in log and "confirmed by the generator (OUTP? 0)" in log
    assert _manifest(run_dir)["status"] == "running"  # the guardian claims the output, nothing of the run


def test_a_run_that_ends_with_the_output_off_ends_its_guardian_with_nothing_done(bench):
    emu, rig, tmp_path = bench
    # the guardian, not the flux: a busy machine's late balance lines (issue 34) bent one point's
    # Φ past the model band and the run stopped on the quality gate (exit 3) in a run beside four
    # busy processes; flagged, the run completes whatever load does to Φ
    rig.write_text(rig.read_text() + '\n[quality]\nafter_redos = "flag"\n')
    proc, run_dir, guardian_pid = _driven_run(emu, rig, tmp_path, repeats=1)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    _until("the guardian ends by itself", lambda: _gone(guardian_pid))
    assert not _guardian_records(run_dir) and "labflux.guardian" not in (run_dir / "run.log").read_text()
    # it had nothing to do: neither the run's pulse nor its own log is left behind
    assert not list(guardian_dir().glob(f"{proc.pid}.*"))


def test_a_generator_that_comes_back_after_the_reconnect_window_is_switched_off_by_the_guardian(bench):
    emu, rig, tmp_path = bench
    rig.write_text(rig.read_text() + "\n[recovery]\nreconnect_attempts = 2\nreconnect_window_s = 2.0\n")
    proc, run_dir, guardian_pid = _driven_run(emu, rig, tmp_path)
    emu.start_fault("generator-drop", 1e6)  # away far past the 2 rig s window, until it comes back below
    _, err = proc.communicate(timeout=120)
    # the run gave up on the generator: it could not confirm the output off, and said so
    assert proc.returncode == 3, err
    assert _manifest(run_dir)["shaker_state"] == "unknown" and "UNKNOWN" in err
    assert emu.generator.state.output  # and it still drives the amplifier
    log = run_dir / "run.log"
    _until("the guardian tries while it is away", lambda: "try 1: the output is not confirmed off" in log.read_text())
    assert emu.generator.state.output
    emu.end_fault("generator-drop")  # the port comes back, its output on
    _until("the guardian switches the returned generator off", lambda: not emu.generator.state.output)
    (record,) = _until("the guardian's journal record", lambda: _guardian_records(run_dir))
    assert record["shaker_state"] == "off" and record["tries"] > 1  # tried while it was away
    assert f"process {proc.pid} let go of the generator with its output unknown" in record["cause"]
    _until("the guardian ends", lambda: _gone(guardian_pid))
    assert _events(run_dir)[-1]["event"] == "guardian_acted"  # after the run's own end, which said unknown


def test_a_persons_stop_ends_the_guardian_and_it_never_says_off_unconfirmed(bench):
    emu, rig, tmp_path = bench
    proc, run_dir, guardian_pid = _driven_run(emu, rig, tmp_path)
    emu.start_fault("generator-drop", 1e6)  # away for good: nothing can confirm the output
    proc.kill()
    proc.communicate(timeout=60)
    log = run_dir / "run.log"
    _until("the guardian's first try fails", lambda: "try 1: the output is not confirmed off" in log.read_text())
    res = subprocess.run(labflux_cmd("stop", run_dir, "--wait-s", "2"), capture_output=True, text=True, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120, preexec_fn=sigint_default)
    assert res.returncode == 3 and "UNKNOWN" in res.stderr, res.stdout + res.stderr
    assert f"its guardian (process {guardian_pid}) stopped" in res.stdout
    _until("the guardian ends on the person's stop", lambda: _gone(guardian_pid))
    (record,) = _guardian_records(run_dir)
    assert record["shaker_state"] == "unknown" and "stopped by process" in record["detail"]
    assert "UNKNOWN" in record["detail"] and "confirmed by the generator" not in log.read_text()


# -- the watching loop, with a fake emergency off (no instrument) -------------------------------------


class _Offs:
    """A fake ``generator_off``: answers ``states`` in turn (the last one from then on)."""

    def __init__(self, *states: str, held_by: int | None = None):
        self.states, self.held_by, self.calls = list(states), held_by, []

    def __call__(self, section, **kw):
        self.calls.append(kw)
        state = self.states.pop(0) if len(self.states) > 1 else self.states[0]
        report = OffReport(state, ["output ramped down from 2 Vpp and switched off (confirmed) [fake]"
                                   if state == "off" else "the generator did not answer"])
        if self.held_by is not None and kw.get("leave_holder"):
            report.state, report.held_by = "unknown", self.held_by
        return report


def _sleeper() -> subprocess.Popen:
    return subprocess.Popen(["sleep", "600"], start_new_session=True, preexec_fn=sigint_default)


@pytest.fixture
def locks(tmp_path, monkeypatch):
    monkeypatch.setenv("LABFLUX_LOCK_DIR", str(tmp_path / "locks"))
    return tmp_path


def test_a_stale_heartbeat_of_a_live_process_is_acted_on_and_a_paused_one_is_not(locks):
    holder = _sleeper()
    try:
        path = locks / "pulse.json"
        path.write_text(json.dumps({"pid": holder.pid, "beat_s": time.time() - 100, "paused": True, "ended": False}))
        offs = _Offs("off")
        g = guardian_mod.Guardian(None, holder.pid, path, stale_s=5, poll_s=0.01, retry_s=0.01, off=offs)
        result: list[int] = []
        t = threading.Thread(target=lambda: result.append(g.watch()))
        t.start()
        _until("20 reads of the pulse", lambda: g.rounds >= 20)
        assert not offs.calls and not g.stalled  # waiting for a person: never stale
        path.write_text(json.dumps({"pid": holder.pid, "beat_s": time.time() - 100, "paused": False, "ended": False}))
        t.join(timeout=30)
        assert result == [0] and len(offs.calls) == 1 and g.stalled
    finally:
        holder.kill()
        holder.wait()


def test_a_stalled_holder_of_the_port_gets_the_off_past_its_lock_another_holder_is_left_alone(locks):
    holder = _sleeper()
    try:
        path = locks / "pulse.json"
        path.write_text(json.dumps({"pid": holder.pid, "beat_s": time.time() - 100, "ended": False}))
        offs = _Offs("off", held_by=holder.pid)
        g = guardian_mod.Guardian(None, holder.pid, path, stale_s=5, poll_s=0.01, retry_s=0.01, off=offs)
        assert g.watch() == 0 and offs.calls[-1].get("ask_holder") is False
        assert not path.exists()  # its pulse says nothing more once the guardian acted
        path.write_text(json.dumps({"pid": holder.pid, "beat_s": time.time() - 100, "ended": False}))
        other = _Offs("off", held_by=1)  # a process that is not the holder took the port: in charge now
        g = guardian_mod.Guardian(None, holder.pid, path, stale_s=5, poll_s=0.01, retry_s=0.01, off=other)
        assert g.watch() == 3 and len(other.calls) == 1
    finally:
        holder.kill()
        holder.wait()


def test_the_guardian_tries_until_the_generator_answers_and_a_reused_pid_is_not_the_holder(locks):
    holder = _sleeper()
    path = locks / "pulse.json"
    path.write_text(json.dumps({"pid": holder.pid, "beat_s": time.time(), "ended": False}))
    since = guardian_mod.process_start_ticks(holder.pid)
    assert guardian_mod.holder_alive(holder.pid, since) and not guardian_mod.holder_alive(holder.pid, since + 1)
    holder.kill()  # not reaped yet: a zombie, which is gone
    try:
        _until("a killed process is a zombie", lambda: guardian_mod._proc_stat(holder.pid)[0] == "Z")
        assert not guardian_mod.holder_alive(holder.pid, since)
        offs = _Offs("unknown", "unknown", "unknown", "off")
        g = guardian_mod.Guardian(None, holder.pid, path, since=since, poll_s=0.01, retry_s=0.01, off=offs)
        assert g.watch() == 0 and len(offs.calls) == 4
    finally:
        holder.wait()


def test_a_stop_request_ends_a_guardian_that_cannot_confirm_the_output(locks):
    path = locks / "pulse.json"
    path.write_text(json.dumps({"pid": 2**22 + 7, "beat_s": time.time(), "ended": False}))  # no such process
    offs = _Offs("unknown")
    g = guardian_mod.Guardian(None, 2**22 + 7, path, poll_s=0.01, retry_s=0.05, off=offs)
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(g.watch()))
    t.start()
    _until("the guardian has tried", lambda: len(offs.calls) >= 2)
    outcome = ask_to_stop(os.getpid(), "a person", answer_s=5, finish_s=5)
    t.join(timeout=10)
    assert result == [3] and outcome.answered and outcome.state == "unknown"


def test_two_pulses_of_one_process_are_two_files_each_with_its_guardians_log():
    a, b = pulse_path(os.getpid()), pulse_path(os.getpid())
    assert a != b and a.name.startswith(f"{os.getpid()}.") and a.name.endswith(".pulse.json")
    assert guardian_log_path(a) == a.with_name(a.name.replace(".pulse.json", ".guardian.log"))


def test_the_pulse_says_its_end_and_is_beaten_at_most_every_half_second(locks):
    now = [1000.0]
    pulse = Pulse(locks / "p.json", clock=lambda: now[0])
    # the documented fields (labflux.safety.pulse), read by a guardian of another labflux version too
    assert read_pulse(pulse.path) == {"pid": os.getpid(), "beat_s": 1000.0, "phase": "starting", "paused": False,
                                      "ended": False, "output": None}
    pulse.beat("a")
    assert read_pulse(pulse.path)["phase"] == "starting"  # within the half second: not written again
    now[0] += 0.6
    pulse.beat("b")
    assert read_pulse(pulse.path)["phase"] == "b"
    pulse.pause("operator")
    assert read_pulse(pulse.path)["paused"] is True
    pulse.beat("after")  # the end of a pause is said at once
    assert read_pulse(pulse.path)["paused"] is False
    pulse.end("maybe")  # only "off" or "unknown"
    assert read_pulse(pulse.path)["ended"] is True and read_pulse(pulse.path)["output"] == "unknown"


def test_kill_9_of_instrument_shaker_set_leaves_the_output_confirmed_off_by_its_guardian(bench):
    emu, rig, tmp_path = bench
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    hold = subprocess.Popen(labflux_cmd("instrument", "--rig", rig, "shaker", "set", "--frequency-hz", "60", "--gamma",
                                        "2", "--seconds", "86400"),
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)
    try:
        assert hold.stdout.readline().startswith("settled at f = 60 Hz")
        assert emu.generator.state.output
    finally:
        hold.kill()
        hold.communicate(timeout=60)
    _until("the guardian switches the output off", lambda: not emu.generator.state.output)
    (log,) = guardian_dir().glob(f"{hold.pid}.*.guardian.log")
    _until("the guardian's log says the generator confirmed it",
           lambda: "output off, confirmed by the generator (OUTP? 0)" in log.read_text())


def test_bench_guardian_prints_its_figure_and_refuses_bad_input_in_one_line(locks, capsys):
    from labflux.cli import main

    assert main(["bench", "guardian", "--runs", "0"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--runs must be between 1 and 50" in err
    assert main(["bench", "guardian", "--runs", "1"]) in (0, 1)  # the figure is printed; its size is no test
    out = capsys.readouterr().out
    assert "median of 1:" in out and "s to the output off" in out


def test_a_pulse_that_is_gone_while_its_holder_lives_goes_stale_from_its_last_beat(locks):
    holder = _sleeper()
    try:
        path = locks / "pulse.json"  # never written: no beat seen since the guardian started
        offs = _Offs("off")
        g = guardian_mod.Guardian(None, holder.pid, path, stale_s=0.3, poll_s=0.01, retry_s=0.01, off=offs)
        started = time.monotonic()
        assert g.watch() == 0 and g.stalled and len(offs.calls) == 1
        # stale only stale_s after the guardian started (its last beat): a lower bound, which a busy
        # machine only makes longer (a count of its 0.01 s rounds was fewer under load)
        assert time.monotonic() - started >= 0.3
    finally:
        holder.kill()
        holder.wait()


# -- what the guardian leaves in the run's folder, in process ------------------------------------
@pytest.fixture
def run_folder(locks, finished_run):
    import shutil

    run = locks / "run"
    shutil.copytree(finished_run, run)
    return run


def _last_record(run: Path) -> dict:
    return json.loads((run / "journal.jsonl").read_text().splitlines()[-1])


def _stale_pulse(path: Path, pid: int, phase: str = "acquiring") -> None:
    path.write_text(json.dumps({"pid": pid, "beat_s": time.time() - 100, "phase": phase, "ended": False}))


def test_a_guardian_that_switched_the_output_off_says_so_in_the_run_s_log_and_journal(run_folder):
    holder = _sleeper()
    try:
        path = run_folder.parent / "pulse.json"
        _stale_pulse(path, holder.pid)
        offs = _Offs("off")
        g = guardian_mod.Guardian(None, holder.pid, path, stale_s=5, run_dir=run_folder, poll_s=0.01, retry_s=0.01,
                                  off=offs)
        assert g.watch() == 0
        assert offs.calls[0]["reason"] == f"labflux guardian (process {os.getpid()})"
        record = _last_record(run_folder)
        assert record["shaker_state"] == "off" and record["tries"] == 1 and record["guardian_pid"] == os.getpid()
        assert record["cause"].startswith(f"process {holder.pid} has not beaten for ")
        assert record["cause"].endswith("(more than 5 s; last at 'acquiring')")
        log = (run_folder / "run.log").read_text().splitlines()
        assert any("ERROR   labflux.guardian: " in line and "switching the output off" in line for line in log)
        assert any("WARNING labflux.guardian: output off, confirmed by the generator (OUTP? 0) after 1 tries" in line
                   for line in log)
    finally:
        holder.kill()
        holder.wait()


def test_a_guardian_stopped_by_a_person_or_left_by_another_holder_records_unknown(run_folder):
    path = run_folder.parent / "pulse.json"
    gone = 2**22 + 7  # no such process: the guardian acts at once
    path.write_text(json.dumps({"pid": gone, "beat_s": time.time(), "ended": False}))
    offs = _Offs("unknown")
    g = guardian_mod.Guardian(None, gone, path, run_dir=run_folder, poll_s=0.01, retry_s=0.05, off=offs)
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(g.watch()))
    t.start()
    _until("the guardian has tried", lambda: len(offs.calls) >= 2)
    ask_to_stop(os.getpid(), "a person", answer_s=5, finish_s=5)
    t.join(timeout=30)
    record = _last_record(run_folder)
    assert result == [3] and record["shaker_state"] == "unknown"
    assert record["detail"].startswith(f"stopped by process {os.getpid()} (a person) before the generator confirmed")
    assert record["cause"] == f"the process {gone} that drove the generator is gone without having switched it off"
    log = (run_folder / "run.log").read_text()
    assert f"stopped by process {os.getpid()} (a person)" in log
    assert "try 1: the output is not confirmed off (the generator did not answer)" in log
    path.write_text(json.dumps({"pid": gone, "beat_s": time.time(), "ended": False}))
    other = _Offs("off", held_by=1)
    assert guardian_mod.Guardian(None, gone, path, run_dir=run_folder, poll_s=0.01, off=other).watch() == 3
    record = _last_record(run_folder)
    assert record["shaker_state"] == "unknown" and "it is in charge of the generator now" in record["detail"]
    assert "the guardian leaves it" in (run_folder / "run.log").read_text()


def test_a_guardian_whose_generator_section_is_bad_records_unknown_and_a_torn_journal_is_left_last(run_folder):
    from labflux.errors import UserError

    def bad_section():
        raise UserError("no port")

    path = run_folder.parent / "pulse.json"
    gone = 2**22 + 7
    path.write_text(json.dumps({"pid": gone, "beat_s": time.time(), "ended": False}))
    g = guardian_mod.Guardian(bad_section, gone, path, run_dir=run_folder, poll_s=0.01, off=_Offs("off"))
    assert g.watch() == 2
    record = _last_record(run_folder)
    assert record["shaker_state"] == "unknown" and record["tries"] == 0
    assert record["detail"] == "its [generator] is not one (no port): the output state is UNKNOWN; switch the amplifier off by hand"
    journal = run_folder / "journal.jsonl"
    with open(journal, "a") as f:
        f.write('{"event": "repeat_fin')  # killed as it wrote
    torn = journal.read_bytes()
    path.write_text(json.dumps({"pid": gone, "beat_s": time.time(), "ended": False}))
    assert guardian_mod.Guardian(None, gone, path, run_dir=run_folder, poll_s=0.01, off=_Offs("off")).watch() == 0
    assert journal.read_bytes() == torn  # the torn line stays last, for the resume to set aside
    assert "the journal's last line is torn (the run was killed as it wrote)" in (run_folder / "run.log").read_text()


def test_a_holder_that_said_its_end_with_the_output_off_and_lives_on_is_left_alone(locks):
    holder = _sleeper()
    try:
        path = locks / "pulse.json"
        path.write_text(json.dumps({"pid": holder.pid, "beat_s": time.time() - 100, "ended": True, "output": "off"}))
        offs = _Offs("off")
        g = guardian_mod.Guardian(None, holder.pid, path, stale_s=5, poll_s=0.01, off=offs)
        assert g.watch() == 0 and not offs.calls and not g.stalled  # a notebook that ran on: no off sent
    finally:
        holder.kill()
        holder.wait()


def test_a_guardian_started_for_this_process_ends_by_itself_when_the_end_is_said_off(locks):
    handle = guardian_mod.start_guardian({"driver": "keysight_33500b", "port": "tcp://127.0.0.1:9"})
    try:
        assert handle.pid is not None and handle in guardian_mod._STARTED
        log = guardian_log_path(handle.pulse.path)
        _until("the guardian watches", lambda: log.exists() and f"watching process {os.getpid()}" in log.read_text())
        handle.end("off")
        assert handle.process.wait(timeout=60) == 0  # a backstop: it ends once it reads the end
        assert not log.exists() and not handle.pulse.path.exists()  # nothing happened: nothing kept
    finally:
        guardian_mod.stop_guardians("the test ended", wait_s=5)


# -- what the guardian's mutation run left (docs/testing.md, "Survivors, the guardian"), in process ------
_GONE = 2**22 + 7  # no such process: a guardian watching it acts at its first round


def _pulse_of(path: Path, pid: int = _GONE, **fields) -> Path:
    path.write_text(json.dumps({"pid": pid, "beat_s": time.time(), "ended": False, **fields}))
    return path


def test_the_guardian_s_journal_record_is_synced_to_disk_before_it_goes_on(run_folder, monkeypatch):
    synced: list[tuple[int, int]] = []
    fsync = os.fsync

    def recording_fsync(fd):
        st = os.fstat(fd)
        synced.append((st.st_dev, st.st_ino))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    path = _pulse_of(run_folder.parent / "pulse.json")
    assert guardian_mod.Guardian(None, _GONE, path, run_dir=run_folder, poll_s=0.01, off=_Offs("off")).watch() == 0
    journal = os.stat(run_folder / "journal.jsonl")
    assert _last_record(run_folder)["event"] == "guardian_acted"
    assert (journal.st_dev, journal.st_ino) in synced  # the record survives a power cut once said


def test_an_end_said_off_just_before_the_holder_went_is_read_and_no_off_is_sent(locks, monkeypatch):
    path = _pulse_of(locks / "pulse.json")

    def said_its_end_and_went(pid, since):  # between the guardian's read of the pulse and its look at the process
        _pulse_of(path, ended=True, output="off")
        return False

    monkeypatch.setattr(guardian_mod, "holder_alive", said_its_end_and_went)
    offs = _Offs("off")
    g = guardian_mod.Guardian(None, _GONE, path, poll_s=0.01, off=offs)
    assert g.watch() == 0 and not offs.calls and not g.confirmed_off  # it let go with the output off: nothing to do


def _watching(handle, log: Path) -> bool:
    """The started guardian says it watches (an AssertionError with its log if it ended first)."""
    if log.exists() and f"watching process {os.getpid()}" in log.read_text():
        return True
    assert handle.process.poll() is None, f"the guardian ended ({handle.process.returncode}): {log.read_text()}"
    return False


def test_a_guardian_that_fails_as_it_starts_says_why_in_its_own_log(locks):
    handle = guardian_mod.start_guardian({"driver": "keysight-33500", "port": "tcp://127.0.0.1:9"}, stale_s=-1.0)
    try:
        assert handle.process.wait(timeout=60) == 2  # a hang guard: it ends at once
        log = guardian_log_path(handle.pulse.path).read_text()
        assert "--stale-s must be a positive number of seconds (got -1)" in log  # its stderr: not lost
    finally:
        guardian_mod.stop_guardians("the test ended", wait_s=5)


def test_the_guardian_runs_the_labflux_that_started_it_and_keeps_the_callers_pythonpath(locks, monkeypatch):
    decoy = locks / "decoy"  # an older labflux on the caller's PYTHONPATH, and a module of the caller's there
    (decoy / "labflux").mkdir(parents=True)
    (decoy / "labflux" / "__init__.py").write_text('raise ImportError("an older labflux on PYTHONPATH")\n')
    (decoy / "sitecustomize.py").write_text('import sys\nprint("the caller\'s PYTHONPATH reached it", file=sys.stderr)\n')
    monkeypatch.setenv("PYTHONPATH", str(decoy))
    monkeypatch.chdir(locks)  # not a checkout: ``python -m`` puts the working folder first on the path
    handle = guardian_mod.start_guardian({"driver": "keysight-33500", "port": "tcp://127.0.0.1:9"})
    try:
        log = guardian_log_path(handle.pulse.path)
        _until("the guardian watches", lambda: _watching(handle, log))
        assert "the caller's PYTHONPATH reached it" in log.read_text()
        handle.end("off")
        assert handle.process.wait(timeout=60) == 0
    finally:
        guardian_mod.stop_guardians("the test ended", wait_s=5)


class _HeldOffs(_Offs):
    """``_Offs`` whose second call waits until ``release`` is set (the guardian held there)."""

    def __init__(self, *states: str, **kw):
        super().__init__(*states, **kw)
        self.reached, self.release = threading.Event(), threading.Event()

    def __call__(self, section, **kw):
        if len(self.calls) == 1:
            self.reached.set()
            assert self.release.wait(60), "the test did not release the guardian"
        return super().__call__(section, **kw)


@pytest.mark.parametrize("run_log", ["none", "a folder in its place"])
def test_the_guardian_s_own_log_is_written_at_once_readable_while_it_still_runs(run_folder, monkeypatch, run_log):
    own_log = run_folder.parent / "own.guardian.log"
    run_dir = None
    if run_log != "none":  # run.log cannot be written: that is said in the guardian's own log, at once too
        (run_folder / "run.log").unlink()
        (run_folder / "run.log").mkdir()
        run_dir = run_folder
    path = _pulse_of(run_folder.parent / "pulse.json")
    offs = _HeldOffs("unknown")
    with open(own_log, "w", encoding="utf-8") as out:  # block-buffered, as the child's stdout into its log
        monkeypatch.setattr("sys.stdout", out)
        g = guardian_mod.Guardian(None, _GONE, path, run_dir=run_dir, poll_s=0.01, retry_s=0.01, off=offs)
        result: list[int] = []
        t = threading.Thread(target=lambda: result.append(g.watch()))
        t.start()
        try:
            assert offs.reached.wait(60), "the guardian never tried a second time"
            said = own_log.read_text().splitlines()  # it still runs: held in its second try
        finally:
            offs.release.set()
            ask_to_stop(os.getpid(), "a person", answer_s=5, finish_s=5)
            t.join(timeout=30)
    assert result == [3]
    assert said and f"guardian of process {_GONE}: watching process {_GONE}" in said[0], "its log is empty meanwhile"
    assert any("switching the output off over the guardian's own connection" in line for line in said)
    assert any("try 1: the output is not confirmed off" in line for line in said)
    if run_dir is not None:  # each of the two lines meant for run.log says that it could not go there
        assert sum(f"could not write {run_folder / 'run.log'}" in line for line in said) == 2
        assert said[-1].endswith("Is a directory: " + repr(str(run_folder / "run.log")))


def test_the_guardian_looks_for_a_persons_stop_at_least_every_other_round_of_its_watch(locks, monkeypatch):
    from labflux.safety import stop_request

    looks: list[int] = []
    read = stop_request._read

    def counting_read(path):
        if path.name.endswith(".request.json"):
            looks.append(1)
        return read(path)

    monkeypatch.setattr(stop_request, "_read", counting_read)
    holder = _sleeper()
    try:  # a holder waiting for a person: the guardian watches, with its own round (POLL_S)
        path = _pulse_of(locks / "pulse.json", holder.pid, paused=True)
        g = guardian_mod.Guardian(None, holder.pid, path, off=_Offs("off"))
        result: list[int] = []
        t = threading.Thread(target=lambda: result.append(g.watch()))
        t.start()
        _until("20 rounds of the watch", lambda: g.rounds >= 20, rounds=ROUNDS * 10)
        rounds, looked = g.rounds, len(looks)
        ask_to_stop(os.getpid(), "a person", answer_s=5, finish_s=5)
        t.join(timeout=30)
        assert result == [3]
        assert looked >= rounds // 2, f"{looked} looks for a stop request in {rounds} rounds"
    finally:
        holder.kill()
        holder.wait()


def test_the_unconfirmed_tries_are_said_at_the_first_and_every_thirtieth(run_folder):
    path = _pulse_of(run_folder.parent / "pulse.json")
    offs = _Offs(*["unknown"] * 61, "off")
    g = guardian_mod.Guardian(None, _GONE, path, run_dir=run_folder, poll_s=0.01, retry_s=0, off=offs)
    assert g.watch() == 0 and len(offs.calls) == 62
    log = (run_folder / "run.log").read_text()
    assert [int(n) for n in re.findall(r"try (\d+): the output is not confirmed off", log)] == [1, 30, 60]
    assert "confirmed by the generator (OUTP? 0) after 62 tries" in log


def test_stop_guardians_tells_its_guardian_why_and_the_journal_says_who_stopped_it(run_folder):
    handle = guardian_mod.start_guardian({"driver": "keysight-33500", "port": "tcp://127.0.0.1:9"},
                                         run_dir=run_folder)
    try:
        _until("the guardian watches", lambda: _watching(handle, guardian_log_path(handle.pulse.path)))
        handle.end("unknown")  # let go with the output not confirmed: the guardian acts (a port nobody answers)
        _until("the guardian's first try fails",
               lambda: "try 1: the output is not confirmed off" in (run_folder / "run.log").read_text())
    finally:
        guardian_mod.stop_guardians("the bench closed its emulators", wait_s=3)
    assert handle.process.returncode == 3
    record = _last_record(run_folder)
    assert record["event"] == "guardian_acted" and record["shaker_state"] == "unknown"
    assert record["detail"].startswith(f"stopped by process {os.getpid()} (the bench closed its emulators) before")


def test_a_process_that_took_the_gone_holders_pid_and_holds_the_port_is_left_in_charge(locks):
    other = _sleeper()  # started after the holder under its pid: its start ticks are not the holder's
    try:
        since = guardian_mod.process_start_ticks(other.pid) - 1
        path = _pulse_of(locks / "pulse.json", other.pid)
        offs = _Offs("off", held_by=other.pid)
        g = guardian_mod.Guardian(None, other.pid, path, since=since, poll_s=0.01, retry_s=0.01, off=offs)
        result: list[int] = []
        t = threading.Thread(target=lambda: result.append(g.watch()))
        t.start()
        _until("the guardian decides", lambda: result or len(offs.calls) > 5)
        g._stop.set()  # a guardian that tries again and again is ended here
        t.join(timeout=30)
        assert result == [3] and len(offs.calls) == 1  # left to it at once, never tried past its lock
    finally:
        other.kill()
        other.wait()
