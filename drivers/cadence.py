"""A streaming balance's lines dated by the balance's own cadence, not by when they arrived.

A balance streams at its configured output rate: line k leaves it at t0 + k·T. The host
stamps each line on arrival, and an arrival is never before the send, so the earliest
arrivals (the lower envelope of arrival − k·T) say where the balance's line grid lies; every
other arrival is later by the host's delay (a reader held up, a busy machine, a serial
buffer read in a burst), which a stamp taken on arrival adds to m(t) and a fit takes for a
slower flow (at load 3-6, 12-16 % low over the emulators).

``CadenceDater`` gives each line its slot k on that grid and dates it t0 + k·T:

- lines take consecutive slots, as a balance sends them (a serial stream keeps its lines; a
  reader held up reads them late, in a burst, in order);
- a line is lost (a real silence of the balance, lines dropped or merged into one on the
  way) when every line held after it (``window_s`` of rig time) came at least a period later
  on the grid than the lines before: the least delay of the lines after it, in whole periods,
  is the number of slots left empty before it (a hold-up is not a loss: the lines after its
  burst come on time again; a loss is: they never do); the stream's last lines, less than a
  window of them, show a loss only by a delay longer than any dated line came late (a host
  that got slower at the end delays them all the same);
- T is the configured period, corrected for the balance's drift: the slope of the lower
  convex hull of (slot, arrival) of the lines dated so far that came on time (less than
  ``LATE_PERIODS`` after their slot: a burst says nothing of the rate) about their mean slot
  (the chord between its vertices half their span apart), once they span ``DRIFT_SPAN_LINES``
  (the chord's error times the span stays about the spread of the least delays: slots do not
  slip; a drift of 0.5 % slips half a slot before it is followed);
  followed within ``MAX_DRIFT_FRACTION`` of the configured period (``rate_clamped`` beyond);
- t0 is the envelope: min(arrival − k·T) over the dated lines (their hull) and those held (it
  only moves earlier: a line came earlier on the grid than any before; a move that reaches
  lines already dated is ``regrid_periods``).

Two dated lines more than ``max_gap_s`` apart are a hole in m(t) and raise ``LinkTimeout``.
``timing()`` says what was seen (``hal.StreamTiming``): lines lost, lines that came late,
the longest gap between two arrivals, the rate measured, how far the grid had to move lines
already dated. ``tests/test_cadence.py`` shows the dates and the fitted Φ unbiased for lines
delivered late, in bursts, with lost lines, a drifting rate and a real silence.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

from labflux.drivers.errors import LinkTimeout
from labflux.hal import StreamTiming

R = TypeVar("R")

#: how long a line is held before it is dated (rig seconds): the lines after it within it say
#: whether lines were lost before it
WINDOW_S = 5.0
#: the lines after a loss come on the grid up to this much earlier than the least delay before
#: it (periods): a slot is lost when every line after it came at least 1 − this much later
LOSS_TOLERANCE_PERIODS = 0.25
#: a dated line this many periods or more after its slot came late (in a burst): it says
#: nothing of the balance's rate
LATE_PERIODS = 0.5
#: a line the grid's move would date at or before the line before it is dated this many
#: periods after it (m(t)'s times increase; the move is in ``regrid_periods``)
MIN_STEP_PERIODS = 0.5
#: the dated lines' span (line periods) from which the hull's slope corrects the period
DRIFT_SPAN_LINES = 100
#: the most the period is followed away from the configured one (a fraction): a balance this
#: far off its rate_hz has another rate set than the rig file says
MAX_DRIFT_FRACTION = 0.02


class CadenceDater(Generic[R]):
    """Lines in (``push(arrival, reply)``), dated lines out, ``window_s`` of lines late;
    ``finish()`` dates the rest. See the module's docstring."""

    def __init__(
        self,
        period_s: float,
        window_s: float = WINDOW_S,
        max_gap_s: float = math.inf,
        name: str = "balance",
        max_drift_fraction: float = MAX_DRIFT_FRACTION,
    ):
        if not period_s > 0:
            raise ValueError(f"a line period must be > 0, not {period_s}")
        self.nominal_s = float(period_s)
        self.period_s = float(period_s)  #: the period the grid follows now
        self.window_s = max(float(window_s), self.nominal_s)
        self.max_gap_s = max_gap_s
        self.name = name
        self.max_drift_fraction = max_drift_fraction
        #: [slot, arrival, reply] of the lines not dated yet, slots consecutive but for losses found
        self._held: collections.deque[list] = collections.deque()
        #: lower convex hull of (slot, arrival) of the dated lines that came on time
        self._hull: list[tuple[int, float]] = []
        self._t0: float | None = None
        self._first_slot: int | None = None
        self._last_slot: int | None = None
        self._last_t: float | None = None
        self._slot_sum = 0.0  #: of the lines on time (the hull's)
        self._on_time = 0
        self._last_arrival: float | None = None
        self._measured_s = self.nominal_s
        # what was seen
        self.n_lines = 0
        self.n_late = 0
        self._latest_s = 0.0
        self._longest_gap_s = 0.0
        self._regrid_s = 0.0
        self._clamped = False

    # -- lines in, dated lines out ----------------------------------------------------------------

    def push(self, arrival: float, reply: R) -> list[tuple[float, R]]:
        """Take one line stamped on arrival; return the lines now dated (oldest first)."""
        if self._last_arrival is not None:
            self._longest_gap_s = max(self._longest_gap_s, arrival - self._last_arrival)
        self._last_arrival = arrival
        if self._held:
            slot = self._held[-1][0] + 1
        else:
            slot = 0 if self._last_slot is None else self._last_slot + 1
        self._held.append([slot, arrival, reply])
        low = arrival - slot * self.period_s
        if self._t0 is None or low < self._t0:
            self._regrid(low)
        out: list[tuple[float, R]] = []
        while self._held and arrival - self._held[0][1] >= self.window_s:
            out.append(self._date())
        return out

    def finish(self) -> list[tuple[float, R]]:
        """The lines still held, dated (the stream has ended)."""
        out: list[tuple[float, R]] = []
        while self._held:
            out.append(self._date(ending=True))
        return out

    def drop_held(self) -> None:
        self._held.clear()

    def timing(self) -> StreamTiming:
        slots = 0 if self._first_slot is None or self._last_slot is None else self._last_slot - self._first_slot + 1
        return StreamTiming(
            rate_hz=1.0 / self.nominal_s,
            measured_rate_hz=1.0 / self._measured_s,
            n_lines=self.n_lines,
            n_lost=max(0, slots - self.n_lines),
            n_late=self.n_late,
            longest_gap_periods=self._longest_gap_s / self.nominal_s,
            latest_periods=self._latest_s / self.nominal_s,
            regrid_periods=self._regrid_s / self.nominal_s,
            rate_clamped=self._clamped,
        )

    # -- the grid ----------------------------------------------------------------------------------

    def _lost_before_oldest(self, ending: bool = False) -> int:
        """Slots left empty before the oldest held line: the least delay on the grid of the lines
        held from it on, in whole periods (every one of them came that much later than the grid
        of the lines before: lines were lost, not held up). ``ending``: the lines held are the
        stream's last, less than a window of them: a delay no longer than the latest any dated
        line came (the host's own lateness) is no evidence of a loss (a host that got slower for
        the stream's last lines delays them all the same)."""
        assert self._t0 is not None
        period = self.period_s
        least = min(a - k * period for k, a, _ in self._held) - self._t0
        if ending and least <= self._latest_s:
            return 0
        return max(0, math.floor(least / period + LOSS_TOLERANCE_PERIODS))

    def _envelope(self) -> float:
        """t0: the earliest arrival less its slot's periods, over the dated lines (the lowest of
        a line over points lies on their lower hull) and the lines held (a new period: the
        drift followed)."""
        period = self.period_s
        t0 = min((a - k * period for k, a in self._hull), default=math.inf)
        for k, a, _ in self._held:
            t0 = min(t0, a - k * period)
        return t0

    def _regrid(self, t0: float) -> None:
        """Use the grid ``t0`` (with ``period_s``), noting how far it moves the last dated line."""
        if self._last_slot is not None and self._last_t is not None:
            self._regrid_s = max(self._regrid_s, abs(t0 + self._last_slot * self.period_s - self._last_t))
        self._t0 = t0

    def _date(self, ending: bool = False) -> tuple[float, R]:
        """The oldest held line, dated. ``ending``: the stream has ended; the lines left from the
        oldest on show a loss only when they came at the balance's cadence (spread over at
        least half their periods: a real silence, then lines on time), not in a burst (a
        hold-up at the very end leaves its last lines late, with no line after it on time)."""
        held = self._held
        bursting = ending and held[-1][1] - held[0][1] < 0.5 * (len(held) - 1) * self.period_s
        lost = 0 if bursting or (ending and len(held) < 2) else self._lost_before_oldest(ending)
        if lost:
            for line in self._held:
                line[0] += lost
        slot, arrival, reply = self._held.popleft()
        assert self._t0 is not None
        t = self._t0 + slot * self.period_s
        if self._last_t is not None and t <= self._last_t:  # the grid moved back past it (regrid: said)
            t = self._last_t + MIN_STEP_PERIODS * self.period_s
        if self._last_t is not None and t - self._last_t > self.max_gap_s:
            raise LinkTimeout(
                f"{self.name}: the balance fell silent for {t - self._last_t:.2f} s of rig time "
                f"(more than {self.max_gap_s:g} s between two lines); the stream has a hole"
            )
        self.n_lines += 1
        late_s = arrival - t
        if late_s > self.nominal_s:
            self.n_late += 1
        self._latest_s = max(self._latest_s, late_s)
        if self._first_slot is None:
            self._first_slot = slot
        self._last_slot, self._last_t = slot, t
        if late_s < LATE_PERIODS * self.nominal_s:  # a burst's lines say nothing of the rate
            self._slot_sum += slot
            self._on_time += 1
            self._hull_add(slot, arrival)
            self._follow_drift()
        return t, reply

    def _hull_add(self, k: int, a: float) -> None:
        hull = self._hull
        while len(hull) >= 2:
            (k1, a1), (k2, a2) = hull[-2], hull[-1]
            if (k2 - k1) * (a - a1) - (a2 - a1) * (k - k1) > 0:  # a left turn: still convex
                break
            hull.pop()
        hull.append((k, a))

    def _follow_drift(self) -> None:
        """The period from the hull about the on-time lines' mean slot, once they span enough:
        the chord between its vertices half the span apart around the mean (a single short
        edge's slope is as uncertain as the delays at its two ends over its length)."""
        hull = self._hull
        span = hull[-1][0] - hull[0][0]
        if span < DRIFT_SPAN_LINES:
            return
        mean = self._slot_sum / self._on_time
        half = span / 4
        k1, a1 = max((v for v in hull if v[0] <= mean - half), default=hull[0])
        k2, a2 = min((v for v in hull if v[0] >= mean + half), default=hull[-1])
        if k2 - k1 < DRIFT_SPAN_LINES / 2:
            k1, a1 = hull[0]
            k2, a2 = hull[-1]
        measured = (a2 - a1) / (k2 - k1)
        self._measured_s = measured
        lo, hi = self.nominal_s * (1 - self.max_drift_fraction), self.nominal_s * (1 + self.max_drift_fraction)
        if not lo <= measured <= hi:
            self._clamped = True
        period = min(max(measured, lo), hi)
        if period != self.period_s:
            self.period_s = period
            self._regrid(self._envelope())


