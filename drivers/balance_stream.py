"""What every streaming balance driver shares: lines stamped with the rig clock the moment
they arrive (MT-SICS ``SIR``, SBI autoprint), and those lines gathered into ``MassBlock``s.

A reader thread stamps each line on arrival, so the stamps stay right while the consumer is
busy between lines (the runner reads the accelerometers between chunks). A reader that was
itself held up (the process descheduled, another thread holding the interpreter) reads the
lines sent meanwhile in a burst, each stamped late; ``restamped`` gives each line the latest
time it can have been sent (no later than any later line's arrival less the line periods
between them), which undoes a hold-up without hiding a real silence (after one the lines come
back at the line rate, not in a burst). A silence longer than ``max_gap_s`` of rig time
between two lines is a fault (``LinkTimeout``): the stream has a hole the repeat cannot keep.
"""

from __future__ import annotations

import collections
import math
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from labflux.drivers.clock import or_wall
from labflux.drivers.errors import LinkTimeout
from labflux.hal import MassBlock, MassReading


@dataclass(frozen=True)
class WeightReply:
    """A parsed weight line, as both balance drivers parse one: value in kg, stability, and
    what the balance printed."""

    mass_kg: float
    stable: bool
    unit: str
    text: str


#: a line's parsed reply, as the generic stream helpers hand it on
R = TypeVar("R")


