"""The generator's safety conversations, byte for byte: what the driver sends and what a Keysight
33500B (and a 33220A) answers, in order, each list to be read against the manual
(reference/instruments.md and the 33500 series SCPI reference):

- every setting is followed by ``SYST:ERR?`` until it answers ``+0,"No error"``;
- ``OUTPut[1|2][:STATe] ON|OFF`` and ``OUTPut[1|2]?`` (``1``/``0``); ``OUTPut[1|2]:LOAD INF``;
  ``[SOURce[1|2]:]FUNCtion SIN``, ``...VOLTage:UNIT VPP``, ``...VOLTage:OFFSet 0``,
  ``...FREQuency``, ``...VOLTage``, ``...VOLTage?`` (NR3), ``...VOLTage:RANGe:AUTO OFF``;
- never ``*RST`` with the output on, never ``APPLy`` (it switches the output on);
- "off" only once ``OUTP?`` answered 0.

A text command below is that text and CR LF (the rig file's default line end); a reply is that
text and LF, as the instrument ends its replies (``expected_protocol``).
"""

from __future__ import annotations

import threading

import pytest

from expected_protocol import ExpectedProtocol
from labflux.backends.hardware_config import GeneratorConfig
from labflux.drivers import registry
from labflux.drivers.errors import DriverError, LinkTimeout, ScpiError, UnsafeCommand, WrongInstrument
from labflux.safety import emergency

pytestmark = pytest.mark.timeout(30)

IDN_33522B = "Agilent Technologies,33522B,MY52300000,3.03-1.19-2.00-52-00"
IDN_33220A = "Agilent Technologies,33220A,MY44012345,2.07-2.06-22-2"
NO_ERROR = '+0,"No error"'


def written(command: str) -> list[tuple[str, str | None]]:
    """A setting: the command (no reply), then the error queue read until it is empty."""
    return [(command, None), ("SYST:ERR?", NO_ERROR)]


def open_generator(link, **fields):
    """The driver as a rig file opens it: by name through the registry, with its section
    (channel 1 of a 33500B, 0.01-5 Vpp, unless ``fields`` say otherwise)."""
    section = GeneratorConfig(port=link.url, **fields)
    return registry.get("generator", section.driver).open(link, section, None)


def test_every_built_in_generator_driver_has_its_conversations_here():
    # a new built-in generator driver needs its own conversations in this file
    assert sorted(registry.BUILTIN["generator"]) == ["keysight-33500"]


# -- identify and open ---------------------------------------------------------------------------


def test_identify_is_one_idn_query():
    with ExpectedProtocol([("*IDN?", IDN_33522B)]) as link:
        gen = open_generator(link)
        ident = gen.identify()
    assert (ident.manufacturer, ident.model, ident.serial_number) == ("Agilent Technologies", "33522B", "MY52300000")


def test_an_instrument_that_is_not_a_33_generator_is_refused_after_idn_alone():
    with ExpectedProtocol([("*IDN?", "KEYSIGHT TECHNOLOGIES,DSOX3024T,MY12345678,07.50")]) as link:
        gen = open_generator(link)
        with pytest.raises(WrongInstrument, match="DSOX3024T is not a signal generator"):
            gen.identify()


def test_opening_for_a_run_identifies_then_asks_the_output_and_leaves_an_off_output_alone():
    # build_hardware_rig: identify, then ramp_off_if_on (left driven by an earlier session?)
    with ExpectedProtocol([
        ("*IDN?", IDN_33522B),
        ("OUTP1?", "0"),
    ]) as link:
        gen = open_generator(link)
        gen.identify()
        assert gen.ramp_off_if_on() is None
    assert gen.output_state == "off"


# -- prepare for a run ---------------------------------------------------------------------------


PREPARE_33522B_CH1 = [
    ("OUTP1?", "0"),  # off already: nothing to ramp
    *written("*CLS"),
    *written("OUTP1:LOAD INF"),  # the amplifier's input is high impedance
    *written("SOUR1:FUNC SIN"),
    *written("SOUR1:VOLT:UNIT VPP"),
    *written("SOUR1:VOLT:OFFS 0"),
    *written("SOUR1:FREQ 37.500000"),
    *written("SOUR1:VOLT 5"),  # the largest amplitude of the run, so that ...
    *written("SOUR1:VOLT:RANG:AUTO OFF"),  # ... the range held now covers it: no relay under the loop
    *written("SOUR1:VOLT 0.01"),  # then the least amplitude, output still off
]


