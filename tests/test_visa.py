"""VISA resource strings as ports: PyVISA with pyvisa-py against the emulators, on loopback
(``TCPIP0::127.0.0.1::PORT::SOCKET``) and on the pty (``ASRL/dev/pts/N::INSTR``)."""

import json
import sys
from pathlib import Path

import pytest

from labflux.cli import main
from labflux.drivers.emulators.base import PtyServer, TcpServer
from labflux.drivers.emulators.digitizer import DigitizerEmulator
from labflux.drivers.emulators.generator import GeneratorEmulator
from labflux.drivers.emulators.mtsics import MtSicsEmulator
from labflux.drivers.errors import LinkDropped, LinkGarbage, LinkTimeout
from labflux.drivers.mtsics import MtSicsBalance
from labflux.drivers.transport import Transport, is_visa_resource, open_transport
from labflux.sim.emulated_rig import EmulatedRig, visa_resource

pytestmark = pytest.mark.timeout(30)
ROOT = Path(__file__).resolve().parents[1]
QUICKSTART = str(ROOT / "protocols" / "quickstart.toml")

needs_pyvisa = pytest.mark.skipif(
    not all(__import__("importlib").util.find_spec(m) for m in ("pyvisa", "pyvisa_py")),
    reason="pyvisa and pyvisa-py not installed (pip install 'labflux[visa]')")


@pytest.mark.parametrize("port,visa", [
    ("TCPIP0::192.168.1.20::5025::SOCKET", True), ("TCPIP0::192.168.1.20::INSTR", True),
    ("TCPIP0::k-33522b::hislip0::INSTR", True), ("USB0::0x0957::0x2C07::MY52800000::INSTR", True),
    ("ASRL/dev/ttyUSB0::INSTR", True), ("ASRL3::INSTR", True), ("GPIB0::10::INSTR", True),
    ("/dev/ttyUSB0", False), ("socket://127.0.0.1:5025", False), ("COM3", False), ("loop://", False),
])
def test_resource_strings_are_recognised_by_their_form(port, visa):
    assert is_visa_resource(port) is visa
    assert (visa_resource("socket://127.0.0.1:5025") == "TCPIP0::127.0.0.1::5025::SOCKET"
            and visa_resource("/dev/pts/7") == "ASRL/dev/pts/7::INSTR")


