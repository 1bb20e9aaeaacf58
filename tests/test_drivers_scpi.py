"""SCPI generator and digitizer drivers against their emulators on loopback sockets."""

import itertools
import math
import re
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labflux.drivers import errors as E
from labflux.drivers.digitizer import (
    DigitizerAccelerometers,
    ScpiDigitizer,
    SensorCalibration,
    decode_words,
    parse_preamble,
)
from labflux.drivers.emulators.base import TcpServer
from labflux.drivers.emulators.digitizer import DigitizerEmulator, sine_source
from labflux.drivers.emulators.generator import GeneratorEmulator
from labflux.drivers.generator import ScpiGenerator
from labflux.drivers.scpi import (
    ScpiInstrument,
    parse_block,
    parse_block_header,
    parse_error_reply,
    parse_idn,
    parse_nrf,
)
from labflux.drivers.sinefit import fit_harmonics
from labflux.drivers.transport import Transport

pytestmark = pytest.mark.timeout(120)  # a hang guard: the fuzz runs took over 10 s with other work on the cores


@pytest.fixture
def gen():
    emu = GeneratorEmulator(model="33522B")
    server = TcpServer(emu).start()
    transport = Transport(server.url, timeout_s=0.3)
    yield emu, server, ScpiGenerator(transport, channel=1)
    transport.close()
    server.close()


def test_generator_prepare_sets_sine_highz_vpp_no_offset_fixed_range_output_off(gen):
    emu, _, g = gen
    assert g.identify().model == "33522B"
    g.prepare(37.5, range_vpp=4.0)
    s = emu.state
    assert (s.function, s.load, s.offset_v, s.output, s.range_auto) == ("SIN", "INF", 0.0, False, False)
    assert s.frequency_hz == pytest.approx(37.5) and s.vpp == pytest.approx(g.min_vpp)
    # every write is followed by an error-queue read
    writes = [c for c in emu.log if not c.endswith("?")]
    follows = [emu.log[emu.log.index(w) + 1] for w in writes]
    assert all(f == "SYST:ERR?" for f in follows)


def test_generator_drive_and_readback(gen):
    emu, _, g = gen
    g.prepare(80.0, range_vpp=2.0)
    g.set_vpp(1.25)
    g.output(True)
    assert emu.state.drive_vpp == pytest.approx(1.25)
    assert g.read_output() is True
    assert g.query_number("SOUR1:FREQ?") == pytest.approx(80.0)
    assert g.query_number("SOUR1:VOLT?") == pytest.approx(1.25)


def test_generator_errors_from_the_queue_are_raised_with_code(gen):
    _, _, g = gen
    with pytest.raises(E.ScpiError) as info:
        g.write("SOUR1:FREQ 3e9")
    assert info.value.errors == [(-222, "Data out of range")]
    with pytest.raises(E.ScpiError, match="-113"):
        g.write("FROB 1")
    g.write("FREQ 100")  # the queue was read empty: the next write is clean


def test_generator_refuses_rst_with_output_on_and_out_of_range_amplitude(gen):
    emu, _, g = gen
    g.prepare(50.0, 1.0)
    g.set_vpp(0.5)
    g.output(True)
    with pytest.raises(E.UnsafeCommand):
        g.reset()
    with pytest.raises(E.UnsafeCommand):
        g.set_vpp(50.0)
    assert emu.hazards == [] and emu.state.vpp == pytest.approx(0.5)
    g.ramp_off(steps=3, step_s=0.0)
    assert not emu.state.output and emu.state.vpp == pytest.approx(g.min_vpp)
    g.reset()
    assert emu.hazards == []


def test_generator_prepare_ramps_down_a_live_output(gen):
    emu, _, g = gen
    g.write("OUTP1 ON")
    g.write("SOUR1:VOLT 3")
    start = len(emu.log)
    g.prepare(20.0, 1.0)
    assert not emu.state.output
    log = emu.log[start:]
    off = log.index("OUTP1 OFF")
    ramp = [float(c.split()[1]) for c in log[:off] if c.startswith("SOUR1:VOLT ")]
    assert len(ramp) >= 5 and ramp == sorted(ramp, reverse=True) and ramp[0] < 3.0
    assert ramp[-1] == pytest.approx(g.min_vpp)  # switched off at the bottom, not muted at 3 V


def test_33220a_without_channel_prefix_and_short_long_mnemonics():
    emu = GeneratorEmulator(model="33220A")
    with TcpServer(emu).start() as server, Transport(server.url, timeout_s=0.3) as t:
        g = ScpiGenerator(t)
        g.prepare(12.0, 1.0)
        g.write(":SOURce:FREQuency 1.5E+01")
        g.write("volt:offset 0")
        assert emu.state.frequency_hz == 15.0
        assert "FREQ 12.000000" in emu.log


