"""What ``labflux serve`` lets clients hold open: connections and live streams.

- At most ``max_connections`` connections at once. When one more arrives, the oldest that has
  not yet shown the token is closed to make room; when every open one has shown it, the new
  one is answered 503 and closed. A connection that has not shown the token
  ``first_request_s`` after it opened is closed (the 401 itself closes it at once). So a
  thousand idle or slow connections cost the token holders nothing but a few closes.
- At most ``max_streams_per_client`` live streams (``/api/stream``, ``/api/runs/<id>/stream``)
  from one client address at once; one more is answered 429.

The guard is plain bookkeeping, run on the event loop: the server's protocol
(``labflux.web.server``) reports connections opened and closed, the token gate
(``labflux.web.gate``) the ones that showed the token, the app the streams.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

#: Connections open at once (rig-free defaults; ``labflux serve --max-connections``).
MAX_CONNECTIONS = 512
#: Live streams one client address may hold at once (``--max-streams-per-client``).
MAX_STREAMS_PER_CLIENT = 16
#: A connection must show the token within this long of opening, else it is closed [s].
FIRST_REQUEST_S = 5.0


@dataclass
class _Open:
    client: Any
    close: Any  #: closes the connection now
    authenticated: bool = False


@dataclass
class ConnectionGuard:
    max_connections: int = MAX_CONNECTIONS
    max_streams_per_client: int = MAX_STREAMS_PER_CLIENT
    first_request_s: float = FIRST_REQUEST_S
    #: what it did, for ``labflux bench serve`` and the tests
    counts: dict = field(default_factory=lambda: {"evicted": 0, "refused": 0, "expired": 0, "streams_refused": 0})
    _open: dict = field(default_factory=dict)  #: connection -> _Open, oldest first
    _by_client: dict = field(default_factory=dict)  #: (host, port) -> connection
    _streams: dict = field(default_factory=dict)  #: host -> live streams

    def __post_init__(self):
        if self.max_connections < 1 or self.max_streams_per_client < 1:
            raise ValueError("the connection and stream limits must be 1 or more")

    # -- connections ------------------------------------------------------------------------------
    def opened(self, conn, client, close) -> bool:
        """A connection opened; False when it must be refused (every open one holds the token)."""
        if len(self._open) >= self.max_connections:
            victim = next((c for c, o in self._open.items() if not o.authenticated), None)
            if victim is None:
                self.counts["refused"] += 1
                return False
            self.counts["evicted"] += 1
            self._drop(victim).close()
        self._open[conn] = _Open(client, close)
        if client is not None:
            self._by_client[tuple(client)] = conn
        return True

    def closed(self, conn) -> None:
        self._drop(conn)

    def authenticated(self, client) -> None:
        """The connection from ``client`` (host, port) showed the token: it may stay."""
        if client is None:
            return
        conn = self._by_client.get(tuple(client))
        if conn is not None and conn in self._open:
            self._open[conn].authenticated = True

    def expire(self, conn) -> None:
        """``first_request_s`` after ``conn`` opened: closed unless it showed the token."""
        held = self._open.get(conn)
        if held is not None and not held.authenticated:
            self.counts["expired"] += 1
            self._drop(conn).close()

    def open_connections(self) -> tuple[int, int]:
        """(open, of them with the token)."""
        return len(self._open), sum(o.authenticated for o in self._open.values())

    def _drop(self, conn) -> _Open:
        held = self._open.pop(conn, None) or _Open(None, lambda: None)
        if held.client is not None and self._by_client.get(tuple(held.client)) is conn:
            del self._by_client[tuple(held.client)]
        return held

    # -- streams --------------------------------------------------------------------------------
    def stream_opened(self, client) -> StreamTicket | None:
        """A ticket for one more live stream from ``client``'s address; None at its limit."""
        host = client[0] if client else None
        if self._streams.get(host, 0) >= self.max_streams_per_client:
            self.counts["streams_refused"] += 1
            return None
        self._streams[host] = self._streams.get(host, 0) + 1
        return StreamTicket(self, host)

    def streams(self, host) -> int:
        return self._streams.get(host, 0)


class StreamTicket:
    """One live stream held; ``release()`` (once, however often called) gives it back."""

    def __init__(self, guard: ConnectionGuard, host):
        self._guard, self._host, self._held = guard, host, True

    def release(self) -> None:
        if not self._held:
            return
        self._held = False
        left = self._guard._streams.get(self._host, 1) - 1
        if left > 0:
            self._guard._streams[self._host] = left
        else:
            self._guard._streams.pop(self._host, None)
