"""The live streams of ``labflux serve``, shared: one ``Feed`` a thing watched (the list of runs,
one run), whatever the number of clients watching it.

While a feed has subscribers, one task looks at its ``signature()`` every ``poll_s`` (a few
``stat`` calls) and, when it changed (or every ``refresh_s`` while ``refresh_while(payload)``:
a running run's wall time and ETA go on), reads ``payload()`` once, in a worker thread, and
encodes it once as a server-sent event. Every subscriber is handed those same bytes: the cost
of a tick is independent of how many pages are open. With no subscriber left the task ends.
"""

from __future__ import annotations

import asyncio
import json

from starlette.concurrency import run_in_threadpool

from labflux.web.gate import say

#: How often a feed looks at its folders [s]: a new line shows within about this long.
POLL_S = 0.5
#: A stream sends a comment this often when nothing changed, so proxies keep it open [s].
KEEPALIVE_S = 15.0
#: A running run is sent again this often even when its files did not change (wall time, ETA) [s].
RUNNING_REFRESH_S = 5.0


def event(payload, wrap: str | None = None) -> bytes:
    """One server-sent event carrying ``payload`` as JSON (under ``{wrap: ...}`` if given)."""
    return f"data: {json.dumps({wrap: payload} if wrap else payload, allow_nan=False)}\n\n".encode()


class Feed:
    """One watched thing's stream, fanned out to its subscribers (see the module)."""

    def __init__(self, signature, payload, refresh_while, wrap: str | None = None, poll_s: float = POLL_S):
        self.signature, self.payload, self.refresh_while, self.wrap = signature, payload, refresh_while, wrap
        self.poll_s = poll_s
        self.message: bytes | None = None  #: the last event sent
        self.last = None  #: the last payload
        self.version = 0  #: how many events it has made
        self.reads = 0  #: how many times it read its payload (for the tests and the bench)
        self.subscribers = 0
        self._changed = asyncio.Event()
        self._task: asyncio.Task | None = None

    async def subscribe(self, keepalive_s: float = KEEPALIVE_S):
        """The events for one client: the latest now (once there is one), then each new one;
        a keepalive comment when nothing was sent for ``keepalive_s``."""
        self.subscribers += 1
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run())
        loop = asyncio.get_running_loop()
        seen, last_sent = 0, loop.time()
        try:
            while True:
                if self.version != seen and self.message is not None:
                    seen = self.version
                    yield self.message
                    last_sent = loop.time()
                    continue
                changed = self._changed
                try:
                    await asyncio.wait_for(changed.wait(), max(0.01, keepalive_s - (loop.time() - last_sent)))
                except TimeoutError:
                    yield b": keepalive\n\n"
                    last_sent = loop.time()
        finally:
            self.subscribers -= 1

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        last_sig, last_read = object(), loop.time()
        while self.subscribers > 0:
            try:
                sig = await run_in_threadpool(self.signature)
                now = loop.time()
                refresh = (
                    self.last is not None and self.refresh_while(self.last) and now - last_read >= RUNNING_REFRESH_S
                )
                if sig != last_sig or refresh:
                    self.last = await run_in_threadpool(self.payload)
                    last_sig, last_read = sig, now
                    self.reads += 1
                    self.message = event(self.last, self.wrap)
                    self.version += 1
                    changed, self._changed = self._changed, asyncio.Event()
                    changed.set()
            except Exception as exc:  # a folder mid-change, a bug: one line, and the next tick tries again
                say(f"a live stream could not be read this time: {type(exc).__name__}: {exc}")
            await asyncio.sleep(self.poll_s)


class Feeds:
    """The feeds by key (the list, a run's folder), each made on its first subscriber and
    dropped when its last one leaves."""

    def __init__(self):
        self._feeds: dict = {}

    def get(self, key, make) -> Feed:
        feed = self._feeds.get(key)
        if feed is None or (feed.subscribers == 0 and feed._task is not None and feed._task.done()):
            feed = self._feeds[key] = make()
        return feed

    async def subscribe(self, key, make):
        feed = self.get(key, make)
        try:
            async for chunk in feed.subscribe():
                yield chunk
        finally:
            if feed.subscribers == 0 and self._feeds.get(key) is feed:
                del self._feeds[key]

    def __len__(self) -> int:
        return len(self._feeds)
