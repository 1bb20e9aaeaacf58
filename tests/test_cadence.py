"""A streaming balance's lines dated by its cadence: a scripted transport delivers the lines of
a balance streaming at its rate late and in bursts (a busy PC), with lost lines, a drifting
rate and a real silence; the dates are the times the lines were sent and the fitted Φ is
unbiased, where a stamp taken on arrival bends m(t) (issue 34: Φ −12 % to −16 % at load 3-6)."""

from __future__ import annotations

import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from labflux.analysis.flux import fit_flux
from labflux.analysis.quality import timing_findings
from labflux.drivers.balance_stream import StampedBalance, WeightReply
from labflux.drivers.cadence import cadence_dated
from labflux.drivers.errors import LinkTimeout
from labflux.rigspec import QualitySpec

PERIOD_S = 0.1
FLUX_KG_S = 4e-3
N_LINES = 1200  # a 120 s acquisition at 10 lines a second


def _sent(n=N_LINES, seed=0, drift=0.0):
    """Send times on the balance's grid (its period ``drift`` off the configured one) and the
    pan's mass then (grains at FLUX_KG_S, reading noise)."""
    rng = np.random.default_rng(seed)
    t = 3.7 + np.arange(n) * PERIOD_S * (1 + drift)
    return t, FLUX_KG_S * (t - t[0]) + rng.normal(0, 2e-5, n)


def _busy_host(sent, seed=0, holdups=8):
    """Arrivals on a busy PC: each line a few ms late (exponential), and ``holdups`` times the
    reader held up for 0.5-4 s, the lines sent meanwhile read in a burst when it wakes."""
    rng = np.random.default_rng(seed + 100)
    n = len(sent)
    arrivals = sent + rng.exponential(0.01, n)
    for start in rng.integers(0, n - 50, holdups):
        end = start + rng.integers(5, 40)
        arrivals[start:end] = np.maximum(arrivals[start:end], sent[end - 1] + 0.005)
    return np.maximum.accumulate(arrivals) + np.arange(n) * 1e-6  # a reader reads in order


def _lines(arrivals, masses):
    return [(float(a), SimpleNamespace(mass_kg=float(m), stable=False)) for a, m in zip(arrivals, masses)]


def _dated(arrivals, masses, **kw):
    timing = []
    out = list(cadence_dated(iter(_lines(arrivals, masses)), PERIOD_S, on_timing=timing.append, **kw))
    return np.array([t for t, _ in out]), np.array([r.mass_kg for _, r in out]), timing[0]


def _relative_bias(t, m):
    fit = fit_flux(t - t[0], m, 2.0)
    return fit.flux_kg_s / FLUX_KG_S - 1, fit.stderr_kg_s / FLUX_KG_S


def test_lines_delivered_late_and_in_bursts_are_dated_when_they_were_sent():
    for seed in range(3):
        sent, m = _sent(seed=seed)
        arrivals = _busy_host(sent, seed)
        dated, masses, timing = _dated(arrivals, m, max_gap_s=1.0)
        assert len(dated) == len(sent) and (masses == m).all()
        offset = dated - sent
        # on the grid, one offset (the least delay), once the first bursts have set it
        assert np.ptp(offset[200:]) < 0.1 * PERIOD_S and np.ptp(offset) < 0.6 * PERIOD_S
        bias, err = _relative_bias(dated, m)
        assert abs(bias) < 3 * err + 1e-4
        assert timing.n_lost == 0 and timing.n_late > 50 and timing.longest_gap_periods > 10
        assert timing.measured_rate_hz == pytest.approx(10.0, rel=1e-3)


def test_lost_lines_leave_their_slots_empty_and_are_counted():
    sent, m = _sent(seed=3)
    keep = np.ones(len(sent), bool)
    keep[np.random.default_rng(3).choice(np.arange(10, len(sent) - 10), 12, replace=False)] = False
    arrivals = sent + np.random.default_rng(4).exponential(0.01, len(sent))
    dated, _, timing = _dated(arrivals[keep], m[keep], max_gap_s=1.0)
    offset = dated - sent[keep]
    # the lines after a lost one keep their slots; where a line came earlier on the grid than
    # any before while a lost slot was held, the lines between are a slot early (within a period)
    on_grid = np.abs(offset - np.median(offset)) < 0.1 * PERIOD_S
    assert on_grid.mean() > 0.95 and np.ptp(offset) < 1.1 * PERIOD_S
    assert timing.n_lost == 12 and timing.n_lines == keep.sum()
    bias, err = _relative_bias(dated, m[keep])
    true_bias, _ = _relative_bias(sent[keep], m[keep])  # the fit's own, for lines lost (timing gate)
    assert abs(bias - true_bias) < err


