"""The instruments as their manuals describe them: one table of transcripts per instrument
(command bytes → reply bytes), each row a fact from the manual's examples or rules written in
our words, run against the emulator byte for byte and, where the driver reads that reply,
against the driver's parser.

Where models differ the emulator takes a model (its identification says which) and the row
says which model it is for. A reply written as ``re.compile(...)`` is a rule (a layout),
bytes are the bytes.
"""

import re

import pytest

from labflux.drivers import mtsics, sbi
from labflux.drivers.emulators.generator import GeneratorEmulator
from labflux.drivers.emulators.infiniivision import InfiniiVisionEmulator
from labflux.drivers.emulators.mtsics import MtSicsEmulator
from labflux.drivers.emulators.sbi import SbiEmulator
from labflux.drivers.errors import (
    BalanceBusy,
    MtSicsOverload,
    MtSicsSyntaxError,
    MtSicsUnderload,
    SbiBalanceError,
    SbiBusy,
    SbiOverload,
    SbiUnderload,
)
from labflux.drivers.scpi import parse_block

pytestmark = pytest.mark.timeout(30)

ESC = b"\x1b"


def exchange(dev, data: bytes) -> bytes:
    """What the emulator sends for ``data``, framed as its server frames it (``command_ends``)."""
    buf = bytearray(data)
    return b"".join(dev.handle(cmd) for cmd in dev.command_ends(buf))


def check(reply: bytes, expected) -> None:
    if isinstance(expected, re.Pattern):
        assert expected.fullmatch(reply), (reply, expected.pattern)
    else:
        assert reply == expected


# -- Mettler Toledo MT-SICS (reference manual; the emulator: an Excellence MS6002S) -----------

def mtsics_emulator(**kw):
    return MtSicsEmulator(mass_source=lambda: 0.01234, stable_timeout_s=0.2, rate_hz=100.0, **kw)


MTSICS = [
    # (what the manual says, setup, command, reply, what the driver reads from it)
    ("I1: the levels implemented and each level's version, five quoted fields", None, b"I1\r\n",
     b'I1 A "0" "2.20" "2.20" "" ""\r\n', ("levels", ["0", "2.20", "2.20", "", ""])),
    ("I2: model, capacity and unit in one quoted text", None, b"I2\r\n",
     b'I2 A "MS6002S 2200.0000 g"\r\n', ("capacity_kg", 2.2)),
    ("I3: the software version and type definition, quoted", None, b"I3\r\n",
     b'I3 A "2.10 10.28.0.493.142"\r\n', ("quoted", "2.10 10.28.0.493.142")),
    ("I4: the serial number, quoted", None, b"I4\r\n", b'I4 A "B123456789"\r\n', ("quoted", "B123456789")),
    ("I5: the software material number, quoted", None, b"I5\r\n", b'I5 A "11671158C"\r\n',
     ("quoted", "11671158C")),
    ("I0: one line per command, B while more follow, A on the last, the level first",
     None, b"I0\r\n", re.compile(rb'(I0 B [01] "[A-Z0-9@]+"\r\n)+I0 A [01] "[A-Z0-9@]+"\r\n'), None),
    ("identification commands take no parameter", None, b"I4 1\r\n", b"ES\r\n", ("error", MtSicsSyntaxError)),
    ("an unknown command is a syntax error", None, b"XYZ\r\n", b"ES\r\n", ("error", MtSicsSyntaxError)),
    ("S at rest: stable, value right-aligned in 10 characters, unit", None, b"S\r\n",
     b"S S     262.34 g\r\n", ("weight", (0.26234, True))),
    ("S above capacity: overload", "overload", b"S\r\n", b"S +\r\n", ("error", MtSicsOverload)),
    ("SI below the zero range: underload", "underload", b"SI\r\n", b"S -\r\n", ("error", MtSicsUnderload)),
    ("SI while busy", "busy", b"SI\r\n", b"S I\r\n", ("error", BalanceBusy)),
    ("@ resets and answers as I4 does", None, b"@\r\n", b'I4 A "B123456789"\r\n', None),
    ("TAC clears the tare", None, b"TAC\r\n", b"TAC A\r\n", None),
    ("TA: the tare weight", None, b"TA\r\n", b"TA A       0.00 g\r\n", None),
    ("D writes a quoted text on the display, DW gives the weight back", None, b'D "LABFLUX"\r\n', b"D A\r\n", None),
    ("DW", None, b"DW\r\n", b"DW A\r\n", None),
]


