"""Whole-stack fuzzing: arbitrary bytes from the instrument, through real pyserial and the
transport, into each driver. The driver only ever returns a reading or raises its own
``DriverError`` (never a bare ValueError, IndexError, UnicodeError ...)."""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from labflux.drivers.digitizer import ScpiDigitizer
from labflux.drivers.emulators.base import Device, Faults, TcpServer
from labflux.drivers.errors import DriverError
from labflux.drivers.generator import ScpiGenerator
from labflux.drivers.infiniivision import InfiniiVisionScope
from labflux.drivers.mtsics import MtSicsBalance
from labflux.drivers.sbi import SbiBalance
from labflux.drivers.transport import Transport

pytestmark = pytest.mark.timeout(60)


class Parrot(Device):
    """Answers every command with the bytes it is given."""

    def __init__(self):
        self.faults = Faults()
        self.reply = b""

    def handle(self, line: bytes) -> bytes:
        return self.reply


@pytest.fixture(scope="module")
def parrot():
    dev = Parrot()
    with TcpServer(dev).start() as server:
        t = Transport(server.url, timeout_s=0.03)
        yield dev, t
        t.close()


REPLIES = st.one_of(
    st.binary(max_size=48),
    st.sampled_from([b"S S     100.00 g\r\n", b'I2 A "WXS 220.0 g"\r\n', b"+0,\"No error\"\r\n", b"#14abcd\n",
                     b"+1,+0,+2,+1,+1.0E-04,+0.0E+00,+0,+1.0E-03,+0.0E+00,+0\n",
                     b"+   123.56 g  \r\n", b"N     -    12.30    \r\n", b"Stat     Err 003    \r\n"]).flatmap(
        lambda s: st.integers(0, len(s)).map(lambda k: s[:k])),
    st.text(max_size=30).map(lambda s: s.encode("utf-8", "replace") + b"\r\n"),
)


def _only_driver_errors(call):
    try:
        call()
    except DriverError:
        pass


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(reply=REPLIES)
def test_fuzz_balance_generator_digitizer_on_the_wire(parrot, reply):
    dev, t = parrot
    t.discard_input()
    dev.reply = reply
    bal = MtSicsBalance(t, rate_hz=20.0)
    _only_driver_errors(bal.read)
    _only_driver_errors(bal.identify)
    _only_driver_errors(bal.tare)
    gen = ScpiGenerator(t, channel=1)
    _only_driver_errors(gen.identify)
    _only_driver_errors(lambda: gen.write("FREQ 10"))
    _only_driver_errors(gen.read_output)
    dig = ScpiDigitizer(t)
    dig.sample_rate_hz, dig.points = 1000.0, 2
    _only_driver_errors(dig.acquire)
    scope = InfiniiVisionScope(t)
    scope.sample_rate_hz, scope.points, scope._set_up = 1000.0, 2, True
    _only_driver_errors(scope.acquire)
    for autoprint in (True, False):
        sbi = SbiBalance(t, rate_hz=20.0, autoprint=autoprint)
        _only_driver_errors(sbi.identify)
        _only_driver_errors(sbi.read)
        _only_driver_errors(lambda: list(sbi.lines(0.05)))  # noqa: B023 - called at once
