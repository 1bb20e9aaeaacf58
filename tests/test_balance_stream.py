"""A streaming balance's lines dated by the rig clock: a reader held up reads a burst of lines
sent meanwhile, and each is dated back to when it was sent; a balance that falls silent
leaves a hole, which is a fault (a hole's mass lands in one increment, which the estimator
takes for a bump on the pan and drops: a biased Φ)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from labflux.analysis.flux import fit_flux
from labflux.drivers.balance_stream import mass_blocks
from labflux.drivers.cadence import cadence_dated
from labflux.drivers.errors import LinkTimeout

PERIOD_S = 0.1
FLUX_KG_S = 4e-3


def _stream(n=1200, seed=0):
    """Lines sent every PERIOD_S with the pan's mass then (arrival == sending time)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * PERIOD_S
    m = FLUX_KG_S * t + rng.normal(0, 2e-5, n)
    return t, m


def _lines(arrivals, masses):
    return [(float(a), SimpleNamespace(mass_kg=float(m), stable=False)) for a, m in zip(arrivals, masses)]


def test_a_held_up_reader_has_its_burst_dated_back_to_when_the_lines_were_sent():
    sent, m = _stream()
    arrivals = sent.copy()
    arrivals[500:540] = sent[539] + 1e-4 * np.arange(40)  # the reader held up 4 s: 40 lines read at once
    dated = np.array([t for t, _ in cadence_dated(iter(_lines(arrivals, m)), PERIOD_S, max_gap_s=1.0, window_s=10.0)])
    assert len(dated) == len(sent)
    assert np.max(np.abs(dated - sent)) < 0.05 * 40 * PERIOD_S  # within the assumed period's 2 % over the burst
    # the arrival stamps bias the fit; the dated ones do not
    biased = fit_flux(arrivals, m, 2.0)
    fit = fit_flux(dated, m, 2.0)
    assert abs(fit.flux_kg_s - FLUX_KG_S) < 3 * fit.stderr_kg_s
    assert abs(biased.flux_kg_s - FLUX_KG_S) > 10 * fit.stderr_kg_s


def test_a_silent_balance_leaves_a_hole_that_is_a_fault():
    sent, m = _stream()
    keep = np.ones(len(sent), bool)
    keep[500:520] = False  # 2 s without a line, then the stream goes on at its rate
    lines = _lines(sent[keep], m[keep])
    with pytest.raises(LinkTimeout, match="fell silent for 2.1"):
        list(cadence_dated(iter(lines), PERIOD_S, max_gap_s=1.0, window_s=10.0))
    # not dated away: the lines after the hole keep their times
    dated = [t for t, _ in cadence_dated(iter(lines), PERIOD_S, window_s=10.0)]
    assert dated == pytest.approx(list(sent[keep]), abs=1e-12)
    # the fit keeps the hole's mass (its increment judged per interval); the hole is a fault
    # for the link's sake (a balance silent that long was not heard), not the fit's
    hole = fit_flux(sent[keep], m[keep], 2.0)
    assert hole.n_outliers == 0 and abs(hole.flux_kg_s - FLUX_KG_S) < 3 * hole.stderr_kg_s


def test_the_stream_is_closed_when_a_hole_stops_it():
    closed = []

    def lines():
        try:
            yield from _lines([0.0, 0.1, 5.0, 5.1], [0, 0, 0, 0])
        finally:
            closed.append(True)

    with pytest.raises(LinkTimeout):
        list(cadence_dated(lines(), PERIOD_S, max_gap_s=1.0, window_s=0.1))
    assert closed == [True]


def test_lines_held_for_dating_are_handed_on_before_a_stream_error():
    def lines():
        yield from _lines(np.arange(30) * PERIOD_S, np.arange(30) * 1e-3)
        raise LinkTimeout("balance: no reply within 1 s")

    got = []
    with pytest.raises(LinkTimeout, match="no reply"):
        for block in mass_blocks(cadence_dated(lines(), PERIOD_S, max_gap_s=1.0, window_s=10.0), chunk_s=1.0):
            got.extend(block.mass_kg)
    assert got == pytest.approx(list(np.arange(30) * 1e-3))  # every line before the fault is data (the .part)
