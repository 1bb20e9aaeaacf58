"""The conversation helper itself: it passes only the exact conversation, in order, all of it."""

import re

import pytest

from expected_protocol import ExpectedProtocol
from labflux.drivers.errors import LinkTimeout
from labflux.drivers.transport import SerialSettings

pytestmark = pytest.mark.timeout(30)


def test_the_listed_conversation_passes_and_each_query_gets_its_reply():
    with ExpectedProtocol([("*IDN?", "ACME,X1,1,2"), ("OUTP OFF", None), (b"OUTP?\r\n", b"0\n")]) as link:
        assert link.query("*IDN?") == "ACME,X1,1,2"
        link.write_line("OUTP OFF")
        assert link.query("OUTP?") == "0"
    assert link.done == 3


def test_text_means_the_link_line_end_and_bytes_mean_exactly_those_bytes():
    with ExpectedProtocol([("A", None)]) as link:
        link.write(b"A\r\n")
    with ExpectedProtocol([("A", None)], settings=SerialSettings(line_end="LF")) as link:
        link.write(b"A\n")
    with pytest.raises(AssertionError, match=re.escape("expected b'A\\r\\n', got b'A\\n'")):
        with ExpectedProtocol([(b"A\r\n", None)]) as link:
            link.write(b"A\n")


def test_a_wrong_command_fails_naming_its_index_what_was_expected_and_what_came():
    message = "command #1: expected b'OUTP OFF\\r\\n', got b'OUTP ON\\r\\n'"
    with pytest.raises(AssertionError, match=re.escape(message)):
        with ExpectedProtocol([("*CLS", None), ("OUTP OFF", None)]) as link:
            link.write_line("*CLS")
            link.write_line("OUTP ON")


def test_an_unconsumed_pair_fails_on_leaving():
    message = "1 expected pair(s) not consumed; the first is #1: b'OUTP?\\r\\n'"
    with pytest.raises(AssertionError, match=re.escape(message)):
        with ExpectedProtocol([("OUTP OFF", None), ("OUTP?", "0")]) as link:
            link.write_line("OUTP OFF")


def test_a_command_after_the_last_pair_fails():
    message = "command #1: expected nothing more (1 pairs), got b'*RST\\r\\n'"
    with pytest.raises(AssertionError, match=re.escape(message)):
        with ExpectedProtocol([("OUTP OFF", None)]) as link:
            link.write_line("OUTP OFF")
            link.write_line("*RST")


def test_a_reply_left_unread_fails_at_the_next_command_and_on_leaving():
    message = "command #1 b'OUTP OFF\\r\\n' sent while the reply to #0 is unread"
    with pytest.raises(AssertionError, match=re.escape(message)):
        with ExpectedProtocol([("OUTP?", "1"), ("OUTP OFF", None)]) as link:
            link.write_line("OUTP?")
            link.write_line("OUTP OFF")
    with pytest.raises(AssertionError, match=re.escape("the reply to #0 was never read: b'1\\n'")):
        with ExpectedProtocol([("OUTP?", "1")]) as link:
            link.write_line("OUTP?")


def test_no_reply_is_silence_a_query_times_out():
    with ExpectedProtocol([("OUTP?", None)], timeout_s=0.02) as link:
        with pytest.raises(LinkTimeout, match="no reply within 0.02 s"):
            link.query("OUTP?")


def test_a_failure_the_code_under_test_caught_is_raised_again_on_leaving():
    with pytest.raises(AssertionError, match=re.escape("command #0: expected b'OUTP OFF\\r\\n'")):
        with ExpectedProtocol([("OUTP OFF", None)]) as link:
            try:
                link.write_line("OUTP ON")
            except Exception:  # noqa: BLE001 - what a careless caller would do
                pass