def test_a_drifting_rate_is_followed_from_the_earliest_arrivals():
    for drift in (0.005, -0.004):  # a balance's crystal is 100 times closer
        sent, m = _sent(seed=5, drift=drift)
        dated, _, timing = _dated(_busy_host(sent, 5), m, max_gap_s=1.0)
        assert timing.measured_rate_hz == pytest.approx(10.0 / (1 + drift), rel=1e-3)
        assert timing.n_lost == 0 and not timing.rate_clamped
        offset = dated - sent
        assert np.ptp(offset[800:]) < 0.1 * PERIOD_S and np.ptp(offset) < 1.5 * PERIOD_S  # followed: on the grid
        bias, err = _relative_bias(dated, _sent(seed=5, drift=drift)[1])
        assert abs(bias) < 3 * err + 1e-3


def test_a_real_silence_is_not_dated_away():
    sent, m = _sent(seed=6)
    keep = np.ones(len(sent), bool)
    keep[600:605] = False  # the balance sent nothing for half a second, then streams on at its rate
    arrivals = sent + np.random.default_rng(6).exponential(0.005, len(sent))
    dated, _, timing = _dated(arrivals[keep], m[keep], max_gap_s=1.0)
    assert np.ptp(dated - sent[keep]) < 0.1 * PERIOD_S
    assert timing.n_lost == 5
    with pytest.raises(LinkTimeout, match="fell silent for 1.6"):  # a hole beyond max_gap_s is a fault
        keep[600:615] = False
        _dated(arrivals[keep], m[keep], max_gap_s=1.0)
    # at the stream's very end too (the lines after it, on time, are all there is)
    with pytest.raises(LinkTimeout, match="fell silent for 3.1"):
        _dated(np.delete(arrivals[:90], range(40, 70)), m[:60], max_gap_s=1.0)
    # a hold-up at the very end is no silence: its burst is the last lines, dated back
    late = arrivals[:90].copy()
    late[60:] = late[-1] + 1e-6 * np.arange(30)
    dated, _, timing = _dated(late, m[:90], max_gap_s=1.0)
    assert np.ptp(dated - sent[:90]) < 0.1 * PERIOD_S and timing.n_lost == 0


def test_the_timing_gate_names_what_was_seen_and_is_hard_when_the_fit_cannot_be_trusted():
    spec = QualitySpec()
    sent, m = _sent(seed=7)
    assert timing_findings(_dated(sent + 0.003, m)[2], spec) == []  # a quiet host: nothing to say
    (busy,) = timing_findings(_dated(_busy_host(sent, 7), m)[2], spec)
    assert busy.gate == "timing" and not busy.hard
    assert "longest gap between two lines' arrivals was" in busy.text and "line periods" in busy.text
    keep = np.ones(len(sent), bool)
    keep[np.arange(20, len(sent) - 20, 50)] = False  # 2 % of the lines lost: the link's business, not flagged
    assert timing_findings(_dated(sent[keep] + 0.003, m[keep])[2], spec) == []
    keep[np.arange(45, len(sent) - 20, 100)] = False  # 3 % lost: flagged, not hard
    (lost,) = timing_findings(_dated(sent[keep] + 0.003, m[keep])[2], spec)
    assert not lost.hard and "36 of 1200 lines lost or merged (3.0 %)" in lost.text
    # the fit keeps a lost line's mass (the increment over its two intervals): Φ unbiased
    bias, err = _relative_bias(sent[keep], m[keep])
    assert abs(bias) < 3 * err + 1e-4
    keep[np.arange(20, len(sent) - 20, 15)] = False  # 8.5 % lost in all: a link too sick to trust
    (sick,) = timing_findings(_dated(sent[keep] + 0.003, m[keep])[2], spec)
    assert (
        sick.hard
        and "102 of 1200 lines lost or merged (8.5 %)" in sick.text
        and "the fit cannot be trusted" in sick.text
    )
    # a balance set to another rate than the rig file's rate_hz
    (rate,) = timing_findings(_dated(3.7 + np.arange(600) * 0.2, m[:600])[2], spec)
    assert rate.hard and "lines lost" in rate.text
    # the keys are the rig file's
    looser = QualitySpec(timing_gap_periods=100.0)
    assert timing_findings(_dated(_busy_host(sent, 7), m)[2], looser) == []


