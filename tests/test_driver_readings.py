"""What the SBI balance and the digitizers read, beyond their round trips: the unit an unstable
SBI line takes, characters an SBI reply may not hold, the rig file's section reaching the drivers
in SI units, every field of a preamble checked, the digitizer's least samples a cycle and its
diagnostics. (Written for the survivors of the ``readings`` mutation run, docs/testing.md.)"""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from labflux.drivers.digitizer import DRIVER as SCPI_DIGITIZER
from labflux.drivers.digitizer import DigitizerAccelerometers, SensorCalibration, parse_preamble
from labflux.drivers.errors import WrongInstrument
from labflux.drivers.sbi import DRIVER as SBI
from labflux.drivers.sbi import SbiBalance, format_reading
from labflux.drivers.scpi import ScpiParseError
from scripted_link import ScriptedLink

pytestmark = pytest.mark.timeout(30)


def test_an_unstable_sbi_line_takes_the_unit_of_the_last_stable_one():
    lines = iter([format_reading(1.5, "kg", True, 3), format_reading(1.6, "kg", False, 3),
                  format_reading(1700.0, "g", True, 2), format_reading(1800.0, "g", False, 2)])
    bal = SbiBalance(ScriptedLink(lambda command: [next(lines)] if command == "\x1bP" else []), autoprint=False)
    got = [bal.read() for _ in range(4)]
    assert [r.mass_kg for r in got] == pytest.approx([1.5, 1.6, 1.7, 1.8]) and [r.stable for r in got] == [
        True, False, True, False]


@pytest.mark.parametrize("model", ["BCE6202S\x7f", "\x7f"])
def test_an_sbi_identification_with_a_character_outside_printing_ascii_is_refused(model):
    link = ScriptedLink(lambda command: [model] if command == "\x1bx1_" else ["x"])
    with pytest.raises(WrongInstrument, match="not an SBI balance"):
        SbiBalance(link).identify()


def test_format_reading_signs_zero_plus():
    assert format_reading(0.0, "g", True, 2) == "+     0.00 g  "
    assert format_reading(-0.01, "g", False, 2) == "-     0.01    "


def test_the_rig_file_s_balance_section_reaches_the_sbi_driver_in_si_units():
    section = SimpleNamespace(rate_hz=5.0, capacity_g=6200.0, readability_g=0.01, autoprint=False,
                              stable_timeout_s=7.5, line_chars=22)
    bal = SBI.open(ScriptedLink(lambda command: []), section, None)
    assert (bal.rate_hz, bal.capacity_kg, bal.readability_kg, bal.autoprint) == (5.0, 6.2, pytest.approx(1e-5), False)
    # the print menu and line format the rig file says, told apart from what identify finds
    assert (bal.stable_timeout_s, bal.configured) == (7.5, ("manual", 22))


def test_the_rig_file_s_digitizer_section_reaches_the_scpi_digitizer():
    section = SimpleNamespace(max_sample_rate_hz=50_000.0)
    dig = SCPI_DIGITIZER.open(ScriptedLink(lambda command: []), section, SimpleNamespace(time_scale=4.0))
    assert (dig.max_sample_rate_hz, dig.time_scale) == (50_000.0, 4.0)


FIELDS = ["+1", "+2", "+100", "+3", "+1.0E-04", "-5.0E-03", "+0", "+1.0E-03", "+2.5E-01", "-7"]


def test_a_preamble_s_four_counts_are_each_its_own():
    pre = parse_preamble(",".join(FIELDS))
    assert (pre.format, pre.type, pre.points, pre.count) == (1, 2, 100, 3)
    assert (pre.x_increment_s, pre.x_origin_s, pre.y_increment_v, pre.y_origin_v, pre.y_reference) == (
        1e-4, -5e-3, 1e-3, 0.25, -7.0)


@pytest.mark.parametrize("field", range(10))
@pytest.mark.parametrize("bad", ["1.5", "-1", "0", "abc"])
def test_every_field_of_a_preamble_is_checked_and_named(field, bad):
    fields = list(FIELDS)
    fields[field] = bad
    text = ",".join(fields)
    counts, increments = (0, 1, 2, 3), (4, 7)
    valid = (field not in counts and field not in increments and bad != "abc") or (
        field in counts and field != 0 and bad == "0" and field != 2) or (field in increments and bad == "1.5")
    if valid:
        parse_preamble(text)
        return
    with pytest.raises(ScpiParseError) as info:
        parse_preamble(text)
    message = str(info.value)
    assert text[:80] in message
    if field in counts and bad in ("1.5", "-1"):
        assert f"field {field + 1} is not a count" in message


def test_the_digitizer_takes_ten_samples_a_cycle_at_least_whatever_its_rate():
    dig = SCPI_DIGITIZER.open(ScriptedLink(lambda command: []), SimpleNamespace(max_sample_rate_hz=1000.0), None)
    acc = DigitizerAccelerometers(dig, (SensorCalibration(100.0), SensorCalibration(100.0)))
    assert acc.plan(400.0) == (4000.0, 80)  # 10 a cycle over 20 ms: above the digitizer's 1 kHz
    assert acc.plan(10.0) == (640.0, 128)  # 64 a cycle where the rate allows