@pytest.mark.parametrize("fact,setup,command,reply,reads", MTSICS, ids=[r[0][:40] for r in MTSICS])
def test_mtsics_transcripts(fact, setup, command, reply, reads):
    emu = mtsics_emulator()
    if setup:
        setattr(emu, setup, True)
    got = exchange(emu, command)
    check(got, reply)
    if reads is None:
        return
    line = got.decode().rstrip("\r\n")
    kind, expected = reads
    ident = command.split()[0].decode()
    if kind == "error":
        with pytest.raises(expected):
            (mtsics.parse_weight if ident in ("S", "SI") else lambda t: mtsics.parse_quoted(t, ident))(line)
    elif kind == "weight":
        w = mtsics.parse_weight(line)
        assert (w.mass_kg, w.stable) == pytest.approx(expected[0]) or (round(w.mass_kg, 8), w.stable) == expected
    elif kind == "levels":
        assert mtsics.parse_quoted_all(line, "I1") == expected
    elif kind == "capacity_kg":
        assert mtsics.parse_capacity_kg(mtsics.parse_quoted(line, "I2")) == pytest.approx(expected)
    else:
        assert mtsics.parse_quoted(line, ident) == expected


def test_mtsics_i0_lists_what_the_emulator_answers_and_i1s_level_holds():
    emu = mtsics_emulator()
    listed = re.findall(rb'I0 [AB] ([01]) "([^"]+)"', exchange(emu, b"I0\r\n"))
    assert listed
    level0 = {"@", "I0", "I1", "I2", "I3", "I4", "I5", "S", "SI", "SIR", "Z", "ZI"}  # all of level 0
    assert level0 <= {name.decode() for lvl, name in listed if lvl == b"0"}
    for _, name in listed:  # nothing listed is answered "syntax error" (D needs its text)
        if name not in (b"SIR", b"D"):
            assert exchange(mtsics_emulator(), name + b"\r\n") != b"ES\r\n", name


# -- Sartorius SBI (CP/LE/Combics operating instructions; the emulator: a CP3202S) ----------------

SBI = [
    # (what the manual says, emulator settings, command, reply, what the parser makes of it)
    ("ESC P alone is a whole command (CR LF optional)", {}, ESC + b"P", b"+   262.34 g  \r\n", (0.26234, True)),
    ("ESC P with CR LF", {}, ESC + b"P\r\n", b"+   262.34 g  \r\n", (0.26234, True)),
    ("two commands back to back, nothing between them", {}, ESC + b"P" + ESC + b"P",
     b"+   262.34 g  \r\n" * 2, None),
    ("22 characters: a 6-character ID code first (N: net)", {"line_chars": 22}, ESC + b"P",
     b"N     +   262.34 g  \r\n", (0.26234, True)),
    ("overload: H alone in position 7, no sign", {"overload": True}, ESC + b"P", b"      H       \r\n", SbiOverload),
    ("underload: L alone in position 7", {"underload": True}, ESC + b"P", b"      L       \r\n", SbiUnderload),
    ("calibration/adjustment: C alone in position 7", {"busy": True}, ESC + b"P", b"      C       \r\n", SbiBusy),
    ("22 characters: special codes after the ID code Stat", {"line_chars": 22, "overload": True}, ESC + b"P",
     b"Stat        H       \r\n", SbiOverload),
    ("an error: Err and its number", {"weight_error": "3"}, ESC + b"P", b"   Err  003   \r\n", SbiBalanceError),
    ("ESC x1_: the model", {}, ESC + b"x1_", b"CP3202S\r\n", None),
    ("ESC x2_ with CR LF: the serial number", {}, ESC + b"x2_\r\n", b"0012345678\r\n", None),
    ("ESC x3_: the software version", {}, ESC + b"x3_", b"00-20-07\r\n", None),
    ("ESC x1 waits for its underscore", {}, ESC + b"x1", b"", None),
    ("ESC T tares and says nothing", {}, ESC + b"T", b"", None),
    ("an MT-SICS command is ignored", {}, b"I2\r\n", b"", None),
    ("autoprint: ESC P starts the stream, answering nothing itself", {"print_mode": "auto"}, ESC + b"P", b"", None),
]