def test_prepare_on_a_33522b_channel_1_with_the_output_off():
    with ExpectedProtocol(PREPARE_33522B_CH1) as link:
        gen = open_generator(link)
        gen.prepare(37.5, range_vpp=5.0)
    assert gen.output_state == "off" and gen.vpp == 0.01 and gen.frequency_hz == 37.5


def test_prepare_on_channel_2_of_a_33522b_prefixes_every_command_with_2():
    with ExpectedProtocol([
        ("OUTP2?", "0"),
        *written("*CLS"),
        *written("OUTP2:LOAD INF"),
        *written("SOUR2:FUNC SIN"),
        *written("SOUR2:VOLT:UNIT VPP"),
        *written("SOUR2:VOLT:OFFS 0"),
        *written("SOUR2:FREQ 120.000000"),
        *written("SOUR2:VOLT 2"),
        *written("SOUR2:VOLT:RANG:AUTO OFF"),
        *written("SOUR2:VOLT 0.05"),
    ]) as link:
        gen = open_generator(link, channel=2, min_vpp=0.05, max_vpp=2.0)
        gen.prepare(120.0, range_vpp=2.0)


def test_prepare_on_a_33220a_has_no_channel_suffixes():
    with ExpectedProtocol([
        ("*IDN?", IDN_33220A),
        ("OUTP?", "0"),
        *written("*CLS"),
        *written("OUTP:LOAD INF"),
        *written("FUNC SIN"),
        *written("VOLT:UNIT VPP"),
        *written("VOLT:OFFS 0"),
        *written("FREQ 12.000000"),
        *written("VOLT 1"),
        *written("VOLT:RANG:AUTO OFF"),
        *written("VOLT 0.02"),
    ]) as link:
        gen = open_generator(link, channel=0, min_vpp=0.02)
        gen.identify()
        gen.prepare(12.0, range_vpp=1.0)


def test_prepare_asks_for_the_range_no_higher_than_the_rig_files_max_vpp():
    with ExpectedProtocol(PREPARE_33522B_CH1) as link:
        gen = open_generator(link)  # max_vpp 5
        gen.prepare(37.5, range_vpp=8.0)


def test_prepare_stops_at_the_first_error_the_queue_reports():
    with ExpectedProtocol([
        ("OUTP1?", "0"),
        *written("*CLS"),
        *written("OUTP1:LOAD INF"),
        *written("SOUR1:FUNC SIN"),
        *written("SOUR1:VOLT:UNIT VPP"),
        *written("SOUR1:VOLT:OFFS 0"),
        ("SOUR1:FREQ 37.500000", None),
        ("SYST:ERR?", '-222,"Data out of range"'),
        ("SYST:ERR?", NO_ERROR),  # read on until the queue is empty, then raised
    ]) as link:
        gen = open_generator(link)
        with pytest.raises(ScpiError, match="-222"):
            gen.prepare(37.5, range_vpp=5.0)


# -- setting a drive -----------------------------------------------------------------------------


def test_setting_a_drive_is_an_amplitude_then_output_on_each_checked_in_the_error_queue():
    with ExpectedProtocol([
        *written("SOUR1:VOLT 1.25"),
        *written("OUTP1 ON"),
    ]) as link:
        gen = open_generator(link)
        gen.set_vpp(1.25)
        gen.output(True)
    assert gen.output_state == "on" and gen.vpp == 1.25


def test_an_amplitude_above_the_rig_files_max_vpp_is_never_sent():
    with ExpectedProtocol([]) as link:
        gen = open_generator(link)  # max_vpp 5
        with pytest.raises(UnsafeCommand, match="outside 0.01-5 Vpp"):
            gen.set_vpp(5.5)
        with pytest.raises(UnsafeCommand):
            gen.set_vpp(0.001)


