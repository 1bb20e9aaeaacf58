"""Properties of the drivers' parsers, over generated values and formats (hypothesis):

- round trip: what a driver parses from an emulator's reply is what the emulator meant (a mass
  within half the readability, its stability, a set level, a preamble's fields, a block's volts),
  over the formats the emulators can be set to (readability, 16 or 22 characters, unstable
  lines, channel, y-reference);
- a reply that is not a valid reading raises the driver's typed error (a ``DriverError``), and
  its message carries the reply, so a person can see what the instrument said.

The ``test_drivers_fuzz`` tests (arbitrary bytes through the wire: nothing but a
``DriverError`` escapes) stay as they are; these say what the answer is.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from labflux.drivers.digitizer import decode_words, parse_preamble
from labflux.drivers.emulators.base import TcpServer
from labflux.drivers.emulators.generator import GeneratorEmulator
from labflux.drivers.emulators.mtsics import MtSicsEmulator
from labflux.drivers.emulators.sbi import SbiEmulator
from labflux.drivers.errors import DriverError
from labflux.drivers.generator import ScpiGenerator
from labflux.drivers.mtsics import MtSicsOverload, MtSicsUnderload, parse_weight
from labflux.drivers.sbi import SbiOverload, SbiUnderload, parse_reading
from labflux.drivers.scpi import ScpiParseError, parse_nrf
from labflux.drivers.transport import Transport

pytestmark = pytest.mark.timeout(120)
MANY = settings(max_examples=150, deadline=None)
SOME = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

#: readabilities a balance may have, kg (1 g down to 0.1 mg): 0 to 4 decimals in grams
READABILITY_KG = st.sampled_from([1e-3, 1e-4, 1e-5, 1e-6, 1e-7])


def _quiet_pan(emu, mass_kg: float, stable: bool) -> None:
    """The emulator's pan holding ``mass_kg`` net, no noise; ``stable`` False: every reading moves."""
    emu.mass_source = lambda: mass_kg
    emu.noise_kg = 0.0
    emu.container_kg = 0.0
    emu.zero_kg = emu.tare_kg = 0.0
    emu.stable_band_kg = 1.0 if stable else -1.0
    emu.rate_hz = 2000.0  # a presample waits one line period
    emu._last = None


def _carries(message: str, reply: str) -> bool:
    """The message quotes the reply (as sent, stripped, or as its tokens)."""
    text = reply.strip()
    return any(form in message for form in (text, repr(text)[1:-1], " ".join(text.split()), repr(reply)[1:-1]))


# -- MT-SICS ------------------------------------------------------------------------------------

@MANY
@given(mass_g=st.floats(-20.0, 2150.0), readability_kg=READABILITY_KG, stable=st.booleans())
def test_mtsics_weight_from_the_emulator_reads_back_within_half_the_readability(mass_g, readability_kg, stable):
    emu = MtSicsEmulator(capacity_kg=2.2, readability_kg=readability_kg)
    _quiet_pan(emu, mass_g * 1e-3, stable)
    line = emu.handle(b"SI").decode()
    reply = parse_weight(line)
    assert abs(reply.mass_kg - mass_g * 1e-3) <= readability_kg * (0.5 + 1e-6), line
    assert reply.stable is stable and reply.unit == "g"


@MANY
@given(mass_g=st.floats(2201.0, 1e6) | st.floats(-1e6, -23.0), readability_kg=READABILITY_KG)
def test_mtsics_over_and_underload_from_the_emulator_are_their_errors(mass_g, readability_kg):
    emu = MtSicsEmulator(capacity_kg=2.2, readability_kg=readability_kg)
    _quiet_pan(emu, mass_g * 1e-3, True)
    with pytest.raises(MtSicsOverload if mass_g > 0 else MtSicsUnderload):
        parse_weight(emu.handle(b"SI").decode())


WEIGHT_LINE = st.builds(
    lambda ident, status, sign, digits, unit, space: f"{ident} {status} {sign}{space}{digits} {unit}",
    st.sampled_from(["S", "SI"]), st.sampled_from(["S", "D"]), st.sampled_from(["", "-", "+"]),
    st.from_regex(r"\A[0-9]{1,6}(\.[0-9]{1,5})?\Z"), st.sampled_from(["g", "kg", "mg", "ct", "lb", "oz"]),
    st.sampled_from(["", " "]))


