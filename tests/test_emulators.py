"""The emulators themselves: coupled to one SimWorld, and robust to any bytes."""

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labflux.drivers.emulators.digitizer import DigitizerEmulator
from labflux.drivers.emulators.generator import GeneratorEmulator
from labflux.drivers.emulators.mtsics import MtSicsEmulator
from labflux.sim.emulated_rig import EmulatedRig

pytestmark = pytest.mark.timeout(120)  # a hang guard: the fuzz runs took over 10 s with other work on the cores


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=40))
def test_emulators_answer_any_bytes_without_raising(data):
    from labflux.drivers.emulators.infiniivision import InfiniiVisionEmulator
    from labflux.drivers.emulators.sbi import SbiEmulator

    for emu in (GeneratorEmulator(), DigitizerEmulator(), InfiniiVisionEmulator(),
                MtSicsEmulator(stable_timeout_s=0.0, rate_hz=1000.0), SbiEmulator(rate_hz=1000.0)):
        out = emu.handle(data)
        assert isinstance(out, bytes)
        buf = bytearray(data + b"\x1bP\r\n")  # framed as its server frames it
        assert all(isinstance(emu.handle(cmd), bytes) for cmd in emu.command_ends(buf))


def test_scpi_emulator_mnemonics_and_error_queue():
    g = GeneratorEmulator()
    g.handle(b":sour1:freq 2.5E+02;:VOLTage 1.5")
    assert g.state.frequency_hz == 250.0 and g.state.vpp == 1.5
    g.handle(b"VOLT 99")
    g.handle(b"BOGUS")
    assert g.handle(b"SYST:ERR?") == b'-222,"Data out of range"\n'
    assert g.handle(b"SYST:ERR?") == b'-113,"Undefined header"\n'
    assert g.handle(b"SYST:ERR?") == b'+0,"No error"\n'


def test_emulated_rig_couples_all_instruments_to_one_world():
    with EmulatedRig(time_scale=20.0, seed=3, digitizer="scpi") as emu:  # the generic digitizer's commands below
        w = emu.world
        # operator: fit the setup and fill the vessel; the balance then sees the flow
        emu._perform({"kind": "prepare", "setup": {"hole_diameter_m": 6.4e-3, "grain_diameter_m": 0.91e-3,
                                                   "bulk_density_kg_m3": 1500.0, "particle_density_kg_m3": 2500.0},
                      "fill_to_layers": 90})
        m0 = emu._pan_mass()
        t0 = w.t_s  # the world time that mass is of
        while emu.clock.now() - t0 < 2.0:  # 2 s of world time (a 0.1 s sleep gave less on a busy machine's held clock)
            time.sleep(0.01)
        m1 = emu._pan_mass()
        t1 = w.t_s
        assert t1 - t0 >= 1.0
        # the world's flux (Beverloo's 4.99 g/s × the repeat's 1.5 % scatter × 90 layers' +1.8 %),
        # within the grain count's 1/√N (about 1 % for 2 s): the balance sees that flow
        assert (m1 - m0) / (t1 - t0) == pytest.approx(w.mean_flux_kg_s(), rel=0.04)
        assert w.mean_flux_kg_s() == pytest.approx(4.99e-3 * 1.018, rel=0.05)
        # generator drive → plant → world Γ → digitizer samples
        emu.generator.handle(b"FREQ 50;VOLT 2;OUTP ON")
        time.sleep(0.05)
        gamma = w.gamma_at(emu.clock.now())
        assert gamma == pytest.approx(abs(emu.plant.response(50.0, 2.0)), rel=0.01) and gamma > 1
        emu.digitizer.handle(b"ACQ:SRAT 5000;ACQ:POIN 1000")
        emu.digitizer.handle(b"DIG")
        emu.digitizer.handle(b"*OPC?")
        block = emu.digitizer.handle(b"WAV:DATA?")
        volts = np.frombuffer(block[2 + int(block[1:2]):-1], dtype=">i2") * (5.0 / 32767)
        g_peak = np.abs(np.fft.rfft(volts)).max() * 2 / volts.size / 0.1
        assert g_peak == pytest.approx(gamma * emu.plant.gain_a, rel=0.03)
        emu.generator.handle(b"OUTP OFF")
        assert w.gamma_at(emu.clock.now()) == 0.0 and not w.output_on


# -- serial line settings on the balance's pty (drivers/emulators/uart.py) ----------------------

def _line_server(settings="9600,8N1,xonxoff"):
    from labflux.drivers.emulators.base import PtyServer
    from labflux.drivers.emulators.uart import LineSettings

    return PtyServer(MtSicsEmulator(), line=LineSettings.parse(settings)).start()


def _i4(url, **settings):
    from labflux.drivers.transport import SerialSettings, Transport

    with Transport(url, SerialSettings(**settings), timeout_s=0.3) as t:
        return t.query("I4")


def test_matching_line_settings_pass_and_xonxoff_alone_does_not_matter():
    with _line_server() as server:
        assert _i4(server.url, baudrate=9600, xonxoff=True) == 'I4 A "B123456789"'
        assert _i4(server.url, baudrate=9600) == 'I4 A "B123456789"'  # flow control: only when a buffer fills


def test_another_baud_rate_garbles_and_a_one_sided_handshake_passes_nothing():
    from labflux.drivers.errors import LinkError, LinkTimeout

    with _line_server() as server:
        with pytest.raises(LinkError):  # garbled bytes: a partial line, or no line end at all
            _i4(server.url, baudrate=1200, xonxoff=True)
        with pytest.raises(LinkTimeout, match="no reply within"):  # RTS/CTS on one side: silence
            _i4(server.url, baudrate=9600, rtscts=True)
        # set right again: the noise left in the balance's buffer garbles the first command (ET), as on a real one
        assert _i4(server.url, baudrate=9600, xonxoff=True) in ("ET", 'I4 A "B123456789"')
        assert _i4(server.url, baudrate=9600, xonxoff=True) == 'I4 A "B123456789"'


def test_line_settings_text_is_checked():
    from labflux.drivers.emulators.uart import LineSettings
    from labflux.errors import UserError

    assert LineSettings.parse("1200,7o1,RTSCTS") == LineSettings(1200, 7, "O", 1, "rtscts")
    assert LineSettings.parse("1200,7O1,rtscts").text() == "1200,7O1,rtscts"
    for bad in ("9600", "9601,8N1", "9600,9N1", "9600,8X1", "9600,8N1,dtr"):
        with pytest.raises(UserError, match="BAUD,8N1"):
            LineSettings.parse(bad)


def test_the_emulated_rigs_rig_file_has_the_balances_factory_line_settings(tmp_path):
    from labflux.backends.hardware_config import load_hardware_config

    for balance, expected in (("mtsics", (9600, 8, "N", 1, True, False)), ("sbi", (1200, 7, "O", 1, False, True))):
        with EmulatedRig(balance=balance) as emu:
            b = load_hardware_config(emu.write_rig(tmp_path / f"{balance}.toml")).balance
        assert (b.baudrate, b.bytesize, b.parity, b.stopbits, b.xonxoff, b.rtscts) == expected