def test_an_output_on_the_generator_refuses_is_raised_and_not_counted_as_off():
    with ExpectedProtocol([
        ("OUTP1 ON", None),
        ("SYST:ERR?", '-221,"Settings conflict"'),
        ("SYST:ERR?", NO_ERROR),
    ]) as link:
        gen = open_generator(link)
        with pytest.raises(ScpiError, match="-221"):
            gen.output(True)
    assert gen.output_state == "unknown" and gen.output_on


# -- the ramp down -------------------------------------------------------------------------------


RAMP_FROM_1_VPP = [
    *written("SOUR1:VOLT 0.9"),
    *written("SOUR1:VOLT 0.8"),
    *written("SOUR1:VOLT 0.7"),
    *written("SOUR1:VOLT 0.6"),
    *written("SOUR1:VOLT 0.5"),
    *written("SOUR1:VOLT 0.4"),
    *written("SOUR1:VOLT 0.3"),
    *written("SOUR1:VOLT 0.2"),
    *written("SOUR1:VOLT 0.1"),
    *written("SOUR1:VOLT 0.01"),  # the least amplitude: switched off there, never at full level
    *written("OUTP1 OFF"),
    ("OUTP1?", "0"),  # confirmed
]


def test_the_ramp_down_from_1_vpp_is_ten_steps_then_off_and_its_confirmation():
    with ExpectedProtocol([*written("SOUR1:VOLT 1"), *RAMP_FROM_1_VPP]) as link:
        gen = open_generator(link)
        gen.set_vpp(1.0)
        gen.ramp_off(step_s=0.0)
    assert gen.output_state == "off" and gen.vpp == 0.01


def test_a_live_output_found_is_read_back_and_ramped_down_from_where_it_is():
    with ExpectedProtocol([
        ("OUTP1?", "1"),
        ("SOUR1:VOLT?", "+1.000000000000000E+00"),
        *RAMP_FROM_1_VPP,
    ]) as link:
        gen = open_generator(link)
        assert gen.ramp_off_if_on() == 1.0
    assert gen.output_state == "off"


def test_prepare_ramps_a_live_output_down_before_it_changes_anything():
    with ExpectedProtocol([
        ("OUTP1?", "1"),
        ("SOUR1:VOLT?", "+1.000000000000000E+00"),
        *RAMP_FROM_1_VPP,
        *PREPARE_33522B_CH1[1:],  # then the same as from off, after the OUTP1? already asked
    ]) as link:
        gen = open_generator(link)
        gen.prepare(37.5, range_vpp=5.0)


def test_a_live_output_below_the_least_amplitude_is_switched_off_without_steps_up():
    with ExpectedProtocol([
        ("OUTP1?", "1"),
        ("SOUR1:VOLT?", "+5.000000000000000E-03"),
        *written("OUTP1 OFF"),
        ("OUTP1?", "0"),
    ]) as link:
        gen = open_generator(link)
        assert gen.ramp_off_if_on() == 0.005


def test_ramp_off_if_on_when_already_off_is_one_query():
    with ExpectedProtocol([("OUTP1?", "0")]) as link:
        gen = open_generator(link)
        assert gen.ramp_off_if_on() is None
    assert gen.output_state == "off"


# -- output off and its confirmation -------------------------------------------------------------


def test_output_off_answered_0_is_confirmed_off():
    with ExpectedProtocol([*written("OUTP1 OFF"), ("OUTP1?", "0")]) as link:
        gen = open_generator(link)
        gen.output(False)
    assert gen.output_state == "off" and not gen.output_on


def test_output_off_answered_1_is_not_off_and_says_so():
    with ExpectedProtocol([*written("OUTP1 OFF"), ("OUTP1?", "1")]) as link:
        gen = open_generator(link)
        with pytest.raises(DriverError, match=r"output still on after OUTP1 OFF \(OUTP\? says on\)"):
            gen.output(False)
    assert gen.output_state == "on" and gen.output_on


def test_output_off_unanswered_is_unknown_never_off():
    with ExpectedProtocol([*written("OUTP1 OFF"), ("OUTP1?", None)]) as link:
        gen = open_generator(link)
        with pytest.raises(LinkTimeout):
            gen.output(False)
    assert gen.output_state == "unknown" and gen.output_on


