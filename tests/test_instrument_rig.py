"""Bring-up from the rig file: ``labflux instrument --rig RIG.toml balance|accelerometers|
shaker|probe`` against the emulated rig, as a user runs them."""

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import sigint_default
from labflux.cli import main
from labflux.sim.emulated_rig import EmulatedRig

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(60)


@pytest.fixture(params=["mtsics", "sbi"])
def emulated(request, tmp_path):
    with EmulatedRig(time_scale=10.0, seed=2, balance=request.param) as emu:
        yield emu, emu.write_rig(tmp_path / "rig.toml")


@pytest.fixture(params=["mtsics", "sbi"])
def streaming(request, tmp_path):
    """The rig above at x 2 for the stream tests: SBI's manual print is polled, one `ESC P` and its
    line a round trip, and the world's time runs on through it; at x 10 beside four busy processes
    a 15 ms wall round trip was 0.15 s of rig time (14 lines in the 2 s). At x 2 it is 0.03 s."""
    with EmulatedRig(time_scale=2.0, seed=2, balance=request.param) as emu:
        yield emu, emu.write_rig(tmp_path / "rig.toml")


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_balance_read_tare_and_stream_from_the_rig_file(capsys, streaming):
    emu, rig = streaming
    rc, out, err = run(capsys, "instrument", "--rig", rig, "balance", "read")
    assert rc == 0 and out.startswith("250.00 g"), err  # the empty collector
    rc, out, err = run(capsys, "instrument", "--rig", rig, "balance", "tare")
    assert rc == 0, err
    rc, out, err = run(capsys, "instrument", "--rig", rig, "balance", "stream", "--seconds", "2")
    assert rc == 0, err
    rows = [line.split(",") for line in out.splitlines() if line[:1].isdigit()]
    assert out.splitlines()[0] == "t_s,mass_g,stable"
    # 10 lines a second of rig time (the rig file's time_scale), each stamped on arrival, after the tare
    assert 15 <= len(rows) <= 30 and all(abs(float(m)) < 0.05 for _, m, _ in rows)
    assert float(rows[-1][0]) == pytest.approx(2.0, abs=0.3)


def test_a_balance_stream_counts_the_worlds_time_while_a_governed_world_stands_still(capsys, streaming):
    """Beside four busy processes the SBI stream above gave 14 lines in its 2 s: the command
    counted the wall clock times the scale while the governed emulated world stood still (its
    process held up). It reads the world's clock, as a run does: here the world stands still
    for 0.6 s of wall time (1.2 s at x 2) once the stream has started, and the 2 s are the world's."""
    emu, rig = streaming
    held: dict = {"weighed": 0}
    gross_kg = emu.balance.gross_kg

    def weighed() -> float:  # the pan weighed for a line: streamed (MT-SICS), or asked (SBI's ESC P)
        held["weighed"] += 1
        return gross_kg()

    def stand_still() -> float:  # a pacer: the latest rig time the world may show (it reads no clock)
        if "until_wall" not in held and held["weighed"] >= 5:
            held.update(at_rig_s=emu.clock._last_rig_s, until_wall=time.monotonic() + 0.6)
        if "until_wall" in held and time.monotonic() < held["until_wall"]:
            return held["at_rig_s"]
        return float("inf")

    emu.balance.gross_kg = weighed
    emu.clock.add_pacer(stand_still)
    rc, out, err = run(capsys, "instrument", "--rig", rig, "balance", "stream", "--seconds", "2")
    assert rc == 0, err
    rows = [line.split(",") for line in out.splitlines() if line[:1].isdigit()]
    assert "until_wall" in held and 15 <= len(rows) <= 30, out
    assert float(rows[-1][0]) == pytest.approx(2.0, abs=0.3)


