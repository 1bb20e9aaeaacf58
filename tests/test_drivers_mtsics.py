"""MT-SICS balance driver against the byte-level emulator on a pty pair (real pyserial)."""

import itertools
import re
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labflux.drivers import errors as E
from labflux.drivers.emulators.base import PtyServer, TcpServer
from labflux.drivers.emulators.mtsics import MtSicsEmulator
from labflux.drivers.mtsics import MtSicsBalance, parse_ack, parse_capacity_kg, parse_quoted, parse_weight
from labflux.drivers.transport import SerialSettings, Transport
from labflux.errors import BalanceOverload, BalanceUnderload

pytestmark = pytest.mark.timeout(120)  # a hang guard: the fuzz runs took over 10 s with other work on the cores


class Pan:
    """Mass on the pan: a fixed load plus an optional flow [kg/s] since ``start``."""

    def __init__(self, mass_kg=0.1, flow_kg_s=0.0):
        self.mass_kg, self.flow_kg_s, self.t0 = mass_kg, flow_kg_s, time.monotonic()

    def __call__(self):
        return self.mass_kg + self.flow_kg_s * (time.monotonic() - self.t0)


@pytest.fixture
def rig():
    pan = Pan()
    emu = MtSicsEmulator(mass_source=pan, rate_hz=20.0, seed=1, stable_timeout_s=0.2)
    server = PtyServer(emu).start()
    transport = Transport(server.url, timeout_s=0.3)
    balance = MtSicsBalance(transport, rate_hz=20.0, stable_timeout_s=0.5)
    yield pan, emu, server, balance
    transport.close()
    server.close()


def test_identify_reads_model_capacity_and_serial(rig):
    _, emu, _, bal = rig
    ident = bal.identify()
    assert ident.model == emu.model
    assert ident.capacity_kg == pytest.approx(emu.capacity_kg)
    assert ident.serial_number == emu.serial_number
    assert bal.capacity_kg == pytest.approx(emu.capacity_kg)


def test_i1_levels(rig):
    _, _, _, bal = rig
    # level 0 complete; level 1 in part (K, SR and U are not emulated), its version still given
    assert bal.levels()[:3] == ["0", "2.20", "2.20"]


def test_si_reads_net_mass_in_kg_stable_when_still(rig):
    pan, emu, _, bal = rig
    r1 = bal.read()
    r2 = bal.read()
    assert r2.mass_kg == pytest.approx(pan.mass_kg + emu.container_kg, abs=3e-5)
    assert r2.stable and r2.t_s > r1.t_s


def test_si_is_dynamic_while_grains_land(rig):
    pan, _, _, bal = rig
    pan.flow_kg_s = 5e-3
    bal.read()
    time.sleep(0.05)
    assert not bal.read().stable


def test_tare_now_then_read_is_zero_and_tracks_added_mass(rig):
    pan, _, _, bal = rig
    bal.tare()
    assert bal.read().mass_kg == pytest.approx(0.0, abs=3e-5)
    pan.mass_kg += 0.0123
    assert bal.read().mass_kg == pytest.approx(0.0123, abs=3e-5)


def test_tare_on_stable_returns_tare_weight(rig):
    pan, emu, _, bal = rig
    assert bal.tare_stable() == pytest.approx(pan.mass_kg + emu.container_kg, abs=3e-5)
    assert bal.read().mass_kg == pytest.approx(0.0, abs=3e-5)


def test_stable_weight_times_out_as_busy_when_never_stable(rig):
    pan, _, _, bal = rig
    pan.flow_kg_s = 5e-3
    with pytest.raises(E.BalanceBusy):
        bal.weigh_stable()
    pan.flow_kg_s = 0.0
    t, w = bal.weigh_stable()
    assert w.stable


def test_zero_and_zero_now(rig):
    pan, _, _, bal = rig
    bal.zero()
    assert bal.read().mass_kg == pytest.approx(0.0, abs=3e-5)
    pan.mass_kg += 0.002
    bal.zero_now()
    assert bal.read().mass_kg == pytest.approx(0.0, abs=3e-5)


def test_reset_answers_serial_and_clears_tare(rig):
    pan, emu, _, bal = rig
    bal.tare()
    assert bal.reset() == emu.serial_number
    assert bal.read().mass_kg == pytest.approx(pan.mass_kg + emu.container_kg, abs=3e-5)