@pytest.mark.parametrize("fact,settings,command,reply,parsed", SBI, ids=[r[0][:40] for r in SBI])
def test_sbi_transcripts(fact, settings, command, reply, parsed):
    init = {k: v for k, v in settings.items() if k in ("line_chars", "print_mode")}
    emu = SbiEmulator(mass_source=lambda: 0.01234, **init)
    for k, v in settings.items():
        if k not in init:
            setattr(emu, k, v)
    got = exchange(emu, command)
    check(got, reply)
    if parsed is None:
        return
    line = got.decode("ascii").split("\r\n")[0]
    if isinstance(parsed, type):
        with pytest.raises(parsed):
            sbi.parse_reading(line)
    else:
        r = sbi.parse_reading(line)
        assert (round(r.mass_kg, 8), r.stable) == parsed


def test_sbi_an_unstable_line_has_a_blank_unit_and_the_parser_keeps_the_last_unit():
    emu = SbiEmulator(mass_source=iter(0.01 * k for k in range(1, 100)).__next__)
    line = exchange(emu, ESC + b"P")
    assert re.fullmatch(rb"[+-] [ 0-9.]{8}    \r\n", line), line  # three blanks where the unit goes
    r = sbi.parse_reading(line.decode().rstrip("\r\n"), blank_unit="g")
    assert not r.stable and r.unit == ""


# -- Keysight 33500B (user's guide; the emulator: a two-channel 33522B) ---------------------------

GENERATOR = [
    # (what the guide says, commands before, query, reply)
    ("frequency: sign, 15 decimals, signed exponent", [], b"FREQ?\n", b"+1.000000000000000E+03\n"),
    ("the load: 50 ohm", [], b"OUTP:LOAD?\n", b"+5.000000000000000E+01\n"),
    ("a high-Z load reads as 9.9E37", [b"OUTP:LOAD INF\n"], b"OUTP:LOAD?\n", b"+9.900000000000000E+37\n"),
    ("channel 2 is its own: SOUR2:FREQ leaves channel 1", [b"SOUR2:FREQ 250\n"], b"SOUR1:FREQ?\n",
     b"+1.000000000000000E+03\n"),
    ("SOUR2:FREQ? reads channel 2", [b"SOUR2:FREQ 250\n"], b"SOUR2:FREQ?\n", b"+2.500000000000000E+02\n"),
    ("OUTP2 ON leaves channel 1 off", [b"OUTP2 ON\n"], b"OUTP1?\n", b"0\n"),
    ("OUTP2? reads channel 2", [b"OUTP2 ON\n"], b"OUTP2?\n", b"1\n"),
    ("an unprefixed command means channel 1", [b"FREQ 60\n"], b"SOUR1:FREQ?\n", b"+6.000000000000000E+01\n"),
    ("APPLy?: a quoted string, the function and three numbers", [], b"APPL?\n",
     b'"SIN +1.0000000000000E+03,+1.0000000000000E-01,+0.0000000000000E+00"\n'),
    ("VOLT:HIGH? and LOW?: offset plus and minus half the amplitude", [b"VOLT 2;VOLT:OFFS 0.5\n"], b"VOLT:HIGH?\n",
     b"+1.500000000000000E+00\n"),
    ("VOLT:LOW?", [b"VOLT 2;VOLT:OFFS 0.5\n"], b"VOLT:LOW?\n", b"-5.000000000000000E-01\n"),
    ("PHASe?", [], b"PHAS?\n", b"+0.000000000000000E+00\n"),
    ("FREQuency:MODE?", [], b"FREQ:MODE?\n", b"CW\n"),
    ("FUNCtion:RAMP:SYMMetry?", [], b"FUNC:RAMP:SYMM?\n", b"+1.000000000000000E+02\n"),
    ("FUNCtion:PULSe:WIDTh?", [], b"FUNC:PULS:WIDT?\n", b"+1.000000000000000E-04\n"),
    ("TRIGger2:SOURce?", [], b"TRIG2:SOUR?\n", b"IMM\n"),
    ("TRIGger1:SLOPe?", [], b"TRIG1:SLOP?\n", b"POS\n"),
    ("OUTPut2:POLarity?", [], b"OUTP2:POL?\n", b"NORM\n"),
    ("OUTPut:SYNC?", [], b"OUTP:SYNC?\n", b"1\n"),
    ("BURSt:STATe?", [], b"BURS:STAT?\n", b"0\n"),
    ("BURSt:MODE?", [], b"BURS:MODE?\n", b"TRIG\n"),
    ("SYSTem:VERSion?", [], b"SYST:VERS?\n", b"1999.0\n"),
    ("an unknown header sends nothing", [], b"BOGUS?\n", b""),
    ("... and queues -113", [b"BOGUS?\n"], b"SYST:ERR?\n", b'-113,"Undefined header"\n'),
    ("*ESR?: a command error sets bit 5", [b"BOGUS\n"], b"*ESR?\n", b"+32\n"),
    ("a third channel does not exist on a 33522B", [b"SOUR3:FREQ 10\n"], b"SYST:ERR?\n",
     b'-114,"Header suffix out of range"\n'),
]