@MANY
@given(line=WEIGHT_LINE, pad=st.sampled_from(["", "  "]))
def test_mtsics_weight_lines_in_every_layout_read_their_value(line, pad):
    from labflux.drivers.mtsics import UNITS_KG

    tokens = line.split()
    value = float("".join(tokens[2:-1]))
    reply = parse_weight(pad + line + pad, ids=(tokens[0],))
    assert reply.mass_kg == pytest.approx(value * UNITS_KG[tokens[-1]], rel=1e-12, abs=0)
    assert reply.stable is (tokens[1] == "S") and reply.unit == tokens[-1]


PRINTABLE = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), min_size=1, max_size=40)


@MANY
@given(line=PRINTABLE | WEIGHT_LINE.map(lambda s: s[:-1] + "Q") | WEIGHT_LINE.map(lambda s: s.replace(".", "..", 1)))
def test_mtsics_a_line_that_is_not_a_weight_raises_a_driver_error_that_quotes_it(line):
    try:
        parse_weight(line)
    except DriverError as exc:
        if line.split() not in (["ES"], ["ET"], ["EL"]) and len(line.split()) > 2:
            assert _carries(str(exc), line), (str(exc), line)
        return
    assume(False)  # a valid weight line: the round-trip tests cover it


# -- SBI ----------------------------------------------------------------------------------------

@MANY
@given(mass_g=st.floats(-20.0, 2150.0), readability_kg=READABILITY_KG, stable=st.booleans(),
       with_id=st.booleans())
def test_sbi_reading_from_the_emulator_reads_back_within_half_the_readability(mass_g, readability_kg, stable, with_id):
    decimals = round(-math.log10(readability_kg * 1e3))
    assume(len(f"{abs(mass_g):.{decimals}f}") <= 8)  # the balance's 8-character field (a 0.1 mg balance holds 220 g)
    emu = SbiEmulator(capacity_kg=2.2, readability_kg=readability_kg, line_chars=22 if with_id else 16,
                      print_mode="manual")
    _quiet_pan(emu, mass_g * 1e-3, stable)
    line = emu.reading().decode()
    assert line.endswith("\r\n") and len(line) == (22 if with_id else 16)
    reply = parse_reading(line[:-2], blank_unit="g")
    assert abs(reply.mass_kg - mass_g * 1e-3) <= readability_kg * (0.5 + 1e-6), line
    assert reply.stable is stable and reply.unit == ("g" if stable else "")


@MANY
@given(mass_g=st.floats(2201.0, 1e6) | st.floats(-1e6, -23.0), long_flags=st.booleans(), with_id=st.booleans())
def test_sbi_over_and_underload_in_long_and_short_flags_are_their_errors(mass_g, long_flags, with_id):
    emu = SbiEmulator(capacity_kg=2.2, line_chars=22 if with_id else 16, print_mode="manual")
    _quiet_pan(emu, mass_g * 1e-3, True)
    line = emu.reading().decode()[:-2]
    code = "H" if mass_g > 0 else "L"
    ident, body = line[:-14], line[-14:]
    # as the balance prints it: the code alone in position 7, no sign; after "Stat" with ID codes
    assert (ident, body) == ("Stat  " if with_id else "", f"{'':6}{code:<8}"), line
    if long_flags:  # the word some models write in its place (docs/hardware.md), read as well
        line = ident + f"{'':6}{'High' if code == 'H' else 'Low':<8}"
    with pytest.raises(SbiOverload if mass_g > 0 else SbiUnderload):
        parse_reading(line)


@MANY
@given(line=PRINTABLE | st.from_regex(r"\A[+-] [ 0-9.]{8} [ gk]{3}\Z").map(lambda s: s[:5] + "x" + s[6:]))
def test_sbi_a_line_that_is_not_a_reading_raises_a_driver_error_that_quotes_it(line):
    try:
        parse_reading(line)
    except DriverError as exc:
        if not any(w in line for w in ("High", "Low", "Err", " H ", " L ", " C ")):
            assert _carries(str(exc), line), (str(exc), line)
        return
    assume(False)


# -- SCPI numbers, the generator ---------------------------------------------------------------

FORMATS = ["{:+.15E}", "{:.15e}", "{:g}", "{:.6f}", "{:+.3E}", "{!r}"]


@MANY
@given(value=st.floats(-1e12, 1e12, allow_nan=False), fmt=st.sampled_from(FORMATS))
def test_nrf_numbers_in_every_format_read_their_value(value, fmt):
    text = fmt.format(value)
    assume("inf" not in text and "nan" not in text)
    assert parse_nrf(text) == float(text)
    assert parse_nrf(f"  {text}\r\n") == float(text)  # white space and a line end around it