def test_sir_stream_stamps_lines_on_arrival_in_chunks_and_keeps_tare(rig):
    pan, _, _, bal = rig
    bal.tare()
    pan.flow_kg_s = 5e-3
    blocks = list(bal.stream(0.6, chunk_s=0.2))
    n = sum(len(b) for b in blocks)
    assert 2 <= len(blocks) <= 5
    assert 9 <= n <= 16  # 20 lines/s for 0.6 s
    import numpy as np

    t = np.concatenate([b.t_s for b in blocks])
    m = np.concatenate([b.mass_kg for b in blocks])
    assert np.all(np.diff(t) > 0)
    slope = np.polyfit(t - t[0], m, 1)[0]
    assert slope == pytest.approx(5e-3, rel=0.15)
    # the stream was cancelled cleanly and the tare survived
    r = bal.read()
    assert r.mass_kg == pytest.approx(pan() - pan.mass_kg, abs=1.5e-3)  # net of the tare


def test_overload_is_typed_and_a_balance_overload(rig):
    _, emu, _, bal = rig
    emu.overload = True
    with pytest.raises(E.MtSicsOverload) as info:
        bal.read()
    assert isinstance(info.value, BalanceOverload)
    with pytest.raises(BalanceOverload):
        list(bal.stream(0.5))
    emu.overload = False
    assert bal.read().mass_kg > 0  # the stream was cancelled: the link is usable


def test_underload_is_typed(rig):
    _, emu, _, bal = rig
    emu.underload = True
    with pytest.raises(BalanceUnderload):
        bal.read()
    with pytest.raises(E.MtSicsUnderload):
        bal.tare()


def test_busy_reply(rig):
    _, emu, _, bal = rig
    emu.busy = True
    with pytest.raises(E.BalanceBusy):
        bal.read()
    with pytest.raises(E.BalanceBusy):
        bal.zero_now()


def test_weight_error_reply(rig):
    _, emu, _, bal = rig
    emu.weight_error = "3t"
    with pytest.raises(E.BalanceWeightError, match="3t"):
        bal.read()
    with pytest.raises(E.BalanceWeightError):
        bal.weigh_stable()


def test_zero_when_overloaded(rig):
    _, emu, _, bal = rig
    emu.overload = True
    with pytest.raises(E.MtSicsOverload):
        bal.zero()


def test_unknown_command_is_syntax_error(rig):
    _, _, _, bal = rig
    with pytest.raises(E.MtSicsSyntaxError):
        parse_weight(bal.transport.query("XYZ"))


def test_corrupted_command_is_transmission_error(rig):
    _, _, _, bal = rig
    with bal.transport.exchange():
        bal.transport.write(b"S\xff\r\n")
        with pytest.raises(E.MtSicsTransmissionError):
            parse_weight(bal.transport.read_line())


def test_logic_error(rig):
    _, emu, _, bal = rig
    emu.refuse = {"ZI"}
    with pytest.raises(E.MtSicsLogicError):
        bal.zero_now()


def test_silence_is_a_timeout_within_the_timeout(rig):
    pan, emu, _, bal = rig
    emu.faults.silent = True
    # it gives up (a hang is the test's timeout): a wall-clock bound here failed on a busy machine
    with pytest.raises(E.LinkTimeout):
        bal.read()
    emu.faults.silent = False
    r = bal.read()  # the link recovers: the next read is a whole, right reading
    assert r.mass_kg == pytest.approx(pan.mass_kg + emu.container_kg, abs=3e-5)
    assert r.stable is True


def test_garbled_line_is_garbage_and_the_next_command_works(rig):
    _, emu, _, bal = rig
    emu.faults.garble_lines = 1
    with pytest.raises(E.LinkGarbage):
        bal.read()
    assert bal.read().mass_kg > 0


def test_line_cut_off_is_a_timeout(rig):
    _, emu, _, bal = rig
    emu.faults.truncate_lines = 1
    with pytest.raises(E.LinkTimeout, match="cut off"):
        bal.read()


def test_stream_that_stops_raises_and_says_so(rig):
    _, emu, _, bal = rig
    bal.stream_gap_s = 0.3
    emu.stream_stop_after = 5
    with pytest.raises(E.LinkTimeout, match="stopped streaming"):
        list(bal.stream(3.0))
    assert emu._stream_sent == 5  # it stopped where the balance did (no wall-clock bound: busy machines)