@pytest.mark.parametrize("fact,before,query,reply", GENERATOR, ids=[r[0][:40] for r in GENERATOR])
def test_generator_transcripts(fact, before, query, reply):
    gen = GeneratorEmulator(model="33522B")
    for cmd in before:
        exchange(gen, cmd)
    got = exchange(gen, query)
    check(got, reply)
    if got and got[:1] in b"+-" and b"," not in got:
        assert float(got) == pytest.approx(float(reply))  # what the driver's query_number reads


def test_generator_channel_two_off_does_not_touch_the_shakers_channel():
    changes = []
    gen = GeneratorEmulator(model="33522B", on_change=changes.append)
    exchange(gen, b"FREQ 50;VOLT 1;OUTP ON\n")
    n = len(changes)
    exchange(gen, b"OUTP2 OFF;SOUR2:VOLT 0.01\n")
    assert gen.state.output and gen.state.vpp == 1.0 and len(changes) == n  # channel 1 untouched, unsignalled


# -- Keysight InfiniiVision 3000T X (programmer's guide; the emulator: a DSOX3024T) ---------------

def acquired_scope():
    from labflux.drivers.emulators.digitizer import sine_source

    scope = InfiniiVisionEmulator(source=sine_source(gamma=(1.0, 1.0), frequency_hz=1000.0), seed=1)
    for cmd in (b":TIM:SCAL 1E-3\n", b":WAV:POIN:MODE RAW\n", b":WAV:POIN 1000\n", b":DIG CHAN1,CHAN2\n",
                b":WAV:SOUR CHAN1\n"):
        exchange(scope, cmd)
    return scope


@pytest.mark.parametrize("fmt,n_bytes", [(b"BYTE", 1000), (b"WORD", 2000), (b"ASC", None)])
def test_scope_data_block_has_the_8_digit_header_in_every_format(fmt, n_bytes):
    scope = acquired_scope()
    exchange(scope, b":WAV:FORM " + fmt + b"\n")
    block = exchange(scope, b":WAV:DATA?\n")
    assert block[:2] == b"#8" and block[2:10].isdigit()
    if n_bytes is not None:
        assert block[:10] == b"#8" + b"%08d" % n_bytes  # the guide's #800001000 for 1000 bytes
    assert len(parse_block(block)) == int(block[2:10])  # the driver's block parser


SCOPE = [
    # (what the guide says, query, reply)
    ("a points mode is a valid :WAVeform:POINts argument", b":WAV:POIN RAW\n", b""),
    ("TIMebase:RANGe? is ten divisions", b":TIM:RANG?\n", b"+1.000000E-02\n"),
    ("TIMebase? the setup, HEADER;HEADER form", b":TIM?\n", re.compile(rb":TIM:MODE MAIN;.*RANG \+1\.000000E-02.*\n")),
    ("CHANnel1? the setup", b":CHAN1?\n", re.compile(rb":CHAN1:RANG [^;]+;OFFS [^;]+;COUP DC;.*\n")),
    ("ACQuire:COMPlete? defaults to 100", b":ACQ:COMP?\n", b"100\n"),
    ("single preamble fields: XINCrement?", b":WAV:XINC?\n", re.compile(rb"\+[0-9.]+E[-+]\d\d\n")),
    ("YREFerence? (signed, BYTE, unsigned default)", b":WAV:YREF?\n", re.compile(rb"\+\d+\n")),
    ("MEASure:VPP? of an acquired channel", b":MEAS:VPP? CHAN1\n", re.compile(rb"\+[0-9.]+E[-+]\d\d\n")),
    ("MEASure:FREQuency?", b":MEAS:FREQ? CHAN1\n", re.compile(rb"\+9\.9[0-9]*E\+02\n|\+1\.0[0-9]*E\+03\n")),
    ("MEASure:VRMS? with interval and type", b":MEAS:VRMS? DISP,AC,CHAN1\n", re.compile(rb"\+[0-9.]+E[-+]\d\d\n")),
    ("MEASure:VAMPlitude?", b":MEAS:VAMP? CHAN2\n", re.compile(rb"\+[0-9.]+E[-+]\d\d\n")),
    ("a channel that was not acquired: no measurement, +9.9E+37", b":MEAS:VPP? CHAN3\n", b"+9.9E+37\n"),
    ("*ESR? with nothing wrong", b"*ESR?\n", b"+0\n"),
]