class StampedBalance:
    """What a balance driver whose lines carry no time shares: the rig clock that stamps
    them, its configured line rate, ``read`` from ``weigh_now``, ``lines`` (the stream, each
    line stamped on arrival) and ``stream`` from them. A subclass supplies ``identify``,
    ``weigh_now``, ``tare``, and the stream's protocol: ``start_stream`` (the command that
    starts it), ``parse_line`` and ``stop_stream(quiet)`` (stop it and drain the lines in
    flight; errors raised unless ``quiet``).

    ``stream_gap_s``: wall seconds of silence after which the reader gives up on a stream (the
    link's read timeout); ``max_gap_s``: rig seconds between two lines' (restamped) times
    beyond which the stream has a hole (default ``MAX_GAP_PERIODS`` line periods).
    """

    def __init__(
        self,
        transport,
        clock=None,
        rate_hz: float = 10.0,
        capacity_kg: float | None = None,
        readability_kg: float = 1e-5,
        stream_gap_s: float | None = None,
        max_gap_s: float | None = None,
    ):
        self.transport = transport
        self.clock = or_wall(clock)
        self.rate_hz = float(rate_hz)
        self.capacity_kg = capacity_kg if capacity_kg is not None else math.nan
        self.readability_kg = readability_kg
        self.stream_gap_s = stream_gap_s if stream_gap_s is not None else max(5.0 / self.rate_hz, transport.timeout_s)
        self.max_gap_s = max_gap_s if max_gap_s is not None else MAX_GAP_PERIODS / self.rate_hz
        self.identity: object | None = None  #: the subclass's identity reply, once identified

    # -- what a subclass supplies --------------------------------------------------------------

    def weigh_now(self) -> tuple[float, WeightReply]:  # pragma: no cover - interface
        raise NotImplementedError

    def start_stream(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def parse_line(self, line: str) -> WeightReply:  # pragma: no cover - interface
        raise NotImplementedError

    def stop_stream(self, quiet: bool) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _now(self) -> float:
        return self.clock.now()

    def quiet_s(self, periods: float = 3.0) -> float:
        """Wall seconds of silence that end a stream being stopped: ``periods`` line periods
        on the rig's clock (a sped-up emulated clock: fewer wall seconds), at least
        ``QUIET_WALL_S`` (the reader's own scheduling), at most ``stream_gap_s``."""
        rig_s = periods / self.rate_hz
        wall_s = self.clock.real_s(rig_s)
        return min(self.stream_gap_s, max(wall_s, QUIET_WALL_S))

    def read(self) -> MassReading:
        t, w = self.weigh_now()
        return MassReading(t, w.mass_kg, w.stable)

    def lines(self, duration_s: float) -> Iterator[tuple[float, WeightReply]]:
        """(arrival time, reply) per line for ``duration_s`` of rig time, stamped on arrival
        (``stamped_lines``); the stream is stopped at the end, on any error, or when the
        consumer stops (the generator closed)."""
        with self.transport.exchange():
            self.start_stream()
            ok = False
            try:
                yield from stamped_lines(
                    self.transport,
                    self._now,
                    self.stream_gap_s,
                    duration_s,
                    self.parse_line,
                    name=f"{type(self).__name__}-stream",
                )
                ok = True
            finally:
                self.stop_stream(quiet=not ok)

    def stream(self, duration_s: float, chunk_s: float = 1.0) -> Iterator[MassBlock]:
        # a hold-up is wall time: on a sped-up (emulated) clock it spans more rig seconds
        window_s = max(RESTAMP_WINDOW_S, RESTAMP_WINDOW_WALL_S * getattr(self.clock, "time_scale", 1.0))
        lines = restamped(self.lines(duration_s), 1.0 / self.rate_hz, self.max_gap_s, self.transport.name, window_s)
        return mass_blocks(lines, chunk_s)


def line_rate_limit_hz(transport, line_chars: int) -> float | None:
    """The most lines a second a serial line carries at the transport's settings (start bit,
    data bits, parity bit, stop bits a character), for lines of ``line_chars`` bytes with
    CR LF; None for a link that is not a serial line (a socket, USB, GPIB)."""
    url = str(getattr(transport, "url", ""))
    s = getattr(transport, "settings", None)
    if s is None or url.startswith(("socket://", "rfc2217://", "TCPIP", "USB", "GPIB", "loop://")):
        return None
    bits = 1 + s.bytesize + (s.parity != "N") + s.stopbits
    return s.baudrate / bits / line_chars


#: the least wall time of silence taken for a stopped stream (``StampedBalance.quiet_s``)
QUIET_WALL_S = 0.05
#: a stream's hole: more than this many line periods between two lines (rig time)
MAX_GAP_PERIODS = 10
#: how far ahead ``restamped`` looks for the arrivals that date a line: rig seconds, and wall
#: seconds (a stream's ``restamped`` window is the longer of the two on the rig's clock)
RESTAMP_WINDOW_S = 2.0
RESTAMP_WINDOW_WALL_S = 0.25
#: the line period ``restamped`` assumes, as a fraction of the nominal one: a balance up to
#: this much faster than its nominal rate is never dated early
RESTAMP_PERIOD_FRACTION = 0.98


def restamped(
    lines: Iterator[tuple[float, R]],
    period_s: float,
    max_gap_s: float = math.inf,
    name: str = "balance",
    window_s: float = RESTAMP_WINDOW_S,
) -> Iterator[tuple[float, R]]:
    """Arrival-stamped lines of a fixed-rate stream, each dated the latest time it can have
    been sent: ``min(arrival_j − (j − i)·P)`` over the line itself and the lines arriving in the
    next ``window_s`` (``P``: ``RESTAMP_PERIOD_FRACTION`` of ``period_s``). Lines come out
    ``window_s`` of lines late (all of them when the stream ends). Two
    dated lines more than ``max_gap_s`` apart raise ``LinkTimeout``."""
    p = RESTAMP_PERIOD_FRACTION * period_s
    window = max(1, int(math.ceil(window_s / period_s)))
    held: collections.deque = collections.deque()  # (index, arrival, reply) not yet dated
    #: (index, arrival − index·P), increasing: the window's minimum first
    lows: collections.deque = collections.deque()
    previous = None  # the last line's date

    def date(i, reply):
        nonlocal previous
        while lows[0][0] < i:
            lows.popleft()
        t = lows[0][1] + i * p
        if previous is not None and t - previous > max_gap_s:
            raise LinkTimeout(
                f"{name}: the balance fell silent for {t - previous:.2f} s of rig time "
                f"(more than {max_gap_s:g} s between two lines); the stream has a hole"
            )
        previous = t
        return t, reply

    try:
        try:
            for j, (arrival, reply) in enumerate(lines):
                b = arrival - j * p
                while lows and lows[-1][1] >= b:
                    lows.pop()
                lows.append((j, b))
                held.append((j, reply))
                if len(held) >= window:
                    yield date(*held.popleft())
        except Exception:  # the stream failed: what arrived before is still data (the attempt's .part)
            try:
                while held:
                    yield date(*held.popleft())
            except LinkTimeout:
                pass
            raise
        while held:
            yield date(*held.popleft())
    finally:  # a hole, or the consumer stopping: the stream is cancelled now, not when collected
        close = getattr(lines, "close", None)
        if close is not None:
            close()


def stamped_lines(
    transport,
    now: Callable[[], float],
    gap_s: float,
    duration_s: float,
    parse: Callable[[str], R],
    name: str = "balance-stream",
) -> Iterator[tuple[float, R]]:
    """(arrival time, ``parse(line)``) per line for ``duration_s`` of rig time, for a stream
    the caller has started and will stop (holding ``transport.exchange()`` throughout).
    Silence longer than ``gap_s`` raises ``LinkTimeout`` ("stopped streaming")."""
    arrivals: queue.Queue = queue.Queue()
    stop = threading.Event()

    def reader():
        try:
            while not stop.is_set():
                line = transport.read_line_unlocked(gap_s)
                arrivals.put((now(), line, None))
        except Exception as exc:  # noqa: BLE001 - handed to the consumer
            arrivals.put((now(), None, exc))

    thread = threading.Thread(target=reader, name=name, daemon=True)
    thread.start()
    t_end = now() + duration_s
    try:
        while True:
            t, line, exc = arrivals.get()
            if exc is not None:
                if isinstance(exc, LinkTimeout):
                    raise LinkTimeout(f"{transport.name}: balance stopped streaming ({exc})") from exc
                raise exc
            yield t, parse(line)
            if t >= t_end:
                break
    finally:
        stop.set()
        thread.join(gap_s + 1.0)


def mass_blocks(lines: Iterator[tuple[float, WeightReply]], chunk_s: float) -> Iterator[MassBlock]:
    """Stamped weight replies (each with ``mass_kg`` and ``stable``) in blocks of ``chunk_s``; a
    failing stream's last lines come as a block before its error."""
    t_buf: list[float] = []
    m_buf: list[float] = []
    s_buf: list[bool] = []
    chunk_start = None
    try:
        for t, reply in lines:
            if chunk_start is None:
                chunk_start = t
            t_buf.append(t)
            m_buf.append(reply.mass_kg)
            s_buf.append(reply.stable)
            if t - chunk_start >= chunk_s:
                yield MassBlock(np.array(t_buf), np.array(m_buf), np.array(s_buf, dtype=bool))
                t_buf, m_buf, s_buf = [], [], []
                chunk_start = None
    except Exception:  # the lines before a fault are handed on first
        if t_buf:
            yield MassBlock(np.array(t_buf), np.array(m_buf), np.array(s_buf, dtype=bool))
        raise
    if t_buf:
        yield MassBlock(np.array(t_buf), np.array(m_buf), np.array(s_buf, dtype=bool))