def test_pty_dropped_is_link_dropped(rig):
    _, _, server, bal = rig
    bal.read()
    server.drop()
    time.sleep(0.05)
    with pytest.raises(E.LinkDropped):
        bal.read()
        bal.read()


def test_socket_drop_then_reconnect():
    emu = MtSicsEmulator(mass_source=Pan(0.05), rate_hz=10.0)
    with TcpServer(emu).start() as server:
        transport = Transport(server.url, timeout_s=0.3)
        bal = MtSicsBalance(transport, rate_hz=10.0)
        assert bal.read().mass_kg > 0
        server.drop()
        time.sleep(0.05)
        with pytest.raises(E.LinkDropped):
            bal.read()
        transport.reconnect(attempts=3, delay_s=0.05)
        assert bal.read().mass_kg == pytest.approx(0.05 + emu.container_kg, abs=3e-5)
        assert server.connections == 2
        transport.close()


@pytest.mark.parametrize("line_end,eol", [("CR", b"\r"), ("LF", b"\n"), ("CRLF", b"\r\n")])
def test_line_end_configurable(line_end, eol):
    emu = MtSicsEmulator(mass_source=Pan(0.02), line_end=eol)
    with PtyServer(emu).start() as server:
        settings = SerialSettings(baudrate=19200, xonxoff=True, line_end=line_end)
        with Transport(server.url, settings=settings, timeout_s=0.3) as transport:
            bal = MtSicsBalance(transport)
            assert bal.identify().serial_number == emu.serial_number
            assert bal.read().mass_kg == pytest.approx(0.02 + emu.container_kg, abs=3e-5)
        assert emu.commands[-1] == "SI"


def test_serial_settings_reach_the_port():
    settings = SerialSettings(baudrate=2400, bytesize=7, parity="E", stopbits=2, rtscts=True)
    with Transport("loop://", settings=settings, timeout_s=0.1) as t:
        port = t._port
        assert (port.baudrate, port.bytesize, port.parity, port.stopbits, port.rtscts) == (2400, 7, "E", 2, True)
        t.write_line("SI")  # loop:// echoes: framing only
        assert t.read_line() == "SI"
    with pytest.raises(ValueError):
        SerialSettings(line_end="CRCR")


def test_traffic_log_records_both_directions(tmp_path):
    emu = MtSicsEmulator(mass_source=Pan(0.02))
    log = open(tmp_path / "traffic.log", "w")
    with PtyServer(emu).start() as server:
        with Transport(server.url, timeout_s=0.3, traffic_log=log) as transport:
            MtSicsBalance(transport).read()
    log.close()
    text = (tmp_path / "traffic.log").read_text()
    assert ">> b'SI\\r\\n'" in text and "<< b'S S" in text


# --- parsing -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "line,mass,stable",
    [
        ("S S     100.00 g", 0.1, True),
        ("S D      99.98 g", 0.09998, False),
        ("S S    -12.50 g", -0.0125, True),
        ("S S -   12.50 g", -0.0125, True),
        ("S  D  0.5 kg", 0.5, False),
        ("S S 250 mg", 250e-6, True),
        ("S\tS\t1.5\tg", 1.5e-3, True),
        ("S S +1.25 g", 1.25e-3, True),
        ("S S +   1.25 g", 1.25e-3, True),
    ],
)
def test_weight_parsing_is_tolerant(line, mass, stable):
    w = parse_weight(line)
    assert w.mass_kg == pytest.approx(mass)
    assert w.stable is stable


@pytest.mark.parametrize(
    "line,error",
    [
        ("S I", E.BalanceBusy),
        ("S +", E.MtSicsOverload),
        ("S -", E.MtSicsUnderload),
        ("ES", E.MtSicsSyntaxError),
        ("ET", E.MtSicsTransmissionError),
        ("EL", E.MtSicsLogicError),
        ("S S Error 3t", E.BalanceWeightError),
        ("S S 12.3", E.ProtocolError),
        ("S S 12.3 furlong", E.ProtocolError),
        ("S S 12.3 g extra", E.ProtocolError),  # a trailing token: not a reply this driver knows
        ("S D - 12.3 g 7", E.ProtocolError),
        ("S S 12.3 g g", E.ProtocolError),
        ("S X 12.3 g", E.ProtocolError),
        ("I4 A \"123\"", E.ProtocolError),
        ("S S 1e5 g", E.ProtocolError),
        ("S S nan g", E.ProtocolError),
        ("", E.ProtocolError),
    ],
)
def test_weight_errors_are_typed(line, error):
    with pytest.raises(error):
        parse_weight(line)