def test_output_off_with_an_error_queued_is_unknown_and_not_asked_further():
    with ExpectedProtocol([
        ("OUTP1 OFF", None),
        ("SYST:ERR?", '-350,"Queue overflow"'),
        ("SYST:ERR?", NO_ERROR),
    ]) as link:
        gen = open_generator(link)
        with pytest.raises(ScpiError, match="-350"):
            gen.output(False)
    assert gen.output_state == "unknown"


def test_the_exact_bytes_of_off_and_its_confirmation():
    with ExpectedProtocol([
        (b"OUTP1 OFF\r\n", None),
        (b"SYST:ERR?\r\n", b'+0,"No error"\n'),
        (b"OUTP1?\r\n", b"0\n"),
    ]) as link:
        open_generator(link).output(False)


@pytest.mark.parametrize("reply, state", [("0", "off"), ("1", "on"), (None, "unknown")])
def test_the_hard_fault_off_is_off_at_once_then_asked(reply, state):
    # output_off_now: no ramp, no SYST:ERR? between (the command may be all that gets out)
    with ExpectedProtocol([("OUTP1 OFF", None), ("OUTP1?", reply)]) as link:
        gen = open_generator(link)
        gen.output_off_now()
    assert gen.output_state == state


@pytest.mark.parametrize("reply, said", [("0", "off"), ("1", "unknown"), (None, "unknown")])
def test_the_watchdogs_off_past_a_stalled_link_says_off_only_on_0(reply, said):
    with ExpectedProtocol([("OUTP1 OFF", None), ("OUTP1?", reply)]) as link:
        gen = open_generator(link)
        assert gen.emergency_off(confirm_wait_s=0.05) == said
    assert gen.output_state == ("off" if said == "off" else "unknown")


def test_rst_is_refused_with_the_output_on_and_sent_only_after_outp_answers_0():
    with ExpectedProtocol([("OUTP1?", "1")]) as link:
        gen = open_generator(link)
        with pytest.raises(UnsafeCommand, match=r"\*RST"):
            gen.reset()
    with ExpectedProtocol([("OUTP1?", "0"), *written("*RST"), *written("*CLS")]) as link:
        open_generator(link).reset()


# -- the emergency off (labflux instrument shaker off) -------------------------------------------


def _shaker_off(monkeypatch, link):
    monkeypatch.setattr(emergency, "_open", lambda section, take_lock=True: link)
    return emergency.generator_off(GeneratorConfig(port=link.url), ask_holder=False)


def test_shaker_off_of_an_output_already_off_sends_off_again_and_confirms(monkeypatch):
    with ExpectedProtocol([
        ("*IDN?", IDN_33522B),
        ("OUTP1?", "0"),
        *written("OUTP1 OFF"),
        ("OUTP1?", "0"),
        ("OUTP1?", "0"),  # asked once more before "off" is said
    ]) as link:
        report = _shaker_off(monkeypatch, link)
    assert report.state == "off" and report.exit_status == 0
    assert report.lines == ["output was already off; sent OUTP OFF again (confirmed) [33522B]"]


def test_shaker_off_of_a_live_output_ramps_it_down_and_confirms(monkeypatch):
    with ExpectedProtocol([
        ("*IDN?", IDN_33522B),
        ("OUTP1?", "1"),
        ("SOUR1:VOLT?", "+1.000000000000000E+00"),
        *RAMP_FROM_1_VPP,
        ("OUTP1?", "0"),
    ]) as link:
        report = _shaker_off(monkeypatch, link)
    assert report.state == "off"
    assert report.lines == ["output ramped down from 1 Vpp and switched off (confirmed) [33522B]"]


def test_shaker_off_answered_on_is_not_off_and_says_so(monkeypatch):
    with ExpectedProtocol([
        ("*IDN?", IDN_33522B),
        ("OUTP1?", "0"),
        *written("OUTP1 OFF"),
        ("OUTP1?", "1"),
        ("OUTP1 OFF", None),  # sent once more, unchecked, before the person is told
    ]) as link:
        report = _shaker_off(monkeypatch, link)
    assert report.state != "off" and report.exit_status == 3
    assert "output still on after OUTP1 OFF" in report.lines[-1]
    assert "switch the amplifier off by hand" in report.lines[-1]
    # OUTP? answered 1: the generator answered (issue 31: it said "did not answer")
    assert "did not answer" not in report.lines[-1] and "answered that its output is still ON" in report.lines[-1]


