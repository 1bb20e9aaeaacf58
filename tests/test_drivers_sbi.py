"""The Sartorius SBI balance: its parser against the manual's formats (and fuzzed), the driver
against the byte-level emulator, and ``labflux instrument balance ... --driver sbi``."""

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labflux.cli import main
from labflux.drivers.emulators.base import PtyServer, TcpServer
from labflux.drivers.emulators.generator import GeneratorEmulator
from labflux.drivers.emulators.mtsics import MtSicsEmulator
from labflux.drivers.emulators.sbi import SbiEmulator
from labflux.drivers.errors import (
    DriverError,
    LinkTimeout,
    SbiBalanceError,
    SbiBusy,
    SbiOverload,
    SbiUnderload,
    WrongInstrument,
)
from labflux.drivers.mtsics import UNITS_KG
from labflux.drivers.sbi import SbiBalance, SbiParseError, format_reading, parse_reading
from labflux.drivers.transport import Transport

pytestmark = pytest.mark.timeout(30)


# -- the parser, on the formats of the manual --------------------------------------------------

@pytest.mark.parametrize("line,mass_kg,stable", [
    ("+   123.56 g  ", 0.12356, True),             # 16-byte reply: sign, space, 8 value, space, 3 unit
    ("+   123.56    ", 0.12356, False),            # blank unit: not stable
    ("-     1.50 g  ", -0.0015, True),
    ("      0.00 g  ", 0.0, True),                 # a space for the sign of zero
    ("+   1.2345 kg ", 1.2345, True),
    ("N     +   123.56 g  ", 0.12356, True),       # 22-byte reply: 6-character identifier first
    ("N     -    12.30    ", -0.0123, False),
    ("G     +  6200.00 g  ", 6.2, True),
    ("+ 12345678 mg ", 12.345678, True),           # all eight value characters used
])
def test_parser_reads_the_manuals_formats(line, mass_kg, stable):
    assert len(line) + 2 in (16, 22)
    r = parse_reading(line)
    assert r.mass_kg == pytest.approx(mass_kg) and r.stable is stable


@pytest.mark.parametrize("line,error", [
    ("+     High    ", SbiOverload), ("+        H    ", SbiOverload),
    ("-      Low    ", SbiUnderload), ("-        L    ", SbiUnderload),
    ("Stat  +     High    ", SbiOverload), ("Stat  -      Low    ", SbiUnderload),
    ("Stat       Err 003    ", SbiParseError),  # 22 characters: too long by two
    ("Stat     Err 003    ", SbiBalanceError), ("     Err 54     "[:14], SbiBalanceError),
    ("         C    ", SbiBusy),
    ("+   123.56 g", SbiParseError),             # 12 characters: cut off
    ("+   123.56 g    ", SbiParseError),         # 16: neither length
    ("*   123.56 g  ", SbiParseError),           # not a sign
    ("+   12a.56 g  ", SbiParseError),
    ("+   123.56 xyz", SbiParseError),           # unknown unit
    ("+  1.2.3.4 g  ", SbiParseError),
    ("12345 +   1.00 g  ", SbiParseError),       # identifier of digits (an 18-character line anyway)
    ("1234  +     1.00 g  ", SbiParseError),
    ("+   123.56 g \x07", SbiParseError),
    ("S S     100.00 g", SbiParseError),         # an MT-SICS line
])
def test_parser_maps_every_other_line_to_a_typed_error(line, error):
    with pytest.raises(error):
        parse_reading(line)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=30))
def test_fuzz_parser_returns_a_reading_or_a_driver_error(text):
    try:
        r = parse_reading(text)
    except DriverError:
        return
    assert r.unit in UNITS_KG or r.unit == ""


@settings(max_examples=300, deadline=None)
@given(value=st.decimals(min_value=-99999, max_value=99999, places=2, allow_nan=False),
       unit=st.sampled_from(["g", "kg", "mg", "ct", "lb", "oz"]), stable=st.booleans(),
       ident=st.sampled_from([None, "N", "G", "T", "Net"]))
def test_fuzz_formatted_readings_parse_back(value, unit, stable, ident):
    line = format_reading(float(value), unit, stable, 2, ident)
    r = parse_reading(line, blank_unit=unit)
    assert r.stable is stable and r.mass_kg == pytest.approx(float(value) * UNITS_KG[unit], abs=1e-12)


# -- the driver over the emulator --------------------------------------------------------------

class Growing:
    """A pan that gains 1 g every reading (grains landing: never stable)."""

    def __init__(self):
        self.n = itertools.count()

    def __call__(self):
        return 0.01 + 1e-3 * next(self.n)


@pytest.fixture(params=[("auto", 16), ("auto", 22), ("manual", 16), ("manual", 22)],
                ids=["auto-16", "auto-22", "manual-16", "manual-22"])
def sbi(request):
    mode, chars = request.param
    emu = SbiEmulator(mass_source=lambda: 0.01234, seed=2, print_mode=mode, line_chars=chars)
    with PtyServer(emu).start() as server:
        yield emu, server.url