@MANY
@given(text=PRINTABLE.filter(lambda s: not s.strip().lstrip("+-").replace(".", "", 1).isdigit()))
def test_a_reply_that_is_not_a_number_raises_the_parse_error_quoting_it(text):
    try:
        value = float(text)
    except ValueError:
        value = None
    assume(value is None or not math.isfinite(value) or "_" in text or "x" in text.lower())
    with pytest.raises(ScpiParseError) as info:
        parse_nrf(text)
    assert repr(text) in str(info.value)


@pytest.fixture(scope="module")
def generator():
    emu = GeneratorEmulator(model="33522B")
    with TcpServer(emu).start() as server, Transport(server.url, timeout_s=0.5) as t:
        yield emu, t


@SOME
@given(vpp=st.floats(0.001, 10.0), frequency_hz=st.floats(1.0, 1e6), channel=st.sampled_from([None, 1, 2]),
       output=st.booleans())
def test_the_generator_reads_back_what_the_emulator_holds(generator, vpp, frequency_hz, channel, output):
    emu, t = generator
    ch = (channel or 1) - 1  # no prefix: channel 1
    emu.channels[ch] = replace(emu.channels[ch], vpp=vpp, frequency_hz=frequency_hz, output=output)
    gen = ScpiGenerator(t, channel=channel)
    assert gen.read_vpp() == pytest.approx(vpp, rel=1e-14)
    assert gen.query_number(gen._src("FREQ?")) == pytest.approx(frequency_hz, rel=1e-14)
    assert gen.read_output() is output and gen.output_state == ("on" if output else "off")


# -- the digitizer's preamble and block ----------------------------------------------------------

@MANY
@given(points=st.integers(1, 10_000_000), x_increment_s=st.floats(1e-10, 1.0), x_origin_s=st.floats(-10.0, 10.0),
       y_increment_v=st.floats(1e-9, 1.0), y_origin_v=st.floats(-40.0, 40.0),
       y_reference=st.integers(-32768, 65535), fmt=st.sampled_from(["{:+.6E}", "{:+.9E}", "{!r}"]))
def test_a_preamble_reads_back_every_field(points, x_increment_s, x_origin_s, y_increment_v, y_origin_v, y_reference, fmt):
    f = fmt.format
    text = f"+1,+0,+{points},+1,{f(x_increment_s)},{f(x_origin_s)},+0,{f(y_increment_v)},{f(y_origin_v)},{y_reference:+d}\n"
    pre = parse_preamble(text)
    assert (pre.format, pre.points, pre.count) == (1, points, 1)
    for got, sent in [(pre.x_increment_s, x_increment_s), (pre.x_origin_s, x_origin_s),
                      (pre.y_increment_v, y_increment_v), (pre.y_origin_v, y_origin_v)]:
        assert got == float(f(sent))
    assert pre.y_reference == y_reference


@MANY
@given(codes=st.lists(st.integers(-32768, 32767), min_size=1, max_size=64), y_increment_v=st.floats(1e-6, 1e-2),
       y_origin_v=st.floats(-5.0, 5.0), y_reference=st.integers(-20000, 20000))
def test_a_block_decodes_to_the_volts_the_codes_mean(codes, y_increment_v, y_origin_v, y_reference):
    pre = parse_preamble(f"+1,+0,+{len(codes)},+1,+1.0E-04,+0.0E+00,+0,{y_increment_v!r},{y_origin_v!r},{y_reference:+d}")
    volts = decode_words(np.array(codes, dtype=">i2").tobytes(), pre)
    expected = [(c - y_reference) * y_increment_v + y_origin_v for c in codes]
    assert volts == pytest.approx(expected, rel=1e-12, abs=1e-12)


PREAMBLE_FIELDS = ["+1", "+0", "+100", "+1", "+1.0E-04", "+0.0E+00", "+0", "+1.0E-03", "+0.0E+00", "+0"]


@MANY
@given(field=st.integers(0, 9), bad=st.sampled_from(["", "abc", "1.2.3", "nan", "inf", "0x10", "--1", "1e", "1.5", "-1"]),
       drop=st.booleans())
def test_a_preamble_that_is_not_one_raises_the_parse_error_quoting_it(field, bad, drop):
    fields = list(PREAMBLE_FIELDS)
    if drop:
        del fields[field]
    else:
        fields[field] = bad
    text = ",".join(fields)
    assume(text != ",".join(PREAMBLE_FIELDS) and not (field >= 4 and bad in ("1.5", "-1")))  # still a preamble
    with pytest.raises(ScpiParseError) as info:
        parse_preamble(text)
    assert text in str(info.value)