def test_shaker_off_unanswered_is_unknown_never_off(monkeypatch):
    with ExpectedProtocol([
        ("*IDN?", IDN_33522B),
        ("OUTP1?", "0"),
        *written("OUTP1 OFF"),
        ("OUTP1?", None),  # silent
        ("OUTP1 OFF", None),  # sent once more, unchecked
    ]) as link:
        report = _shaker_off(monkeypatch, link)
    assert report.state == "unknown" and report.exit_status == 3
    assert "the output state is UNKNOWN: switch the amplifier off by hand" in report.lines[-1]


def test_shaker_off_of_a_silent_generator_sends_off_and_says_unknown(monkeypatch):
    with ExpectedProtocol([("*IDN?", None), ("OUTP1 OFF", None)]) as link:
        report = _shaker_off(monkeypatch, link)
    assert report.state == "unknown"
    assert "sent OUTP OFF; the output state is UNKNOWN" in report.lines[-1]


# -- the ramp down when the generator is not where the rig file expects it -----------------------


def test_a_live_output_above_max_vpp_is_ramped_down_in_steps_all_the_same():
    # found at 8 Vpp (set by hand) with the rig file's max_vpp 5: every step is a step down
    with ExpectedProtocol([
        ("OUTP1?", "1"),
        ("SOUR1:VOLT?", "+8.000000000000000E+00"),
        *written("SOUR1:VOLT 7.2"),
        *written("SOUR1:VOLT 6.4"),
        *written("SOUR1:VOLT 5.6"),
        *written("SOUR1:VOLT 4.8"),
        *written("SOUR1:VOLT 4"),
        *written("SOUR1:VOLT 3.2"),
        *written("SOUR1:VOLT 2.4"),
        *written("SOUR1:VOLT 1.6"),
        *written("SOUR1:VOLT 0.8"),
        *written("SOUR1:VOLT 0.01"),
        *written("OUTP1 OFF"),
        ("OUTP1?", "0"),
    ]) as link:
        gen = open_generator(link)  # max_vpp 5
        assert gen.ramp_off_if_on() == 8.0
    assert gen.output_state == "off"


def test_a_ramp_step_the_generator_reports_an_error_for_ends_in_off_at_once_then_the_error():
    with ExpectedProtocol([
        ("OUTP1?", "1"),
        ("SOUR1:VOLT?", "+1.000000000000000E+00"),
        *written("SOUR1:VOLT 0.9"),
        ("SOUR1:VOLT 0.8", None),
        ("SYST:ERR?", '-222,"Data out of range"'),
        ("SYST:ERR?", NO_ERROR),
        ("OUTP1 OFF", None),  # off at once, no further steps and no SYST:ERR? first ...
        ("OUTP1?", "0"),  # ... and confirmed
    ]) as link:
        gen = open_generator(link)
        with pytest.raises(ScpiError, match="-222"):
            gen.ramp_off_if_on()
    assert gen.output_state == "off"


def test_a_ramp_step_unanswered_ends_in_off_at_once_and_an_unknown_state():
    with ExpectedProtocol([
        ("OUTP1?", "1"),
        ("SOUR1:VOLT?", "+1.000000000000000E+00"),
        ("SOUR1:VOLT 0.9", None),
        ("SYST:ERR?", None),  # silent
        ("OUTP1 OFF", None),
        ("OUTP1?", None),  # still silent
    ]) as link:
        gen = open_generator(link)
        with pytest.raises(LinkTimeout):
            gen.ramp_off_if_on()
    assert gen.output_state == "unknown"



# -- a busy PC: a late answer is waited for, a confirmed off is kept ---------------------------------


def _scripted_generator(outp_delay_s: float = 0.0, outp_answered: bool = True, timeout_s: float = 0.2):
    """A scripted 33500B whose OUTP? answer (0) comes ``outp_delay_s`` after the question (a
    reading thread run late by a busy PC sees it that late), or never."""
    from scripted_link import ScriptedLink

    def answer(command):
        return {"OUTP1?": ["0"] if outp_answered else [], "SYST:ERR?": [NO_ERROR]}.get(command, [])

    link = ScriptedLink(answer, timeout_s=timeout_s,
                        delay_s=lambda command: outp_delay_s if command == "OUTP1?" else 0.0)
    return link, open_generator(link)