def test_diagnostics_give_each_sensor_s_distortion_peak_rms_and_noise():
    from labflux.drivers.emulators.base import TcpServer
    from labflux.drivers.emulators.digitizer import sine_source
    from labflux.drivers.emulators.infiniivision import InfiniiVisionEmulator
    from labflux.drivers.infiniivision import InfiniiVisionScope
    from labflux.drivers.transport import Transport

    emu = InfiniiVisionEmulator(source=sine_source(gamma=(2.0, 1.0), frequency_hz=50.0, second_harmonic=0.05))
    with TcpServer(emu).start() as server, Transport(server.url, timeout_s=0.5) as t:
        acc = DigitizerAccelerometers(InfiniiVisionScope(t), (SensorCalibration(100.0), SensorCalibration(100.0)))
        diag = acc.measure(50.0).diagnostics()
    assert set(diag) == {"a", "b"}
    for name, gamma in (("a", 2.0), ("b", 1.0)):
        assert set(diag[name]) == {"distortion", "peak_g", "rms_g", "noise_g"}
        assert diag[name]["distortion"] == pytest.approx(0.05, abs=0.01)
        assert diag[name]["rms_g"] == pytest.approx(gamma / 2 ** 0.5, rel=0.02)
        assert diag[name]["peak_g"] == pytest.approx(gamma * 1.05, rel=0.03)


def test_the_sbi_driver_keeps_its_clock_and_stream_gap():
    clock = SimpleNamespace(now=lambda: 123.5)
    bal = SbiBalance(ScriptedLink(lambda command: [format_reading(1.0, "g", True, 2)] if command == "\x1bP" else []),
                     clock=clock, autoprint=False, stream_gap_s=0.7)
    assert bal.stream_gap_s == 0.7 and bal.read().t_s == 123.5


@pytest.mark.parametrize("answer", ["ES", "ET", "EL"])
def test_an_mtsics_balance_answering_an_sbi_identification_is_named(answer):
    with pytest.raises(WrongInstrument, match=rf"it answers '{answer}' to ESC x1_ \(an MT-SICS balance\?\)"):
        SbiBalance(ScriptedLink(lambda command: [answer])).identify()


@pytest.mark.parametrize("line", ["*     1.00 g  ", "+     1.00 g\x7f ", "-     Low  g  "])
def test_sbi_lines_with_a_bad_sign_a_del_or_an_underload_and_a_unit(line):
    from labflux.drivers.sbi import SbiParseError, SbiUnderload, parse_reading

    if "Low" in line:  # the flag is the first word, whatever follows it
        with pytest.raises(SbiUnderload):
            parse_reading(line)
        return
    with pytest.raises(SbiParseError, match="non-printing" if "\x7f" in line else "sign") as info:
        parse_reading(line)
    assert repr(line) in str(info.value)


def test_the_scpi_digitizer_without_a_sped_up_clock_runs_at_real_time():
    dig = SCPI_DIGITIZER.open(ScriptedLink(lambda command: []), SimpleNamespace(max_sample_rate_hz=1e5), None)
    assert dig.time_scale == 1.0


class _Digitizer:
    """Returns what it is given as the acquisition."""

    max_sample_rate_hz = 1e5

    def __init__(self, volts, rate_hz=6400.0):
        self.volts, self.rate_hz = volts, rate_hz

    def configure(self, sample_rate_hz, points):
        pass

    def acquire(self, channels):
        from labflux.drivers.digitizer import Acquisition

        return Acquisition(self.rate_hz, 0.0, self.volts)


def test_the_accelerometers_read_gamma_and_phase_or_nothing_before_a_frequency():
    import numpy as np

    t = np.arange(128) / 6400.0
    volts = np.vstack([0.2 * np.cos(2 * np.pi * 100 * t), 0.1 * np.cos(2 * np.pi * 100 * t + 0.5)])
    clock = SimpleNamespace(now=lambda: 9.0)
    acc = DigitizerAccelerometers(_Digitizer(volts), (SensorCalibration(100.0), SensorCalibration(100.0)), clock=clock)
    from labflux.hal import VibrationReading

    assert acc.read() == VibrationReading(9.0, 0.0, 0.0, 0.0, 0.0)  # no drive frequency yet: nothing measured
    acc.frequency_hz = 100.0
    r = acc.read()
    assert (r.t_s, r.frequency_hz) == (9.0, 100.0)
    assert (r.gamma_a, r.gamma_b, r.phase_deg_b) == pytest.approx((2.0, 1.0, 28.65), rel=1e-3)


def test_a_record_too_short_to_fit_is_a_driver_error_naming_the_frequency():
    import numpy as np

    from labflux.drivers.errors import DriverError

    acc = DigitizerAccelerometers(_Digitizer(np.zeros((2, 4))), (SensorCalibration(100.0), SensorCalibration(100.0)))
    with pytest.raises(DriverError, match=r"^digitizer: cannot fit 50 Hz: "):
        acc.measure(50.0)