def test_the_rig_files_line_settings_are_used_and_options_override_them(emulated):
    from labflux.cli.instrument.common import section

    emu, rig = emulated
    args = argparse.Namespace(
        rig=str(rig),
        port=None,
        driver=None,
        baudrate=None,
        bytesize=None,
        parity=None,
        stopbits=None,
        xonxoff=None,
        rtscts=None,
        line_end=None,
        timeout_s=None,
    )
    sec = section(args, "balance")
    line = emu.balance_line  # the emulated model's factory settings (MT-SICS: XON/XOFF; SBI: RTS/CTS)
    assert (sec.baudrate, sec.xonxoff, sec.rtscts) == (
        line.baudrate,
        line.handshake == "xonxoff",
        line.handshake == "rtscts",
    )
    assert sec.port == emu.urls["balance"] and sec.driver == emu.balance_driver
    args.timeout_s, args.port = 0.2, "/dev/ttyUSB7"
    sec = section(args, "balance")
    assert (sec.timeout_s, sec.port, sec.baudrate) == (0.2, "/dev/ttyUSB7", line.baudrate)


@pytest.mark.parametrize("where", ["before the instrument", "after it"])
def test_probe_names_every_instrument_of_the_rig_file(capsys, emulated, where):
    emu, rig = emulated
    argv = ("--rig", rig, "probe") if where == "before the instrument" else ("probe", "--rig", rig)
    rc, out, err = run(capsys, "instrument", *argv)
    assert rc == 0, err
    lines = out.splitlines()
    assert [line.split()[0] for line in lines] == ["[balance]", "[generator]", "[digitizer]"]
    assert emu.balance.model in lines[0] and "33522B" in lines[1] and "DSOX3024T" in lines[2]


def test_probe_says_which_instrument_is_not_what_the_rig_file_names(capsys, emulated, tmp_path):
    emu, rig = emulated
    swapped = tmp_path / "swapped.toml"
    text = rig.read_text().replace(emu.urls["generator"], "GEN").replace(emu.urls["digitizer"], emu.urls["generator"])
    swapped.write_text(text.replace("GEN", emu.urls["digitizer"]).replace("timeout_s = 2.0", "timeout_s = 0.3"))
    rc, out, err = run(capsys, "instrument", "--rig", swapped, "probe")
    assert rc == 2 and "[balance]" in out
    errors = err.strip().splitlines()
    assert len(errors) == 2 and "not the keysight-33500 generator" in errors[0] and "DSOX3024T" in errors[0]
    assert "not the infiniivision digitizer" in errors[1] and "33522B" in errors[1]


def test_accelerometers_read_gives_gamma_phase_and_agreement(capsys, emulated):
    emu, rig = emulated
    emu.plant.set_drive(40.0, 1.5, True)
    started_s = emu.clock.now()
    while emu.clock.now() < started_s + 3.0:  # 3 rig s for the plant (was a 0.3 s sleep: fewer on a busy machine)
        time.sleep(0.01)
    rc, out, err = run(capsys, "instrument", "--rig", rig, "accelerometers", "read", "--frequency-hz", 40)
    assert rc == 0, err
    gamma = emu.world.gamma_at(emu.clock.now())
    values = [float(out.split(f"Γ_{s} = ")[1].split()[0]) for s in "ab"]
    assert values == pytest.approx([gamma, gamma], rel=0.02) and "phase b−a" in out and "agree within" in out
    emu.plant.set_drive(40.0, 0.0, False)


def test_shaker_set_settles_holds_then_ramps_down_and_off(capsys, emulated):
    emu, rig = emulated
    rc, out, err = run(
        capsys, "instrument", "--rig", rig, "shaker", "set", "--frequency-hz", 50, "--gamma", 2, "--seconds", 2
    )
    assert rc == 0, err
    assert "settled at f = 50 Hz" in out and out.strip().endswith("ramped down and off (confirmed by the generator)")
    gammas = [float(x.split()[0]) for x in out.split("Γ_a = ")[1:]]
    assert gammas and all(g == pytest.approx(2.0, rel=0.02) for g in gammas)
    assert not emu.generator.state.output and emu.world.gamma_at(emu.clock.now()) == 0.0
    volts = [float(c.split()[1]) for c in emu.generator.log if c.startswith("SOUR1:VOLT ")]
    start = len(volts) - 1
    while start > 0 and volts[start - 1] > volts[start]:
        start -= 1
    ramp = volts[start:]  # the final run of falling levels: a ramp down from the held level, not a cut
    assert len(ramp) >= 5 and ramp[0] > 0.5 and ramp[-1] < 0.1 * ramp[0]