def test_identity_and_ack_parsing():
    assert parse_quoted('I2 A "WXS205SDU 220.0000 g"', "I2") == "WXS205SDU 220.0000 g"
    assert parse_capacity_kg("WXS205SDU 220.0000 g") == pytest.approx(0.22)
    assert parse_capacity_kg("XS") is None
    assert parse_ack("Z A", "Z") is None
    assert parse_ack("T S 100.00 g", "T").mass_kg == pytest.approx(0.1)
    with pytest.raises(E.BalanceBusy):
        parse_ack("T I", "T")
    with pytest.raises(E.ProtocolError):
        parse_ack("T S 100.00 g 5", "T")  # a trailing token
    with pytest.raises(E.ProtocolError):
        parse_quoted("I2 A no quotes", "I2")


VALID = ['S S     100.00 g', 'S D -  1.5 kg', 'I2 A "WXS205SDU 220.0000 g"', "T S 3.2 g", "Z A", "S +", "ES"]


def _check(fn, *args):
    try:
        fn(*args)
    except E.DriverError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.text(max_size=40), st.sampled_from(VALID).flatmap(lambda s: st.integers(0, len(s)).map(lambda k: s[:k]))))
def test_fuzz_parsers_return_a_reading_or_raise_driver_error(text):
    _check(parse_weight, text)
    _check(parse_quoted, text, "I2")
    _check(parse_ack, text, "T")
    _check(parse_ack, text, "Z")
    parse_capacity_kg(text)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_fuzz_transport_line_splitting(data):
    t = Transport("loop://", open_now=False)
    t._buf += data
    try:
        while (line := t._take_line()) is not None:
            assert isinstance(line, str) and "\r" not in line and "\n" not in line
    except E.LinkGarbage:
        pass


def test_stream_stamps_stay_on_arrival_while_the_consumer_is_busy(rig):
    """Lines are stamped by a reader thread: a consumer that stalls between chunks (the
    runner reading the accelerometers) does not bunch the time stamps."""
    import numpy as np

    pan, _, _, bal = rig
    pan.flow_kg_s = 5e-3
    t = []
    for block in bal.stream(1.0, chunk_s=0.25):
        t.extend(block.t_s)
        time.sleep(0.2)  # busy elsewhere for 4 line periods
    gaps = np.diff(t)
    # no bunching: stamped on read, 4 of every 5 lines would share the stamp of the burst
    assert np.mean(gaps < 0.01) < 0.2
    assert np.median(gaps) == pytest.approx(1 / 20.0, rel=0.3)


# --- replies no emulator gives, over a scripted link ---------------------------------------


def _balance(answers: dict, **kw):
    """An MtSicsBalance on a scripted link: ``answers`` maps a command to its reply lines."""
    from scripted_link import ScriptedLink

    link_kw = {k: kw.pop(k) for k in ("stream", "delay_s", "timeout_s") if k in kw}
    link = ScriptedLink(lambda command: answers.get(command, ["ES"]), **link_kw)
    return MtSicsBalance(link, **kw), link


def test_each_parse_error_names_the_line_that_came():
    for parse, line in ((parse_weight, "S X 12.3 g"), (parse_weight, "T S 1 g"), (parse_weight, "S S 1.2.3 g"),
                        (parse_weight, "S"), (parse_weight, "S S"), (parse_weight, "S S 12a g"),
                        (parse_weight, "S S 12.3 furlong"), (parse_quoted, "I4 A \"1\""),
                        (parse_quoted, "I2 A no quotes"), (parse_ack, "Z S 1 g 7")):
        with pytest.raises(E.ProtocolError, match=re.escape(repr(line))):
            parse(line, *(("I2",) if parse is parse_quoted else ("Z",) if parse is parse_ack else ()))
    with pytest.raises(E.ProtocolError, match="not text: b'S S 1 g'"):
        parse_weight(b"S S 1 g")
    with pytest.raises(E.ProtocolError, match=re.escape("expected a weight reply (S/SI), got 'T S 1 g'")):
        parse_weight("T S 1 g")
    with pytest.raises(E.ProtocolError, match="not a finite number"):
        parse_weight("S S " + "9" * 400 + " g")
    with pytest.raises(E.ProtocolError, match="empty reply"):
        parse_weight("  ")