def cadence_dated(
    lines: Iterator[tuple[float, R]],
    period_s: float,
    max_gap_s: float = math.inf,
    name: str = "balance",
    window_s: float = WINDOW_S,
    on_timing: Callable[[StreamTiming], None] | None = None,
) -> Iterator[tuple[float, R]]:
    """Arrival-stamped lines of a balance streaming every ``period_s`` (nominal), dated by its
    cadence (``CadenceDater``), ``window_s`` of lines late (all of them when the stream ends).
    A failing stream's lines are handed on before its error. ``on_timing`` is told what was
    seen when the stream ends, however it ends."""
    dater: CadenceDater[R] = CadenceDater(period_s, window_s, max_gap_s, name)
    try:
        try:
            for arrival, reply in lines:
                yield from dater.push(arrival, reply)
        except Exception:  # the stream failed: what arrived before is still data (the attempt's .part)
            try:
                yield from dater.finish()
            except LinkTimeout:
                dater.drop_held()
            raise
        yield from dater.finish()
    finally:  # a hole, or the consumer stopping: the stream is cancelled now, not when collected
        close = getattr(lines, "close", None)
        if close is not None:
            close()
        if on_timing is not None:
            on_timing(dater.timing())


def arrival_dated(
    lines: Iterator[tuple[float, R]], max_gap_s: float = math.inf, name: str = "balance"
) -> Iterator[tuple[float, R]]:
    """Lines dated on arrival (a polled balance: each reading taken when asked, no cadence);
    two more than ``max_gap_s`` apart raise ``LinkTimeout`` (a hole)."""
    last = None
    try:
        for t, reply in lines:
            if last is not None and t - last > max_gap_s:
                raise LinkTimeout(
                    f"{name}: the balance fell silent for {t - last:.2f} s of rig time "
                    f"(more than {max_gap_s:g} s between two lines); the stream has a hole"
                )
            last = t
            yield t, reply
    finally:
        close = getattr(lines, "close", None)
        if close is not None:
            close()