def test_shaker_set_over_emulators_looks_as_often_as_a_runs_settle_before_giving_up(capsys, emulated, monkeypatch):
    # issue 35: beside busy processes `shaker set` over the emulators ended "not settled" (its
    # rig-time timeout passed in a few loop updates) and ramped down before its hold; a run's
    # settle makes SERVED_CLOCK_SETTLE_UPDATES updates first, and so does shaker set now
    from labflux.backends import hardware
    from labflux.control import GammaLoop
    from labflux.hal import SERVED_CLOCK_SETTLE_UPDATES

    asked = []
    real = GammaLoop.wait_settled
    monkeypatch.setattr(
        GammaLoop, "wait_settled", lambda self, criteria: asked.append(criteria) or real(self, criteria)
    )
    # the rig clock over its port (CLOCK?), as `shaker set` in a terminal of its own reads it
    monkeypatch.setattr(hardware, "in_process_clock", lambda port: None)
    emu, rig = emulated
    rc, out, err = run(
        capsys, "instrument", "--rig", rig, "shaker", "set", "--frequency-hz", 50, "--gamma", 2, "--seconds", 1
    )
    assert rc == 0, err
    assert [c.min_updates for c in asked] == [SERVED_CLOCK_SETTLE_UPDATES] and "settled at f = 50 Hz" in out


@pytest.mark.parametrize(
    "argv,expected",
    [
        (["--frequency-hz", 3, "--gamma", 2], "outside the rig file's envelope"),
        (["--frequency-hz", 50, "--gamma", 40], "outside the rig file's envelope"),
        (["--frequency-hz", 50, "--gamma", -1], "--gamma must be a positive number"),
    ],
)
def test_shaker_set_refuses_bad_input_driving_nothing(capsys, emulated, argv, expected):
    emu, rig = emulated
    rc, out, err = run(capsys, "instrument", "--rig", rig, "shaker", "set", *argv)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and expected in err
    assert not any(c.startswith("OUTP") and c.endswith("ON") for c in emu.generator.log)


def test_shaker_set_and_accelerometers_need_the_rig_file(capsys):
    for argv in (
        ["shaker", "set", "--frequency-hz", 50, "--gamma", 2],
        ["accelerometers", "read", "--frequency-hz", 50],
    ):
        rc, out, err = run(capsys, "instrument", *argv)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "--rig RIG.toml" in err


def test_balance_read_takes_the_rig_file_after_the_action_too(capsys, emulated):
    emu, rig = emulated
    rc, out, err = run(capsys, "instrument", "balance", "read", "--rig", rig)
    assert rc == 0 and out.startswith("250.00 g"), err  # the rig file's balance: its empty collector


def test_a_command_with_neither_port_nor_rig_says_so(capsys):
    rc, out, err = run(capsys, "instrument", "balance", "read")
    assert rc == 2 and "give --port URL" in err and len(err.strip().splitlines()) == 1


@pytest.mark.timeout(90)
def test_ctrl_c_during_shaker_set_ramps_down_and_off(emulated):
    emu, rig = emulated
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "labflux.cli",
            "instrument",
            "--rig",
            str(rig),
            "shaker",
            "set",
            "--frequency-hz",
            "60",
            "--gamma",
            "3",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=sigint_default,
    )
    try:
        first = proc.stdout.readline()
        assert "settled at f = 60 Hz" in first, first + proc.stderr.read()
        assert emu.generator.state.output
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "ramped down and off (confirmed by the generator)" in out and "Traceback" not in err
    assert not emu.generator.state.output