def test_each_balance_condition_is_named_with_the_code_the_balance_sent():
    """The operator reads these: the MT-SICS code as sent and what it means."""
    cases = [("S I", E.BalanceBusy, ["balance busy", "(S I)"]), ("S +", E.MtSicsOverload, ["overloaded", "S +"]),
             ("S -", E.MtSicsUnderload, ["underloaded", "S -", "collector"]),
             ("ES", E.MtSicsSyntaxError, ["syntax error", "(ES)"]),
             ("ET", E.MtSicsTransmissionError, ["transmission error", "(ET)"]),
             ("EL", E.MtSicsLogicError, ["logic error", "(EL)"]),
             ("S S Error 3 t", E.BalanceWeightError, ["balance weight error: 3 t"]),
             ("S S Error", E.BalanceWeightError, ["balance weight error: ?"])]
    for line, error, words in cases:
        with pytest.raises(error) as info:
            parse_weight(line)
        for word in words:
            assert word in str(info.value), (line, str(info.value))


def test_a_weight_reply_keeps_what_the_balance_printed():
    w = parse_weight("S S     12.345 kg")
    assert (w.unit, w.text) == ("kg", "S S     12.345 kg")


def test_busy_identification_is_busy_not_garbage():
    with pytest.raises(E.BalanceBusy, match="I2"):
        parse_quoted("I2 I", "I2")


def test_capacity_is_the_first_positive_finite_value_with_a_unit():
    assert parse_capacity_kg("ME 0.62 kg") == pytest.approx(0.62)
    assert parse_capacity_kg("Excellence Plus g 220.0000 g") == pytest.approx(0.22)  # a unit word after no number
    for text in ("XS 0 g", "XS inf g", "XS nan g", "XS -5 g"):
        assert parse_capacity_kg(text) is None, text


def test_identify_keeps_the_rig_files_capacity_and_takes_the_balances_when_none_is_given():
    answers = {"I2": ['I2 A "WXS205SDU 220.0000 g"'], "I4": ['I4 A "SN1"']}
    configured, _ = _balance(answers, capacity_kg=0.1)
    assert configured.identify().capacity_kg == pytest.approx(0.22)
    assert configured.capacity_kg == pytest.approx(0.1)
    unset, _ = _balance(answers)
    unset.identify()
    assert unset.capacity_kg == pytest.approx(0.22)
    silent_on_capacity, _ = _balance({"I2": ['I2 A ""'], "I4": ['I4 A "SN1"']})
    ident = silent_on_capacity.identify()
    assert (ident.model, ident.capacity_kg, ident.serial_number) == ("", None, "SN1")
    assert np.isnan(silent_on_capacity.capacity_kg)


def test_a_device_that_does_not_speak_mt_sics_is_the_wrong_instrument_naming_the_link():
    bal, _ = _balance({"I2": ["hello"]})
    with pytest.raises(E.WrongInstrument, match=r"scripted: not an MT-SICS balance \(expected an I2 reply, got 'hello'\)"):
        bal.identify()


def test_reset_drops_stream_lines_in_flight_and_gives_up_when_no_i4_comes():
    bal, _ = _balance({"@": ["S D 1.00 g", "S D 1.01 g", 'I4 A "SN1"']}, rate_hz=20.0)
    assert bal.reset() == "SN1"
    streaming = itertools.repeat("S D 1.00 g")  # a balance that ignores @ and streams on
    bal, _ = _balance({"@": []}, rate_hz=20.0, stream=streaming)
    with pytest.raises(E.LinkTimeout, match="scripted: no I4 reply to @"):
        bal.reset()


@pytest.mark.parametrize("command", ["S", "T", "Z"])
def test_a_stable_weight_is_waited_for_past_the_link_timeout(command):
    """S, T and Z answer when the weight is stable: up to ``stable_timeout_s``, longer than a
    reply to any other command may take."""
    answers = {"S": ["S S 100.00 g"], "T": ["T S 100.00 g"], "Z": ["Z A"]}
    bal, link = _balance(answers, timeout_s=0.05, delay_s=lambda c: 0.3, stable_timeout_s=3.0)
    action = {"S": bal.weigh_stable, "T": bal.tare_stable, "Z": bal.zero}[command]
    action()
    assert link.commands == [command]