def _emergency_off_while_the_link_is_held(gen, link) -> str:
    """``emergency_off`` from another thread while this one holds the link (the run's shutdown
    in an exchange): its OUTP? cannot be asked within its wait."""
    result = []
    with link.exchange():
        worker = threading.Thread(target=lambda: result.append(gen.emergency_off(confirm_wait_s=0.05)))
        worker.start()
        worker.join(60)  # a hang guard: it returns once its 0.05 s wait for the link is over
    return result[0]


def test_an_off_whose_outp_answer_comes_after_the_link_timeout_is_confirmed_off():
    # issue 35: beside four busy processes an emergency off ended "unknown" with OUTP? answered
    # later than the link's timeout; the answer to an off is waited for several timeouts
    from labflux.drivers.generator import OFF_CONFIRM_TIMEOUTS

    assert OFF_CONFIRM_TIMEOUTS * 0.2 > 0.5
    link, gen = _scripted_generator(outp_delay_s=0.5)  # 2.5 timeouts of 0.2 s
    gen.output(False)
    assert gen.output_state == "off" and not gen.output_on
    assert link.commands == ["OUTP1 OFF", "SYST:ERR?", "OUTP1?"]  # asked once: no second answer left unread
    gen.output_off_now()
    assert gen.output_state == "off" and link.commands[-2:] == ["OUTP1 OFF", "OUTP1?"]
    # an answer that never comes is still never an off
    link, gen = _scripted_generator(outp_answered=False, timeout_s=0.05)
    with pytest.raises(LinkTimeout):
        gen.output(False)
    assert gen.output_state == "unknown" and gen.output_on


def test_an_emergency_off_beside_the_runs_confirmed_off_never_makes_it_unknown():
    # issue 35: the stop listener's emergency off (its OUTP? not asked within its wait) ran
    # beside the run's shutdown, which had just had OUTP? 0: the driver's state went to unknown,
    # and the run recorded the shaker's state UNKNOWN for an output the generator said was off
    link, gen = _scripted_generator()
    gen.output(False)
    assert _emergency_off_while_the_link_is_held(gen, link) == "unknown"  # its own OUTP? not asked
    assert gen.output_state == "off" and not gen.output_on  # the off the generator answered stands
    assert link.commands[-1] == "OUTP1 OFF"  # the emergency off was still sent
    # an output not confirmed off is unknown after an unconfirmed emergency off, as before
    link, gen = _scripted_generator()
    gen.output(True)
    assert _emergency_off_while_the_link_is_held(gen, link) == "unknown"
    assert gen.output_state == "unknown" and gen.output_on
    # and the start's "off" (nothing asked yet) is no confirmation
    link, gen = _scripted_generator()
    assert _emergency_off_while_the_link_is_held(gen, link) == "unknown" and gen.output_state == "unknown"

# -- the emulator answers these conversations as the lists do ------------------------------------


def _replayed(emu, pairs) -> list[tuple[str, str | None]]:
    """Each command of ``pairs`` sent to ``emu`` in turn: (command, what it answered)."""
    out = []
    for command, _ in pairs:
        reply = emu.handle(command.encode("ascii"))
        out.append((command, reply.decode("ascii").removesuffix("\n") if reply else None))
    return out


def test_the_emulator_answers_prepare_and_the_ramp_down_as_listed_here():
    from labflux.drivers.emulators.generator import GeneratorEmulator

    emu = GeneratorEmulator(model="33522B")
    emu.handle(b"OUTP1:LOAD INF")
    emu.handle(b"SOUR1:VOLT 1")
    emu.handle(b"OUTP1 ON")
    live = [("OUTP1?", "1"), ("SOUR1:VOLT?", "+1.000000000000000E+00"), *RAMP_FROM_1_VPP]
    assert _replayed(emu, live) == live
    assert _replayed(emu, PREPARE_33522B_CH1) == PREPARE_33522B_CH1
    s = emu.state
    assert (s.output, s.function, s.load, s.offset_v, s.range_auto, s.frequency_hz, s.vpp) == \
        (False, "SIN", "INF", 0.0, False, 37.5, 0.01)