def test_driver_identifies_reads_tares_and_streams(sbi):
    emu, url = sbi
    with Transport(url, timeout_s=0.5) as t:
        bal = SbiBalance(t, rate_hz=emu.rate_hz)
        ident = bal.identify()
        assert (ident.model, ident.serial_number, ident.software) == (emu.model, emu.serial_number, emu.software)
        assert (ident.print_mode, ident.line_chars) == (emu.print_mode, emu.line_chars)  # found, not configured
        assert bal.autoprint is (emu.print_mode == "auto")
        assert bal.read().mass_kg == pytest.approx(0.01234 + emu.container_kg, abs=1e-5)
        bal.tare()
        lines = list(bal.lines(1.0))
        assert len(lines) >= 8 and all(abs(r.mass_kg) < 1e-4 for _, r in lines)
        stamps = [t for t, _ in lines]
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        assert not emu._streaming  # the autoprint was stopped again
        assert bal.read().mass_kg == pytest.approx(0.0, abs=1e-4)  # the link is clean after the stream


def test_polled_mode_reads_one_line_per_esc_p():
    emu = SbiEmulator(mass_source=lambda: 0.5, print_mode="manual")
    with PtyServer(emu).start() as server, Transport(server.url, timeout_s=0.5) as t:
        bal = SbiBalance(t, rate_hz=10.0, autoprint=False)
        bal.identify()
        n = emu.commands.count("P")  # identify's one ESC P (finding the print mode)
        lines = list(bal.lines(0.5))
        assert len(lines) >= 4 and emu.commands.count("P") - n == len(lines)


def test_stream_that_goes_quiet_is_a_link_timeout(sbi):
    emu, url = sbi
    if emu.print_mode == "manual":
        emu.faults.silent = True  # manual print: a balance that stops answering ESC P
    emu.stream_stop_after = 5
    with Transport(url, timeout_s=0.3) as t:
        bal = SbiBalance(t, rate_hz=emu.rate_hz)
        with pytest.raises(LinkTimeout, match="stopped streaming" if emu.print_mode == "auto" else None):
            list(bal.lines(3.0))


def test_an_mtsics_balance_is_not_an_sbi_balance():
    with PtyServer(MtSicsEmulator()).start() as server, Transport(server.url, timeout_s=0.3) as t:
        with pytest.raises(WrongInstrument, match="MT-SICS"):
            SbiBalance(t).identify()


# -- the command line --------------------------------------------------------------------------

def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_reads_stable_at_rest_and_says_not_yet_stable_otherwise(capsys, sbi):
    emu, url = sbi  # either print mode, either line length: the driver reads what comes
    rc, out, err = run(capsys, "instrument", "balance", "read", "--driver", "sbi", "--port", url)
    assert rc == 0, err
    assert out.startswith("262.34 g stable") and emu.model in out  # at rest: stable (past a first unstable line)
    emu.mass_source = Growing()
    rc, out, err = run(capsys, "instrument", "balance", "read", "--driver", "sbi", "--port", url,
                       "--timeout-s", "0.3")
    assert rc == 0 and "not yet stable" in out, out


def test_cli_tare_reads_back(capsys, sbi):
    emu, url = sbi
    rc, out, err = run(capsys, "instrument", "balance", "tare", "--driver", "sbi", "--port", url)
    assert rc == 0, err
    assert "now reads 0.00 g" in out


@pytest.mark.parametrize("fault,expected", [
    ("overload", "overloaded (H)"), ("underload", "underloaded (L"), ("silent", "no valid answer"),
    ("garble", "no valid answer"), ("error", "Err 003"),
])
def test_cli_problems_are_one_line_exit_2(capsys, sbi, fault, expected):
    emu, url = sbi
    if fault == "silent":
        emu.faults.silent = True
    elif fault == "garble":
        emu.faults.garble_lines = 10
    elif fault == "error":
        emu.weight_error = "003"
    else:
        setattr(emu, fault, True)
    rc, out, err = run(capsys, "instrument", "balance", "read", "--driver", "sbi", "--port", url, "--timeout-s", "0.3")
    lines = err.strip().splitlines()
    assert rc == 2 and out == "" and len(lines) == 1, err
    assert expected in lines[0] and url in lines[0] and "Traceback" not in err


def test_cli_on_a_port_that_is_not_a_balance(capsys):
    with TcpServer(GeneratorEmulator(model="33522B")).start() as server:
        rc, out, err = run(capsys, "instrument", "balance", "read", "--driver", "sbi", "--port", server.url,
                           "--timeout-s", "0.3")
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "not an SBI balance" in err and "33522B" in err
    with PtyServer(MtSicsEmulator()).start() as server:
        rc, out, err = run(capsys, "instrument", "balance", "read", "--driver", "sbi", "--port", server.url,
                           "--timeout-s", "0.3")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "not an SBI balance" in err


def test_probe_recognises_both_balances_and_a_generator(capsys, sbi):
    emu, url = sbi
    rc, out, _ = run(capsys, "instrument", "probe", "--port", url)
    assert rc == 0 and "SBI balance" in out and emu.model in out
    with PtyServer(MtSicsEmulator()).start() as server:
        rc, out, _ = run(capsys, "instrument", "probe", "--port", server.url)
    assert rc == 0 and "MT-SICS balance" in out
    gen = GeneratorEmulator(model="33522B")
    with TcpServer(gen).start() as server:
        rc, out, _ = run(capsys, "instrument", "probe", "--port", server.url)
    assert rc == 0 and "33522B" in out and not gen.errors