def test_a_stable_weight_is_stamped_by_the_rig_clock():
    class Clock:
        def now(self):
            return 1234.5

    bal, _ = _balance({"S": ["S S 100.00 g"], "SI": ["S D 99.00 g"]}, clock=Clock())
    t, w = bal.weigh_stable()
    assert (t, w.mass_kg, w.stable) == (1234.5, pytest.approx(0.1), True)
    assert bal.read().t_s == 1234.5


def test_a_tare_acknowledged_without_a_weight_is_an_unknown_tare_weight():
    bal, _ = _balance({"T": ["T S"]})
    assert np.isnan(bal.tare_stable())


def test_the_rig_files_balance_section_reaches_the_driver_in_si_units():
    from labflux.backends.hardware_config import HardwareBalance
    from labflux.drivers import registry

    section = HardwareBalance(port="socket://x:1", rate_hz=5.0, capacity_g=220.0, readability_g=0.1,
                              stable_timeout_s=7.0)
    clock = object()
    from scripted_link import ScriptedLink

    link = ScriptedLink(lambda command: [])
    bal = registry.get("balance", "mtsics").open(link, section, clock)
    assert isinstance(bal, MtSicsBalance)
    assert (bal.transport, bal.clock, bal.rate_hz, bal.stable_timeout_s) == (link, clock, 5.0, 7.0)
    assert bal.capacity_kg == pytest.approx(0.22) and bal.readability_kg == pytest.approx(1e-4)


def test_identification_and_ack_replies_in_every_status_mt_sics_gives():
    assert parse_quoted('I2 B "WXS205SDU 220.0000 g"', "I2") == "WXS205SDU 220.0000 g"  # B: more lines follow
    assert parse_ack("ZI S", "ZI") is None and parse_ack("ZI D", "ZI") is None and parse_ack("Z A", "Z") is None
    cases = [(parse_quoted, 'I2 X "x"', "I2", E.ProtocolError, "unknown I2 status 'X'"),
             (parse_quoted, 'I2 A "unterminated', "I2", E.ProtocolError, "I2 reply without quoted text: 'I2 A \"unterminated'"),
             (parse_ack, "S S 1.00 g", "Z", E.ProtocolError, "expected a Z reply, got 'S S 1.00 g'"),
             (parse_ack, "Z X", "Z", E.ProtocolError, "unknown Z status 'X'"),
             (parse_ack, "T I", "T", E.BalanceBusy, "the balance could not tare: busy, or not stable in time (it answered T I)"),
             (parse_ack, "T +", "T", E.MtSicsOverload, "the balance is overloaded (above its capacity; it answered T +) and could not tare"),
             (parse_ack, "T -", "T", E.MtSicsUnderload, "the balance is underloaded (below its zero range; it answered T -)")]
    for parse, line, ident, error, message in cases:
        with pytest.raises(error, match=re.escape(message)):
            parse(line, ident)


def _streaming_balance(stop_on_si: bool, stream_line: str = "S D 1.00 g"):
    """A balance on a scripted link that streams ``stream_line`` after SIR until SI; with
    ``stop_on_si`` false it then stays silent (no line to drain: the cancel is not confirmed)."""
    from scripted_link import ScriptedLink

    def answer(command):
        if command == "SIR":
            link.stream = itertools.repeat(stream_line)
        elif command == "SI":
            link.stream = None
            return ["S S 1.00 g"] if stop_on_si else []
        return []

    link = ScriptedLink(answer, timeout_s=0.1)
    return MtSicsBalance(link, rate_hz=20.0, stream_gap_s=0.1), link


def test_a_stream_is_cancelled_with_one_si():
    bal, link = _streaming_balance(stop_on_si=True)
    assert len(list(bal.lines(0.05))) >= 2
    assert link.commands == ["SIR", "SI"]


def test_an_error_in_the_stream_is_raised_even_when_the_cancel_fails_too():
    bal, link = _streaming_balance(stop_on_si=False, stream_line="S +")
    with pytest.raises(E.MtSicsOverload):
        list(bal.lines(1.0))
    assert link.commands == ["SIR", "SI"]


