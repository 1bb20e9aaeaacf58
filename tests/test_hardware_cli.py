"""``labflux instrument ...`` and ``labflux emulate`` as a user runs them."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import sigint_default
from labflux.cli import main
from labflux.drivers.emulators.base import PtyServer, TcpServer
from labflux.drivers.emulators.generator import GeneratorEmulator
from labflux.drivers.emulators.mtsics import MtSicsEmulator

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)  # a hang guard, not a speed limit: these start labflux children and emulators


@pytest.fixture
def balance():
    emu = MtSicsEmulator(mass_source=lambda: 0.01234, seed=2)
    with PtyServer(emu).start() as server:
        yield emu, server.url


@pytest.fixture
def generator():
    emu = GeneratorEmulator(model="33522B")
    with TcpServer(emu).start() as server:
        yield emu, server.url


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_balance_read_prints_mass_and_stability(capsys, balance):
    emu, url = balance
    rc, out, err = run(capsys, "instrument", "balance", "read", "--port", url)
    assert rc == 0, err
    assert out.startswith("262.34 g stable")  # 12.34 g + the 250 g collector
    assert "MS6002S" in out


def test_balance_tare_then_read(capsys, balance):
    emu, url = balance
    assert run(capsys, "instrument", "balance", "tare", "--port", url)[0] == 0
    rc, out, _ = run(capsys, "instrument", "balance", "read", "--port", url)
    assert out.startswith("0.00 g stable")


@pytest.mark.parametrize(
    "fault,expected",
    [("overload", "overloaded"), ("underload", "underloaded"), ("silent", "no valid answer")],
)
def test_balance_read_problems_are_one_line_exit_2(capsys, balance, fault, expected):
    emu, url = balance
    if fault == "silent":
        emu.faults.silent = True
    else:
        setattr(emu, fault, True)
    rc, out, err = run(capsys, "instrument", "balance", "read", "--port", url, "--timeout-s", "0.3")
    assert rc == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0] and url in lines[0] and "Traceback" not in err


def test_balance_read_on_a_generator_says_it_is_not_a_balance(capsys, generator):
    _, url = generator
    rc, out, err = run(capsys, "instrument", "balance", "read", "--port", url, "--timeout-s", "0.3")
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "not an MT-SICS balance" in err and "33522B" in err


def test_balance_read_on_a_missing_port(capsys):
    rc, _, err = run(capsys, "instrument", "balance", "read", "--port", "/dev/does-not-exist")
    assert rc == 2 and "/dev/does-not-exist" in err and len(err.strip().splitlines()) == 1


def test_probe_says_what_answers(capsys, balance, generator):
    rc, out, _ = run(capsys, "instrument", "probe", "--port", balance[1])
    assert rc == 0 and "MT-SICS balance" in out and balance[0].serial_number in out
    rc, out, _ = run(capsys, "instrument", "probe", "--port", generator[1])
    assert rc == 0 and "SCPI instrument" in out and "33522B" in out
    generator[0].faults.silent = True
    rc, out, err = run(capsys, "instrument", "probe", "--port", generator[1], "--timeout-s", "0.2")
    assert rc == 2 and "nothing answers" in err


def test_shaker_off_ramps_a_live_output_down(capsys, generator):
    emu, url = generator
    from labflux.drivers.generator import ScpiGenerator
    from labflux.drivers.transport import Transport

    with Transport(url, timeout_s=0.3) as t:
        g = ScpiGenerator(t, channel=1)
        g.prepare(40.0, 4.0)
        g.set_vpp(2.0)
        g.output(True)
    capsys.readouterr()
    start = len(emu.log)
    rc, out, err = run(capsys, "instrument", "shaker", "off", "--port", url)
    assert rc == 0 and "switched off" in out
    assert not emu.state.output
    volts = [float(c.split()[1]) for c in emu.log[start:] if c.startswith("SOUR1:VOLT ")]
    assert len(volts) >= 5 and volts == sorted(volts, reverse=True)


def test_emulate_serves_a_rig_file_until_interrupted(tmp_path):
    rig = tmp_path / "rig.toml"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "labflux.cli", "emulate", "--rig-out", str(rig), "--time-scale", "5"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)
    try:
        deadline = time.monotonic() + 90  # a hang guard: a busy machine starts a Python child slowly
        while not rig.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert rig.exists()
        from labflux.backends.hardware_config import load_hardware_config

        cfg = load_hardware_config(rig)
        assert cfg.clock.time_scale == 5.0 and cfg.operator.mode == "emulator"
        assert main(["instrument", "balance", "read", "--port", cfg.balance.port]) == 0
        assert main(["instrument", "probe", "--port", cfg.digitizer.port]) == 0
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "Serving until Ctrl-C" in out and "Emulators stopped" in out
    assert f"Try: labflux run quickstart --backend hardware --rig {rig} --acquisition-s 10 --repeats 2" in out


# -- issue 22: line settings, broken pipes, overloads -------------------------------------------

def test_probe_on_wrong_line_settings_names_them(capsys, tmp_path):
    from labflux.drivers.emulators.base import PtyServer
    from labflux.drivers.emulators.mtsics import MtSicsEmulator
    from labflux.drivers.emulators.uart import LineSettings
    from labflux.sim.emulated_rig import EmulatedRig

    with PtyServer(MtSicsEmulator(), line=LineSettings.parse("9600,8N1,xonxoff")).start() as server:
        rc = main(["instrument", "probe", "--port", server.url, "--baudrate", "1200", "--timeout-s", "0.3"])
        _, err = capsys.readouterr()
        assert rc == 2 and len(err.strip().splitlines()) == 1
        assert "no valid answer: check the line settings (the command line has 1200 baud, 8N1, no handshake)" in err
        assert main(["instrument", "probe", "--port", server.url, "--xonxoff"]) == 0
    with EmulatedRig(balance="sbi", balance_line="9600,8N1,xonxoff") as emu:  # a menu set away from the factory's
        rig = emu.write_rig(tmp_path / "rig.toml")
        text = rig.read_text().replace("baudrate = 9600", "baudrate = 1200")
        rig.write_text(text)
        rc = main(["instrument", "--rig", str(rig), "probe"])
    _, err = capsys.readouterr()
    assert rc == 2 and "[balance]" in err and "check the line settings (the rig file has 1200 baud, 8N1, XON/XOFF)" in err


def test_balance_stream_into_a_closed_pipe_ends_without_a_traceback(tmp_path):
    import subprocess
    import sys

    from labflux.drivers.emulators.base import PtyServer
    from labflux.drivers.emulators.mtsics import MtSicsEmulator

    with PtyServer(MtSicsEmulator(rate_hz=20.0)).start() as server:
        proc = subprocess.Popen([sys.executable, "-c", "import sys; from labflux.cli import main; sys.exit(main())",
                                 "instrument", "balance", "stream", "--port", server.url, "--seconds", "30"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=sigint_default)
        first = [proc.stdout.readline() for _ in range(3)]  # `| head -3`
        proc.stdout.close()
        _, err = proc.communicate(timeout=20)
    assert first[0].startswith(b"t_s,mass_g") and b"Traceback" not in err and b"BrokenPipe" not in err, err
    assert proc.returncode == 0


def test_an_instruments_fault_reads_as_its_sentence(capsys, monkeypatch):
    from labflux.cli.instrument import balance
    from labflux.drivers.mtsics import parse_ack

    def overloaded(args):
        parse_ack("TI +", "TI")

    monkeypatch.setattr(balance, "tare_command", overloaded)
    rc = main(["instrument", "balance", "tare", "--port", "socket://127.0.0.1:9"])
    _, err = capsys.readouterr()
    assert rc == 3 and err.strip() == ("labflux: the balance is overloaded (above its capacity; it answered TI +) and "
                                       "could not tare: take load off the pan")


def test_a_sensor_fault_that_stops_the_run_says_its_message_once():
    from labflux.backends.recovery import HardwareRecovery
    from labflux.errors import SensorFault

    class Gen:
        output_state = "off"

        def read_output(self):
            return False

    class Policy:
        skip_point_on_sensor_fault = False

    outcome = HardwareRecovery(Policy(), None, Gen(), None, None)(SensorFault("sensors disagree by 12 %"))
    assert outcome.action == outcome.STOP and "sensors disagree" not in outcome.detail  # the runner puts it first


def test_emulate_refuses_bad_line_settings_in_one_line(capsys, tmp_path):
    rc = main(["emulate", "--rig-out", str(tmp_path / "rig.toml"), "--balance-line", "9600,8X1"])
    _, err = capsys.readouterr()
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "BAUD,8N1" in err
    assert not (tmp_path / "rig.toml").exists()


def test_emulated_sbi_menu_settings_go_into_the_rig_file(tmp_path):
    from labflux.backends.hardware_config import load_hardware_config
    from labflux.sim.emulated_rig import EmulatedRig

    with EmulatedRig(balance="sbi", sbi_print="auto", sbi_format=22, balance_line="9600,8N1,none") as emu:
        b = load_hardware_config(emu.write_rig(tmp_path / "rig.toml")).balance
        assert (emu.balance.print_mode, emu.balance.line_chars) == ("auto", 22)
    assert (b.autoprint, b.line_chars, b.baudrate, b.bytesize, b.rtscts, b.xonxoff) == (True, 22, 9600, 8, False, False)
def test_shaker_off_on_a_generator_that_does_not_answer_says_unknown_exit_3(capsys, generator):
    emu, url = generator
    emu.faults.silent = True
    rc, out, err = run(capsys, "instrument", "shaker", "off", "--port", url, "--timeout-s", "0.3")
    assert rc == 3 and out == ""  # not confirmed: never "off", and not a refusal (exit 2)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "did not answer" in lines[0] and "sent OUTP OFF" in lines[0]
    assert "UNKNOWN" in lines[0] and "switch the amplifier off by hand" in lines[0] and "Traceback" not in err