# -- the whole rig with an SBI balance ---------------------------------------------------------

@pytest.mark.timeout(120)
def test_quickstart_over_sbi_gives_the_fluxes_of_mtsics_within_error_bars(tmp_path):
    import math
    from pathlib import Path

    import pandas as pd

    from labflux.backends.hardware_config import load_hardware_config
    from labflux.sim.emulated_rig import EmulatedRig

    summaries = {}
    for balance in ("mtsics", "sbi"):
        # autoprint: at × 25 a line period is 4 ms of wall time, shorter than an ESC P round trip;
        # at × 50 a busy machine (the suite's four workers beside other work) bent the fit by 10 %
        with EmulatedRig(time_scale=25.0, seed=4, balance=balance, sbi_print="auto") as emu:
            rig = emu.write_rig(tmp_path / f"{balance}.toml")
            assert load_hardware_config(rig).balance.driver == balance
            out = tmp_path / balance
            assert main(["run", "quickstart", "--backend", "hardware", "--rig", str(rig), "--out", str(out),
                         "--acquisition-s", "10", "--repeats", "2", "--quiet"]) == 0
            assert not emu.generator.state.output
            if balance == "sbi":
                assert "P" in emu.balance.commands and "T" in emu.balance.commands  # autoprint and tare over SBI bytes
        summaries[balance] = pd.read_csv(next(Path(out).iterdir()) / "summary.csv")
    mt, sbi = summaries["mtsics"], summaries["sbi"]
    assert len(mt) == len(sbi) == 4  # three drives and the Φ0 reference
    rel_var = float((((mt["flux_std_kg_s"] / mt["flux_kg_s"]) ** 2 + (sbi["flux_std_kg_s"] / sbi["flux_kg_s"]) ** 2) / 2).mean())
    for (_, a), (_, b) in zip(mt.iterrows(), sbi.iterrows()):
        assert a["frequency_hz"] == b["frequency_hz"]
        sem = a["flux_kg_s"] * math.sqrt(rel_var)
        assert abs(a["flux_kg_s"] - b["flux_kg_s"]) <= 3 * sem, (a["frequency_hz"], a["flux_kg_s"], b["flux_kg_s"])
    assert sbi["flux_kg_s"].iloc[0] < 0.5 * sbi["flux_kg_s"].iloc[2]  # the physics, not a constant


# -- what a person is told ------------------------------------------------------------------------

def test_probe_says_what_it_found_the_print_menu_set_to(capsys, tmp_path):
    from labflux.sim.emulated_rig import EmulatedRig

    for mode, chars, says in (("manual", 16, "prints manually"), ("auto", 22, "prints automatically")):
        with EmulatedRig(balance="sbi", sbi_print=mode, sbi_format=chars) as emu:
            rig = emu.write_rig(tmp_path / f"{mode}.toml")
            rc, out, err = run(capsys, "instrument", "--rig", str(rig), "probe")
        line = next(x for x in out.splitlines() if x.startswith("[balance]"))
        assert says in line and f"{chars}-character lines" in line and "rig file says" not in line, line
        # the CP's factory 1200 baud 7O1 carries 7.5 lines of 16 characters a second, 5.5 of 22
        assert f"at most {1200 / 10 / chars:.1f} lines a second, fewer than rate_hz = 10" in line, line
    with EmulatedRig(balance="sbi", sbi_print="auto") as emu:  # a rig file that says otherwise: said, and it works
        rig = emu.write_rig(tmp_path / "wrong.toml")
        rig.write_text(rig.read_text().replace("autoprint = true", "autoprint = false"))
        rc, out, err = run(capsys, "instrument", "--rig", str(rig), "probe")
    assert "prints automatically" in out and "the rig file says autoprint = false" in out


def test_sbi_driver_against_an_mtsics_balance_says_so_once(capsys):
    with PtyServer(MtSicsEmulator()).start() as server:
        rc, out, err = run(capsys, "instrument", "balance", "read", "--driver", "sbi", "--port", server.url,
                           "--timeout-s", "0.3")
    assert rc == 2 and err.count("not an SBI balance") == 1, err


def test_a_balance_that_prints_nothing_yet_is_still_identified():
    """Manual print "at stability" on a pan still settling: no line to identify's ESC P in time.
    The balance is identified, the print mode said not found, the rig file's setting kept."""
    emu = SbiEmulator(mass_source=lambda: 0.5, print_mode="manual")
    emu.refuse = {"P"}  # ESC P answered by nothing (as a balance waiting for stability)
    with PtyServer(emu).start() as server, Transport(server.url, timeout_s=0.3) as t:
        bal = SbiBalance(t, rate_hz=10.0, autoprint=True)
        ident = bal.identify()
    assert ident.model == emu.model and ident.print_mode == "" and bal.autoprint is True
    assert "print mode not found" in ident.describe()