def test_not_a_generator_is_wrong_instrument():
    emu = DigitizerEmulator()
    with TcpServer(emu).start() as server, Transport(server.url, timeout_s=0.3) as t:
        with pytest.raises(E.WrongInstrument):
            ScpiGenerator(t).identify()


def test_generator_silence_garbage_drop_reconnect(gen):
    emu, server, g = gen
    emu.faults.silent = True
    with pytest.raises(E.LinkTimeout):
        g.identify()
    emu.faults.silent = False
    emu.faults.garble_lines = 1
    with pytest.raises(E.LinkGarbage):
        g.identify()
    server.drop()
    time.sleep(0.05)
    with pytest.raises(E.LinkDropped):
        g.identify()
        g.identify()
    g.transport.reconnect(delay_s=0.05)
    assert g.identify().model == "33522B"


# --- digitizer -----------------------------------------------------------------------------


@pytest.fixture
def dig():
    emu = DigitizerEmulator(source=sine_source(gamma=(2.5, 2.5), frequency_hz=40.0, phase_deg=(10.0, 10.0)),
                            sensitivity_mv_per_g=(101.0, 98.5), seed=3)
    server = TcpServer(emu).start()
    transport = Transport(server.url, timeout_s=0.3)
    d = ScpiDigitizer(transport)
    acc = DigitizerAccelerometers(d, (SensorCalibration(101.0, "SN-A"), SensorCalibration(98.5, "SN-B")))
    yield emu, server, d, acc
    transport.close()
    server.close()


def test_digitizer_measures_gamma_per_sensor_sensitivity_and_phase(dig):
    emu, _, d, acc = dig
    assert d.identify().model == "EMU-DIG2"
    m = acc.measure(40.0)
    assert m.gamma_a == pytest.approx(2.5, rel=2e-3)
    assert m.gamma_b == pytest.approx(2.5, rel=2e-3)
    assert abs(m.phase_deg_b) < 0.5
    assert m.a.distortion == pytest.approx(0.01, abs=2e-3)  # the emulated 1 % 2f
    assert m.a.peak == pytest.approx(2.5 * 1.01, rel=0.02)
    assert m.a.rms == pytest.approx(2.5 / math.sqrt(2), rel=0.01)
    assert m.a.cycles >= 2 and 0 < m.a.samples <= d.points


def test_digitizer_wrong_certificate_shows_as_gamma_error(dig):
    emu, _, d, _ = dig
    acc = DigitizerAccelerometers(d, (SensorCalibration(101.0), SensorCalibration(101.0 * 1.1)))
    m = acc.measure(40.0)
    assert m.gamma_b / m.gamma_a == pytest.approx(98.5 / (101.0 * 1.1), rel=5e-3)


def test_digitizer_dead_sensor_and_lag(dig):
    emu, _, _, acc = dig
    emu.dead[1] = True
    m = acc.measure(40.0)
    assert m.gamma_b < 0.05 and m.gamma_a > 2
    emu.dead[1] = False
    emu.delay_s[1] = 15.0 / 360.0 / 40.0
    assert acc.measure(40.0).phase_deg_b == pytest.approx(-15.0, abs=0.5)


@pytest.mark.parametrize("f", [6.0, 400.0])
def test_digitizer_window_is_whole_cycles_at_the_ends_of_the_range(dig, f):
    emu, _, d, acc = dig
    emu.source = sine_source(gamma=(1.0, 1.0), frequency_hz=f)
    rate, n = acc.plan(f)
    assert rate >= 10 * f
    m = acc.measure(f)
    assert m.gamma_a == pytest.approx(1.0, rel=5e-3)
    assert m.a.cycles >= acc.cycles


def test_digitizer_scpi_error_and_corrupt_block(dig):
    emu, _, d, acc = dig
    with pytest.raises(E.ScpiError, match="-222"):
        d.write("ACQ:SRAT 1e9")
    acc.measure(40.0)
    emu.faults.garble_lines = 1  # the next reply: the preamble of channel 1
    with pytest.raises(E.DriverError):
        d.acquire()
    assert acc.measure(40.0).gamma_a == pytest.approx(2.5, rel=5e-3)  # the link recovered


def test_digitizer_silence_during_acquisition_is_timeout(dig):
    emu, _, d, acc = dig
    acc.measure(40.0)
    emu.faults.silent = True
    # it gives up (a hang is the test's timeout): a wall-clock bound here failed on a busy machine
    with pytest.raises(E.LinkTimeout):
        acc.measure(40.0)


