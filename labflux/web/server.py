"""Running the app under uvicorn: bind the address (a port in use is one line), print the URL
with its token, as a notebook server does, and serve until Ctrl-C (or SIGTERM).

Every connection is reported to the ``ConnectionGuard`` (``GuardedProtocol``), which closes
the ones that do not show the token in time and bounds how many are open; the process may
open files enough for them (``RLIMIT_NOFILE`` raised to what they need, or the limit lowered to
what the system allows, said in one line); an error the event loop meets is one line on
stderr, at most one a second, never a traceback.
"""

from __future__ import annotations

import asyncio
import os
import socket
import sys
import time

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from labflux.errors import UserError
from labflux.store.confirm import offer_confirmations
from labflux.web.app import create_app
from labflux.web.auth import load_or_create_token, new_token
from labflux.web.gate import say
from labflux.web.guard import ConnectionGuard

#: Files the server keeps for itself beside its connections (the runs it reads, its own).
SPARE_FILES = 256
#: The listening queue, and the most connections the event loop accepts in one go before the
#: guard has seen them (so the open files stay under connections + this + ``SPARE_FILES``).
BACKLOG = 128
#: The answer to a connection refused because every open one holds the token.
BUSY = (
    b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain\r\nconnection: close\r\n"
    b"content-length: 62\r\n\r\n503: this labflux server holds all the connections it may take\n"
)


def guarded_protocol(guard: ConnectionGuard) -> type:
    """uvicorn's HTTP/1.1 protocol, each connection reported to ``guard``."""

    class GuardedProtocol(H11Protocol):
        def connection_made(self, transport):
            super().connection_made(transport)
            if not guard.opened(self, self.client, transport.abort):
                transport.write(BUSY)
                transport.close()
                return
            self._guard_timer = self.loop.call_later(guard.first_request_s, guard.expire, self)

        def connection_lost(self, exc):
            timer = getattr(self, "_guard_timer", None)
            if timer is not None:
                timer.cancel()
            guard.closed(self)
            super().connection_lost(exc)

    return GuardedProtocol


def files_for(max_connections: int) -> int:
    """Raise this process's open-file limit to what ``max_connections`` need (as far as the
    hard limit allows); the connections it can then hold."""
    try:
        import resource
    except ImportError:  # not a POSIX system: as asked
        return max_connections
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = max_connections + BACKLOG + SPARE_FILES
    if soft != resource.RLIM_INFINITY and soft < want:
        new = want if hard == resource.RLIM_INFINITY else min(want, hard)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
            soft = new
        except (ValueError, OSError):
            pass
    if soft != resource.RLIM_INFINITY and soft < want:
        return max(1, soft - BACKLOG - SPARE_FILES)
    return max_connections


class OneLinePerSecond:
    """The event loop's exception handler: one line on stderr for what it met, at most one a
    second (the rest counted and said with the next)."""

    def __init__(self):
        self.last = 0.0
        self.held = 0

    def __call__(self, loop, context) -> None:
        now = time.monotonic()
        if now - self.last < 1.0:
            self.held += 1
            return
        exc = context.get("exception")
        what = f"{type(exc).__name__}: {exc}" if exc is not None else context.get("message", "an error")
        more = f" (and {self.held} more since the last)" if self.held else ""
        say(f"{what}{more}")
        self.last, self.held = now, 0


#: Hosts that mean "every address of this machine": the URL names the machine instead.
ANY_HOST = ("0.0.0.0", "::", "")


def bind(host: str, port: int) -> socket.socket:
    if not 0 <= port <= 65535:
        raise UserError(f"--port {port}: must be 0-65535")
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except socket.gaierror as exc:
        raise UserError(f"--host {host}: {exc.strerror}") from None
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise UserError(f"cannot listen on {host}:{port}: {exc.strerror}") from None
    sock.listen(BACKLOG)
    sock.set_inheritable(True)
    return sock


def url_for(host: str, port: int, token: str) -> str:
    name = socket.gethostname() if host in ANY_HOST else host
    if ":" in name:
        name = f"[{name}]"
    return f"http://{name}:{port}/?token={token}"


def serve(
    run_dirs,
    host: str = "127.0.0.1",
    port: int = 8765,
    token_file=None,
    allow_operator: bool = False,
    max_connections: int | None = None,
    max_streams_per_client: int | None = None,
    users_file=None,
    generator_model=None,
) -> int:
    guard = ConnectionGuard()
    if max_connections is not None:
        if max_connections < 1:
            raise UserError(f"--max-connections {max_connections}: must be 1 or more")
        guard.max_connections = max_connections
    if max_streams_per_client is not None:
        if max_streams_per_client < 1:
            raise UserError(f"--max-streams-per-client {max_streams_per_client}: must be 1 or more")
        guard.max_streams_per_client = max_streams_per_client
    token = load_or_create_token(token_file) if token_file else new_token()
    run_dirs = [str(d) for d in (run_dirs or ["runs"])]
    sock = bind(host, port)
    bound_port = sock.getsockname()[1]  # --port 0: the one the system chose
    try:
        # a missing folder, a users file others may read: stops here (exit 2)
        app = create_app(run_dirs, token, bound_port, allow_operator, guard, users_file, generator_model)
    except BaseException:
        sock.close()
        raise
    # the console offers the page from now on (before the URL is out: whoever has it may confirm)
    held = [offer_confirmations(root) for root in app.catalog_roots] if app.confirms else []
    what = "operator steps can be confirmed from a run's page" if allow_operator else "read-only"
    if users_file is not None and app.book.roles() - {app.book.shared.role}:
        what += f"; the users of {users_file} act as their roles allow"
    print(f"labflux serve: the runs under {', '.join(run_dirs)} ({what}); Ctrl-C stops serving. Open:", flush=True)
    print(f"    {url_for(host, bound_port, token)}", flush=True)
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(
            "labflux serve: listening beyond this machine; anyone with the URL (its token) sees the runs",
            file=sys.stderr,
            flush=True,
        )
    can_hold = files_for(guard.max_connections)
    if can_hold < guard.max_connections:
        print(
            f"labflux serve: this system lets it open files for {can_hold} connections, not "
            f"--max-connections {guard.max_connections}: {can_hold} it is",
            file=sys.stderr,
            flush=True,
        )
        guard.max_connections = can_hold
    config = uvicorn.Config(
        app,
        http=guarded_protocol(guard),
        log_level="warning",
        access_log=False,
        lifespan="off",
        timeout_graceful_shutdown=1,
        backlog=BACKLOG,
    )
    server = uvicorn.Server(config)

    async def main() -> None:
        asyncio.get_running_loop().set_exception_handler(OneLinePerSecond())
        await server.serve(sockets=[sock])

    try:
        asyncio.run(main())
    finally:
        sock.close()
        for fd in held:
            if fd is not None:
                os.close(fd)
    return 0