class _ScriptedLink:
    """A transport whose lines come as the script says: each line is released to the reader at
    its arrival time on a scripted clock (the reader's stamps), the clock moved by the reader."""

    name = "scripted balance"
    timeout_s = 1.0

    def __init__(self, arrivals, masses, clock):
        self.lines = [f"S D {m * 1e3:10.2f} g" for m in masses]
        self.arrivals = list(arrivals)
        self.clock = clock
        self.i = 0
        self._lock = threading.Lock()

    def exchange(self):
        return self._lock

    def write_line(self, line):
        pass

    def read_line_unlocked(self, timeout_s):
        if self.i >= len(self.lines):
            raise LinkTimeout("scripted balance: no reply")
        self.clock.t = self.arrivals[self.i]
        self.i += 1
        return self.lines[self.i - 1]


class _ScriptedClock:
    time_scale = 1.0
    t = 0.0

    def now(self):
        return self.t

    def real_s(self, s):
        return s


class _Balance(StampedBalance):
    def start_stream(self):
        pass

    def parse_line(self, line):
        from labflux.drivers.mtsics import parse_weight

        return parse_weight(line)

    def stop_stream(self, quiet):
        pass

    def weigh_now(self):  # pragma: no cover - not streamed
        return 0.0, WeightReply(0.0, True, "g", "")


@pytest.mark.timeout(60)
def test_a_balance_stream_over_a_busy_host_gives_an_unbiased_flux_and_says_how_its_lines_came():
    sent, m = _sent(seed=8)
    clock = _ScriptedClock()
    link = _ScriptedLink(_busy_host(sent, 8), m, clock)
    balance = _Balance(link, clock, rate_hz=10.0)
    blocks = []
    with pytest.raises(LinkTimeout, match="stopped streaming"):  # the script's end
        for block in balance.stream(1e9):
            blocks.append(block)
    t = np.concatenate([b.t_s for b in blocks])
    mass = np.concatenate([b.mass_kg for b in blocks])
    assert len(t) == len(sent) and np.ptp((t - sent)[200:]) < 0.1 * PERIOD_S
    bias, err = _relative_bias(t, mass)
    assert abs(bias) < 3 * err + 1e-4
    timing = balance.stream_timing
    assert timing is not None and timing.n_lines == len(sent) and timing.n_late > 50
    assert math.isclose(timing.rate_hz, 10.0)


def test_a_host_slower_for_the_streams_last_lines_loses_none_of_them():
    """The last lines of a stream (less than a window of them: no line after them on time to
    tell) all came three periods late, at the balance's cadence: a host that got slower at the
    end, as it had been as late before. No loss is claimed (on the emulated rig at × 50 under
    load the timing gate called "3 of 42 lines lost" hard for this); a real loss there, on a host
    that was never that late, still is."""
    sent, m = _sent(n=42, seed=8)
    arrivals = sent + np.random.default_rng(8).exponential(0.005, 42)
    arrivals[10:14] = sent[13] + 0.3 + 1e-6 * np.arange(4)  # a hold-up of 0.3 s earlier, read in a burst
    arrivals[30:] = sent[30:] + 0.3  # the last 12 lines 3 periods late, at the cadence
    dated, _, timing = _dated(arrivals, m, max_gap_s=1.0)
    assert timing.n_lost == 0 and timing.n_lines == 42
    assert np.ptp(dated - sent) < 0.1 * PERIOD_S
    # the host never more than a few ms late: the last 12 lines a period later are a lost line
    quiet = sent + np.random.default_rng(9).exponential(0.002, 42)
    dated, _, timing = _dated(np.delete(quiet, 29), np.delete(m, 29), max_gap_s=1.0)
    assert timing.n_lost == 1
    assert np.ptp(dated - np.delete(sent, 29)) < 0.1 * PERIOD_S