# --- sine fit ------------------------------------------------------------------------------


def test_sine_fit_recovers_amplitude_phase_harmonics_over_whole_cycles():
    rng = np.random.default_rng(0)
    fs, f = 5000.0, 33.3
    t = np.arange(1000) / fs  # 6.66 cycles: the fit uses 6
    y = 1.7 * np.cos(2 * np.pi * f * t + 0.4) + 0.05 * np.cos(4 * np.pi * f * t) + 0.03 * np.sin(6 * np.pi * f * t) + 0.2
    fit = fit_harmonics(y + rng.normal(0, 1e-3, t.size), fs, f)
    assert fit.cycles == 6
    assert fit.amplitude == pytest.approx(1.7, rel=1e-3)
    assert math.radians(fit.phase_deg) == pytest.approx(0.4, abs=2e-3)
    assert fit.distortion == pytest.approx(math.hypot(0.05, 0.03) / 1.7, rel=0.02)
    assert fit.offset == pytest.approx(0.2, abs=1e-3)
    with pytest.raises(ValueError):
        fit_harmonics(y[:100], fs, f, min_cycles=1)


# --- parsers -------------------------------------------------------------------------------


def test_scpi_parsers_on_real_replies():
    assert parse_nrf("+1.000000000000000E+03") == 1000.0
    assert parse_nrf(" 12 ") == 12.0
    assert parse_error_reply('+0,"No error"') == (0, "No error")
    assert parse_error_reply('-222,"Data out of range"') == (-222, "Data out of range")
    assert parse_idn("Agilent Technologies,33220A,MY44012345,2.02-2.02-22-2").model == "33220A"
    assert parse_block(b"#15hello\n") == b"hello"
    assert parse_block_header(b"#210") == (4, 10)
    pre = parse_preamble("+1,+0,+3,+1,+1.0E-04,+0.0E+00,+0,+1.0E-03,+0.0E+00,+0")
    assert decode_words(np.array([1, -2, 3], dtype=">i2").tobytes(), pre) == pytest.approx([1e-3, -2e-3, 3e-3])
    for bad in ("", "1,2", "abc", "nan"):
        with pytest.raises(E.ProtocolError):
            parse_nrf(bad)
    for bad in (b"#0", b"#", b"#5123", b"x", b"#2a1", b"#15hel"):
        with pytest.raises(E.ProtocolError):
            parse_block(bad)


PREAMBLE = "+1,+0,+3,+1,+1.0E-04,+0.0E+00,+0,+1.0E-03,+0.0E+00,+0"


def _ok(fn, *a):
    try:
        fn(*a)
    except E.DriverError:
        pass


def _prefixes(s):
    return st.integers(0, len(s)).map(lambda k: s[:k])


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.text(max_size=60), _prefixes(PREAMBLE), _prefixes('-222,"Data out of range"'),
                 _prefixes("Agilent Technologies,33220A,MY1,2.0")))
def test_fuzz_scpi_text_parsers(text):
    for fn in (parse_nrf, parse_error_reply, parse_idn, parse_preamble):
        _ok(fn, text)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=40), _prefixes(b"#18abcdefgh\n"), st.binary(max_size=12).map(lambda b: b"#" + b)))
def test_fuzz_block_parsers(data):
    _ok(parse_block, data)
    _ok(parse_block_header, data)
    pre = parse_preamble(PREAMBLE)
    _ok(decode_words, data, pre)


# --- what a malformed reply gives (each error names what came, so the operator can see it) ---


def test_idn_needs_a_manufacturer_and_a_model_not_a_serial_number():
    assert parse_idn("Keysight Technologies,33522B,,4.00").serial_number == ""  # some firmware leaves it empty
    for bad in (",33522B,MY1,4.00", "Keysight Technologies,,MY1,4.00", "Keysight,33522B,MY1"):
        with pytest.raises(E.ProtocolError, match=re.escape(repr(bad))):
            parse_idn(bad)


def test_each_parser_refuses_bytes_for_text_naming_them():
    for parse in (parse_nrf, parse_error_reply, parse_idn):
        with pytest.raises(E.ProtocolError, match=r"not text: b'\+1'"):
            parse(b"+1")


def test_a_definite_block_with_nine_length_digits_or_no_line_end_is_read():
    assert parse_block_header(b"#9000000012") == (11, 12)
    assert parse_block(b"#15hello") == b"hello"
    assert parse_block(b"#15hello\r\n") == b"hello"