def test_a_visa_string_without_pyvisa_says_what_to_install(capsys, monkeypatch):
    from labflux.drivers import visa

    monkeypatch.setitem(sys.modules, "pyvisa", None)  # import pyvisa now fails
    monkeypatch.setattr(visa, "_managers", {})
    rc = main(["instrument", "probe", "--port", "TCPIP0::127.0.0.1::9::SOCKET"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "pip install 'labflux[visa]'" in err[0]


@pytest.fixture
def generator():
    emu = GeneratorEmulator(model="33522B")
    with TcpServer(emu).start() as server:
        yield emu, f"TCPIP0::127.0.0.1::{server.port}::SOCKET"


@pytest.fixture
def balance():
    emu = MtSicsEmulator(mass_source=lambda: 0.01234, seed=2)
    with PtyServer(emu).start() as server:
        yield emu, f"ASRL{server.url}::INSTR"


@needs_pyvisa
def test_probe_identifies_the_generator_and_the_digitizer_through_pyvisa(capsys, generator):
    rc = main(["instrument", "probe", "--port", generator[1]])
    out = capsys.readouterr().out
    assert rc == 0 and "SCPI instrument" in out and "33522B" in out
    dig = DigitizerEmulator(source=lambda t0, n, rate: [[0.0] * n, [0.0] * n])
    with TcpServer(dig).start() as server:
        rc = main(["instrument", "probe", "--port", f"TCPIP0::127.0.0.1::{server.port}::SOCKET"])
    out = capsys.readouterr().out
    assert rc == 0 and dig.idn.split(",")[1] in out


@needs_pyvisa
def test_balance_read_over_asrl_on_the_pty(capsys, balance):
    rc = main(["instrument", "balance", "read", "--port", balance[1]])
    out = capsys.readouterr().out
    assert rc == 0 and out.startswith("262.34 g stable")


@needs_pyvisa
def test_visa_link_has_the_same_typed_errors_and_traffic_log(tmp_path, generator):
    emu, url = generator
    log = open(tmp_path / "traffic.log", "w")
    link = open_transport(url, timeout_s=0.3, traffic_log=log, name="gen")
    try:
        assert type(link).__name__ == "VisaTransport" and isinstance(link.query("*IDN?"), str)
        emu.faults.silent = True
        with pytest.raises(LinkTimeout, match="no reply within 0.3 s"):
            link.query("*IDN?")
        emu.faults.silent = False
        emu.faults.garble_lines = 1
        with pytest.raises(LinkGarbage):
            link.query("*IDN?")
    finally:
        link.close()
        log.close()
    text = (tmp_path / "traffic.log").read_text()
    assert "gen >> b'*IDN?\\r\\n'" in text and "gen << b'Agilent" in text and "gen close" in text
    # pyvisa-py reports a refused connection at the first write, not at open
    with pytest.raises(LinkDropped, match="refused"):
        with open_transport("TCPIP0::127.0.0.1::9::SOCKET", timeout_s=0.3) as dead:
            dead.query("*IDN?")


@needs_pyvisa
def test_the_same_driver_reads_the_same_balance_over_either_link(balance):
    emu, resource = balance
    pty = resource[len("ASRL"):-len("::INSTR")]
    for link in (open_transport(resource, timeout_s=0.5), Transport(pty, timeout_s=0.5)):
        with link:
            bal = MtSicsBalance(link)
            assert bal.identify().serial_number == emu.serial_number
            assert bal.read().mass_kg == pytest.approx(0.01234 + emu.container_kg, abs=3e-5)


@needs_pyvisa
def test_a_serial_line_waiting_when_a_late_reader_looks_is_read_whole(monkeypatch):
    """pyvisa-py reads a serial port a byte at a time and gives no bytes with a timeout: a
    reader a busy PC ran late, looking once past its deadline, took part of a waiting line
    within the 1 ms left and lost all of it (beside busy processes the timing gate stopped the
    VISA rehearsal: lines lost and merged). Each byte's read is made slow here, as the
    interpreter's wait makes it under load; the waiting line is read whole."""
    import os
    import pty
    import time
    import tty

    master, slave = pty.openpty()
    tty.setraw(slave)
    try:
        with open_transport(f"ASRL{os.ttyname(slave)}::INSTR", timeout_s=0.5) as link:
            link.write(b"SIR\r\n")  # opens the resource
            res = link._open_resource()
            port = res.visalib.sessions[res.session].interface
            read_byte = port.read
            monkeypatch.setattr(port, "read", lambda n=1: (time.sleep(0.001), read_byte(n))[1])
            os.write(master, b"S S      12.34 g\r\nS S      12.35 g\r\n")
            time.sleep(0.05)  # both lines in the port
            assert link.read_line(timeout_s=0.0) == "S S      12.34 g"  # the one look past the deadline
            assert link.read_line(timeout_s=1.0) == "S S      12.35 g"
    finally:
        os.close(master)
        os.close(slave)


@needs_pyvisa
@pytest.mark.timeout(90)
def test_hardware_rehearsal_with_every_port_a_visa_resource(tmp_path):
    # x 10, not 50: pyvisa-py's serial session reads a line a byte at a time, each byte a wait
    # for the interpreter, and beside six busy processes the balance's lines then came late and
    # in bursts far beyond its cadence in rig time: the timing gate stopped the run at x 50 (10
    # of 10 tries) and at x 25 (5 of 7), never at x 10 (3 of 3); a pty link passes at x 50. A
    # real balance's 100 ms period is 2 ms of wall time at x 50, 10 ms at x 10.
    with EmulatedRig(time_scale=10.0, seed=4) as emulated:
        rig_file = emulated.write_rig(tmp_path / "rig.toml", visa=True)
        text = rig_file.read_text()
        assert "socket://" not in text and text.count("::SOCKET") == 4 and "::INSTR" in text  # generator, scope, operator, clock
        rc = main(["run", QUICKSTART, "--backend", "hardware", "--rig", str(rig_file), "--out", str(tmp_path / "hw"),
                   "--acquisition-s", "4", "--repeats", "1", "--quiet"])
        assert rc == 0
        run = next((tmp_path / "hw").iterdir())
        manifest = json.loads((run / "manifest.json").read_text())
        assert manifest["status"] == "complete"
        assert manifest["rig"]["config"]["generator"]["port"].startswith("TCPIP0::")
        assert not emulated.generator.state.output
