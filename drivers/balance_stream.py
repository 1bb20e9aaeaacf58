"""What every streaming balance driver shares: lines stamped with the rig clock the moment
they arrive (MT-SICS ``SIR``, SBI autoprint), and those lines gathered into ``MassBlock``s.

A reader thread stamps each line on arrival, so the stamps stay right while the consumer is
busy between lines (the runner reads the accelerometers between chunks).
"""

from __future__ import annotations

import math
import queue
import threading
import time
from typing import Callable, Iterator

import numpy as np

from labflux.drivers.errors import LinkTimeout
from labflux.hal import MassBlock, MassReading


class StampedBalance:
    """What a balance driver whose lines carry no time shares: the rig clock that stamps
    them, its configured line rate, ``read`` from ``weigh_now`` and ``stream`` from
    ``lines``. A subclass supplies ``identify``, ``weigh_now``, ``tare`` and ``lines``.

    ``stream_gap_s``: silence longer than this during a stream means the stream stopped.
    """

    def __init__(self, transport, clock=None, rate_hz: float = 10.0, capacity_kg: float | None = None,
                 readability_kg: float = 1e-5, stream_gap_s: float | None = None):
        self.transport = transport
        self.clock = clock
        self.rate_hz = float(rate_hz)
        self.capacity_kg = capacity_kg if capacity_kg is not None else math.nan
        self.readability_kg = readability_kg
        self.stream_gap_s = stream_gap_s if stream_gap_s is not None else max(5.0 / self.rate_hz, transport.timeout_s)
        self.identity = None

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    def read(self) -> MassReading:
        t, w = self.weigh_now()
        return MassReading(t, w.mass_kg, w.stable)

    def stream(self, duration_s: float, chunk_s: float = 1.0) -> Iterator[MassBlock]:
        return mass_blocks(self.lines(duration_s), chunk_s)


def stamped_lines(transport, now: Callable[[], float], gap_s: float, duration_s: float,
                  parse: Callable[[str], object], name: str = "balance-stream") -> Iterator[tuple[float, object]]:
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


def mass_blocks(lines: Iterator[tuple[float, object]], chunk_s: float) -> Iterator[MassBlock]:
    """Stamped weight replies (each with ``mass_kg`` and ``stable``) in blocks of ``chunk_s``."""
    t_buf: list[float] = []
    m_buf: list[float] = []
    s_buf: list[bool] = []
    chunk_start = None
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
    if t_buf:
        yield MassBlock(np.array(t_buf), np.array(m_buf), np.array(s_buf, dtype=bool))
