"""What every streaming balance driver shares: lines stamped with the rig clock the moment
they arrive (MT-SICS ``SIR``, SBI autoprint), dated by the balance's own cadence, and
gathered into ``MassBlock``s.

A reader thread stamps each line on arrival, so the consumer's own pauses (the runner reads
the accelerometers between chunks) cost nothing. A reader that was itself held up (the process
descheduled, another thread holding the interpreter, a busy PC) reads the lines sent meanwhile
late and in a burst; ``drivers.cadence`` dates each line by its slot on the balance's line
grid (its configured rate, the drift and the grid's place from the earliest arrivals), so
neither a late line nor a burst bends m(t), and says how the lines came (``stream_timing``:
lines lost, late, the longest gap; the runner's timing gate reads it). A silence longer than
``max_gap_s`` of rig time between two lines is a fault (``LinkTimeout``): the stream has a
hole the repeat cannot keep.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from labflux.drivers.cadence import arrival_dated, cadence_dated
from labflux.drivers.clock import or_wall
from labflux.drivers.errors import LinkTimeout
from labflux.hal import MassBlock, MassReading, StreamTiming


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
    link's read timeout); ``max_gap_s``: rig seconds between two lines' (dated) times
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
        #: how the last stream's lines came against the balance's cadence (None: none yet, or polled)
        self.stream_timing: StreamTiming | None = None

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

    #: the lines come at the balance's own cadence (a stream it sends); False: each line is
    #: a reading taken when asked (polled), dated on arrival
    cadenced = True

    def stream(self, duration_s: float, chunk_s: float = 1.0) -> Iterator[MassBlock]:
        """``lines`` for ``duration_s`` in ``MassBlock``s of ``chunk_s``, each line dated by the
        balance's cadence (``drivers.cadence``); ``stream_timing`` then says how they came."""
        self.stream_timing = None
        if not self.cadenced:
            return mass_blocks(arrival_dated(self.lines(duration_s), self.max_gap_s, self.transport.name), chunk_s)
        # a hold-up is wall time: on a sped-up (emulated) clock it spans more rig seconds
        window_s = max(DATING_WINDOW_S, DATING_WINDOW_WALL_S * getattr(self.clock, "time_scale", 1.0))
        lines = cadence_dated(
            self.lines(duration_s), 1.0 / self.rate_hz, self.max_gap_s, self.transport.name, window_s, self._timed
        )
        return mass_blocks(lines, chunk_s)

    def _timed(self, timing: StreamTiming) -> None:
        self.stream_timing = timing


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
#: how long ``cadence_dated`` holds a line before dating it: rig seconds, and wall seconds (a
#: stream's window is the longer of the two on the rig's clock: a hold-up is wall time)
DATING_WINDOW_S = 5.0
DATING_WINDOW_WALL_S = 0.5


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