def test_a_stream_that_ends_well_but_cannot_be_cancelled_says_so():
    """A balance that does not answer the SI may still be streaming: the caller is told."""
    bal, _ = _streaming_balance(stop_on_si=False)
    with pytest.raises(E.LinkTimeout, match="no reply"):
        list(bal.lines(0.05))


def test_the_drivers_defaults_are_the_rig_files():
    from labflux.backends.hardware_config import HardwareBalance
    from scripted_link import ScriptedLink

    section = HardwareBalance(port="x")
    bal = MtSicsBalance(ScriptedLink(lambda command: []))
    assert (bal.rate_hz, bal.readability_kg, bal.stable_timeout_s) == (
        section.rate_hz, pytest.approx(section.readability_g * 1e-3), section.stable_timeout_s)
    from labflux.drivers.clock import WALL

    assert bal.identity is None and np.isnan(bal.capacity_kg) and bal.clock is WALL  # no rig clock: the wall's
    assert MtSicsBalance(ScriptedLink(lambda command: []), stream_gap_s=0.7).stream_gap_s == 0.7


def _stubborn_balance(ignore_si: int, si_delay_s: float = 0.0, rate_hz: float = 20.0):
    """Streams after SIR, ignoring the first ``ignore_si`` SI commands (it stops at the next;
    ``ignore_si`` < 0: never); the SI that stops it is answered after ``si_delay_s``."""
    from scripted_link import ScriptedLink

    sis = itertools.count(1)
    delay = {"s": 0.0}

    def answer(command):
        delay["s"] = 0.0
        if command == "SIR":
            link.stream = itertools.repeat("S D 1.00 g")
        elif command == "SI" and link.stream is not None:
            if ignore_si < 0 or next(sis) <= ignore_si:
                return []
            link.stream = None
            delay["s"] = si_delay_s
            return ["S S 1.00 g"]
        elif command == "SI":
            return ["S S 2.00 g"]  # a fresh weight, asked after the stream
        return []

    link = ScriptedLink(answer, timeout_s=1.0, delay_s=lambda command: delay["s"])
    return MtSicsBalance(link, rate_hz=rate_hz, stream_gap_s=0.1), link


def test_after_a_stream_the_next_reading_is_fresh_not_a_line_left_from_it():
    bal, _ = _stubborn_balance(ignore_si=0)
    list(bal.lines(0.05))
    assert bal.read().mass_kg == pytest.approx(2e-3)


def test_a_balance_slow_to_answer_the_si_is_waited_for_up_to_the_link_timeout():
    bal, link = _stubborn_balance(ignore_si=0, si_delay_s=0.3)  # longer than three line periods
    list(bal.lines(0.05))
    assert link.commands == ["SIR", "SI"]
    assert bal.read().mass_kg == pytest.approx(2e-3)


def test_a_balance_that_swallowed_the_si_gets_it_again_and_one_that_never_stops_is_a_timeout():
    bal, link = _stubborn_balance(ignore_si=1, rate_hz=2.0)
    list(bal.lines(0.05))
    assert link.commands == ["SIR", "SI", "SI"]
    assert bal.read().mass_kg == pytest.approx(2e-3)
    bal, link = _stubborn_balance(ignore_si=-1, rate_hz=2.0)
    with pytest.raises(E.LinkTimeout, match=re.escape("scripted: the balance did not stop streaming after SI (twice)")):
        list(bal.lines(0.05))
    assert link.commands == ["SIR", "SI", "SI"]


def test_a_tare_weight_answered_after_the_link_timeout_is_read():
    # issue 35: TA answered late on a busy PC (the resume's world check, each repeat's raw
    # reading) was a timeout; its one answer is waited for several link timeouts
    from labflux.drivers.mtsics import TA_ANSWER_TIMEOUTS
    from scripted_link import ScriptedLink

    link = ScriptedLink(lambda command: ["TA A 250.00 g"] if command == "TA" else [], timeout_s=0.2,
                        delay_s=lambda command: 0.5)  # 2.5 link timeouts
    assert TA_ANSWER_TIMEOUTS * 0.2 > 0.5
    assert MtSicsBalance(link).tare_weight_kg() == pytest.approx(0.250)
    assert link.commands == ["TA"]  # asked once
    silent = ScriptedLink(lambda command: [], timeout_s=0.05)
    with pytest.raises(E.LinkTimeout):
        MtSicsBalance(silent).tare_weight_kg()