def test_block_errors_say_what_is_wrong_with_the_bytes():
    assert parse_block(b"#19abcdefghi") == b"abcdefghi"  # a 9 in the length
    cases = [(b"#", "not a block: b'#'"), (b"x5hello", "not a block: b'x5hello'"),
             (b"#1", "block header cut off: b'#1'"), (b"#5123", "block header cut off: b'#5123'"),
             (b"#0", "not a definite-length block header: b'#0'"),
             (b"#:1234567890", "not a definite-length block header"), (b"#1:", "bad block length digits: b':'"),
             (b"#2a1", "bad block length digits: b'a1'"),
             (b"#15hel", "block cut off: 3 of 5 bytes"), (b"#15hello!!", "bytes after the block: b'!!'")]
    for data, message in cases:
        with pytest.raises(E.ProtocolError, match=re.escape(message)):
            parse_block(data)


class _Instrument(ScpiInstrument):
    expected_models = ("DSOX", "MSOX")
    kind = "digitizer"


def _scripted(idn: str):
    from scripted_link import ScriptedLink

    return ScriptedLink(lambda command: [idn] if command.upper() == "*IDN?" else [])


def test_identify_matches_the_model_in_any_case_and_keeps_the_identity():
    link = _scripted("KEYSIGHT TECHNOLOGIES,msox3104t,MY1,07.50")
    inst = _Instrument(link)
    ident = inst.identify()
    assert ident.model == "msox3104t" and inst.identity == ident


def test_the_wrong_instrument_is_named_with_what_was_expected():
    inst = _Instrument(_scripted("Agilent Technologies,33220A,MY1,2.02"))
    with pytest.raises(E.WrongInstrument, match=r"scripted: Agilent Technologies 33220A is not a digitizer "
                                                r"\(expected a model starting DSOX/MSOX\)"):
        inst.identify()
    assert inst.identity is None
    with pytest.raises(E.WrongInstrument, match=r"scripted: not an SCPI digitizer \(not an \*IDN\? reply: 'hello'\)"):
        _Instrument(_scripted("hello")).identify()


def test_number_and_error_queue_replies_that_are_not_what_they_should_be_are_named():
    with pytest.raises(E.ProtocolError, match=re.escape("not a number: '12 V'")):
        parse_nrf("12 V")
    with pytest.raises(E.ProtocolError, match=re.escape("not a finite number: '1e999'")):
        parse_nrf("1e999")  # an overflow reply
    with pytest.raises(E.ProtocolError, match=re.escape("not a SYST:ERR? reply: 'hello'")):
        parse_error_reply("hello")
    assert parse_error_reply('-113,"Undefined header; FROB,1"') == (-113, "Undefined header; FROB,1")
    assert parse_error_reply('+0,""') == (0, "")


def test_an_error_queue_that_never_empties_is_a_protocol_error_with_the_latest_errors():
    from scripted_link import ScriptedLink

    reads = itertools.count()
    link = ScriptedLink(lambda command: [f'-{100 + next(reads)},"error"'] if command == "SYST:ERR?" else [])
    with pytest.raises(E.ProtocolError, match=re.escape(
            "scripted: error queue did not empty after 32 reads: [(-129, 'error'), (-130, 'error'), (-131, 'error')]")):
        ScpiInstrument(link).errors()
    assert link.commands == ["SYST:ERR?"] * 32


def test_a_refused_command_is_named_in_the_error(gen):
    _, _, g = gen
    with pytest.raises(E.ScpiError, match=re.escape("'SOUR1:FREQ 3e9': instrument reports -222,'Data out of range'")):
        g.write("SOUR1:FREQ 3e9")


def test_a_reply_that_came_in_time_is_read_by_a_reader_a_busy_pc_ran_late():
    # issue 35: a thread run after its deadline (a busy PC) timed out without looking at the
    # port, where the reply had been waiting; it is now read, and silence is still a timeout
    emu = GeneratorEmulator(model="33522B")
    with TcpServer(emu).start() as server, Transport(server.url, timeout_s=1.0) as link:
        link.write_line("OUTP1?")
        waited = 0
        while not _bytes_waiting(link) and waited < 2000:  # the answer is in the port (progress, not time)
            time.sleep(0.005)
            waited += 1
        assert link.read_line(timeout_s=0.0) == "0"  # its deadline already past when it reads
        with pytest.raises(E.LinkTimeout):
            link.read_line(timeout_s=0.0)


def _bytes_waiting(link) -> bool:
    import select

    ready, _, _ = select.select([link._port._socket], [], [], 0)
    return bool(ready)