@pytest.mark.parametrize("fact,query,reply", SCOPE, ids=[r[0][:40] for r in SCOPE])
def test_scope_transcripts(fact, query, reply):
    scope = acquired_scope()
    check(exchange(scope, query), reply)
    assert exchange(scope, b":SYST:ERR?\n") == b'+0,"No error"\n'


def test_scope_normal_mode_transfers_an_even_divisor_of_1000_points():
    scope = acquired_scope()
    exchange(scope, b":WAV:POIN:MODE NORM;:WAV:POIN 700\n")
    exchange(scope, b":DIG CHAN1\n")
    assert exchange(scope, b":WAV:POIN?\n") == b"500\n"
    assert exchange(scope, b":WAV:DATA?\n")[:10] == b"#800000500"


def test_scope_measured_vpp_is_the_signal_on_screen():
    scope = acquired_scope()
    exchange(scope, b":CHAN1:SCAL 0.05\n")  # 100 mV/g × 1 g: ±0.1 V on ±0.2 V of screen
    exchange(scope, b":DIG CHAN1,CHAN2\n")
    vpp = float(exchange(scope, b":MEAS:VPP? CHAN1\n"))
    assert vpp == pytest.approx(0.2, rel=0.1)


@pytest.mark.parametrize("chars", [16, 22])
def test_sbi_autoprint_starts_and_stops_on_esc_p_without_cr_lf(chars):
    """On the wire (the pty server's framing): ESC P alone starts the automatic print, ESC P
    alone stops it; every line is the format's length."""
    import os
    import select
    import time

    from labflux.drivers.emulators.base import PtyServer

    emu = SbiEmulator(mass_source=lambda: 0.01234, print_mode="auto", line_chars=chars, rate_hz=50.0)
    with PtyServer(emu).start() as server:
        fd = os.open(server.url, os.O_RDWR | os.O_NOCTTY)
        try:
            def read_for(seconds, enough=None):
                got, end = b"", time.monotonic() + seconds
                while time.monotonic() < end and not (enough and enough(got)):
                    if select.select([fd], [], [], 0.02)[0]:
                        got += os.read(fd, 4096)
                return got

            # counted in lines and in the emulator's own state, with hang guards in wall seconds
            # (a 0.3 s read for 5 lines, then 0.1 s for what was in flight, raced a busy machine)
            os.write(fd, ESC + b"P")
            lines = read_for(30.0, lambda got: got.count(b"\r\n") >= 6).split(b"\r\n")
            assert len(lines) >= 5 and all(len(x) + 2 == chars for x in lines[:-1]), lines
            os.write(fd, ESC + b"P")
            for _ in range(3000):
                if not emu._streaming:
                    break
                time.sleep(0.01)
            read_for(0.1)  # what was in flight
            assert read_for(0.2) == b"" and not emu._streaming
        finally:
            os.close(fd)


def test_scope_preamble_read_by_the_driver_agrees_with_its_single_field_queries():
    from labflux.drivers.digitizer import parse_preamble

    scope = acquired_scope()
    exchange(scope, b":WAV:FORM WORD;:WAV:UNS 0\n")  # as the driver sets it
    pre = parse_preamble(exchange(scope, b":WAV:PRE?\n").decode())
    single = {field: float(exchange(scope, f":WAV:{q}?\n".encode())) for field, q in (
        ("x_increment_s", "XINC"), ("x_origin_s", "XOR"), ("x_reference", "XREF"), ("y_increment_v", "YINC"),
        ("y_origin_v", "YOR"), ("y_reference", "YREF"), ("count", "COUN"))}
    assert {k: getattr(pre, k) for k in single} == pytest.approx(single)
    assert pre.points == 1000 and int(exchange(scope, b":WAV:POIN?\n")) == pre.points
