"""The Starlette app of ``labflux serve``: the pages, the JSON API and the live streams.

Endpoints (nothing else answers but 404/405)::

    GET  /                                 the list of runs (page)
    GET  /runs/<id>                        one run (page)
    GET  /runs/<id>/files/<path>           one of the run's files
    GET  /static/<name>                    the pages' scripts, styles and the plotting library
    GET  /api/runs                         the list as JSON
    GET  /api/runs/<id>                    one run as JSON
    GET  /api/stream                       the list, sent again whenever it changes (SSE)
    GET  /api/runs/<id>/stream             one run, sent again whenever its folder changes (SSE)
    POST /api/runs/<id>/operator           confirm the waiting operator step (--allow-operator)

The streams poll the folders' sizes and times (``folder_signature``: a few ``stat`` calls each
``POLL_S``) and read a frame only when something changed, so an idle server costs nothing
to speak of. Every request needs the token (``labflux.web.auth``).
"""

from __future__ import annotations

import asyncio
import json
import os
import pathlib
import threading
import time
from urllib.parse import urlencode

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import (
    FileResponse,
    JSONResponse,
    PlainTextResponse,
    RedirectResponse,
    Response,
    StreamingResponse,
)
from starlette.routing import Route

from labflux.errors import UserError
from labflux.store.confirm import claim_confirmation
from labflux.watch.frame import folder_signature, read_frame
from labflux.web import auth
from labflux.web.catalog import Catalog, run_file
from labflux.web.views import read_detail, read_row

STATIC_DIR = pathlib.Path(__file__).parent / "static"
#: How often a stream looks at its folders [s]: a new line shows within about this long.
POLL_S = 0.5
#: A stream sends a comment this often when nothing changed, so proxies keep it open [s].
KEEPALIVE_S = 15.0
#: A running run is sent again this often even when its files did not change (wall time, ETA) [s].
RUNNING_REFRESH_S = 5.0
#: Files of a run shown in the browser (the rest are downloaded); never HTML or SVG.
INLINE_TYPES = {
    ".png": "image/png",
    ".csv": "text/plain",
    ".json": "text/plain",
    ".jsonl": "text/plain",
    ".log": "text/plain",
    ".md": "text/plain",
    ".txt": "text/plain",
    ".toml": "text/plain",
    ".part": "text/plain",
}

SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cache-Control": "no-store",
}


class TokenGate:
    """ASGI middleware: every HTTP request needs the token, else 401 and nothing of a run."""

    def __init__(self, app, token: str, port: int):
        self.app = app
        self.token = token
        self.cookie = auth.cookie_name(port)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        query_token = request.query_params.get("token")
        presented = [
            auth.bearer(request.headers.get("authorization")),
            request.headers.get(auth.TOKEN_HEADER),
            request.cookies.get(self.cookie),
            query_token,
        ]
        if not any(auth.same_token(p, self.token) for p in presented):
            response = PlainTextResponse(
                "401 Unauthorized: this labflux server needs its access token (open the URL it printed, "
                "or send Authorization: Bearer TOKEN)\n",
                status_code=401,
                headers={"WWW-Authenticate": 'Bearer realm="labflux"', **SECURITY_HEADERS},
            )
            await response(scope, receive, send)
            return
        if query_token is not None and request.method == "GET":
            # the token goes into the cookie and out of the address bar (and the history)
            rest = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
            target = request.url.path + (f"?{urlencode(rest)}" if rest else "")
            redirect = RedirectResponse(target, status_code=303, headers=SECURITY_HEADERS)
            redirect.set_cookie(self.cookie, self.token, httponly=True, samesite="strict", path="/")
            await redirect(scope, receive, send)
            return

        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                headers = [
                    (k, v)
                    for k, v in message.get("headers", [])
                    if k.decode("latin-1").lower() not in {h.lower() for h in SECURITY_HEADERS}
                ]
                headers += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in SECURITY_HEADERS.items()]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def create_app(run_dirs, token: str, port: int = 8765, allow_operator: bool = False) -> TokenGate:
    """The app for the runs under ``run_dirs`` (a Starlette app behind ``TokenGate``); ``token``
    is required of every request."""
    catalog = Catalog(run_dirs)
    pages = {name: (STATIC_DIR / name).read_text(encoding="utf-8") for name in ("index.html", "run.html")}
    # the page sends the token back in a header to confirm a step (a cross-site form cannot)
    pages["run.html"] = pages["run.html"].replace("{{operator_token}}", token if allow_operator else "")
    static = {
        p.relative_to(STATIC_DIR).as_posix(): p
        for p in STATIC_DIR.rglob("*")
        if p.is_file() and not p.name.endswith(".html")
    }

    rows_cache, details_cache = FrameCache(read_row), FrameCache(lambda ref: _detail(ref, allow_operator))

    def rows() -> list[dict]:
        return [rows_cache.get(ref) for ref in catalog.runs()]

    # the list is read once at the start, so the first page does not wait for every journal
    threading.Thread(target=rows, name="labflux-serve-warm", daemon=True).start()

    def found(request: Request):
        ref = catalog.find(request.path_params["run_id"])
        if ref is None:
            raise _NotFound("no such run")
        return ref

    async def index(request: Request):
        return Response(pages["index.html"], media_type="text/html")

    async def run_page(request: Request):
        found(request)
        return Response(pages["run.html"], media_type="text/html")

    async def static_file(request: Request):
        path = static.get(request.path_params["name"])
        if path is None:
            raise _NotFound("no such file")
        return FileResponse(path)

    async def api_runs(request: Request):
        return JSONResponse({"runs": await run_in_threadpool(rows)})

    async def api_run(request: Request):
        ref = found(request)
        return JSONResponse(await run_in_threadpool(details_cache.get, ref))

    async def run_file_response(request: Request):
        ref = found(request)
        path = run_file(ref, request.path_params["path"])
        if path is None:
            raise _NotFound("no such file in this run")
        suffix = path.suffix.lower()
        inline = INLINE_TYPES.get(suffix)
        if inline is None:
            return FileResponse(path, media_type="application/octet-stream", filename=path.name)
        return FileResponse(path, media_type=inline, content_disposition_type="inline", filename=path.name)

    async def stream_runs(request: Request):
        return _event_stream(
            request,
            catalog.signature,
            rows,
            lambda payload: any(r.get("status") == "running" for r in payload),
            wrap="runs",
        )

    async def stream_run(request: Request):
        ref = found(request)
        return _event_stream(
            request,
            lambda: run_signature(ref),
            lambda: details_cache.get(ref),
            lambda payload: payload.get("status") == "running",
        )

    async def confirm_operator(request: Request):
        ref = found(request)
        if not allow_operator:
            return JSONResponse(
                {"error": "this server does not confirm operator steps (start it with --allow-operator)"},
                status_code=403,
            )
        header = auth.bearer(request.headers.get("authorization")) or request.headers.get(auth.TOKEN_HEADER)
        if not auth.same_token(header, token):
            return JSONResponse(
                {"error": "the token must come in a header (X-Labflux-Token or Authorization)"}, status_code=403
            )
        try:
            body = json.loads(await request.body() or b"{}")
            wait = body["wait"]
        except (ValueError, KeyError, TypeError):
            return JSONResponse({"error": 'the body must be JSON {"wait": N}'}, status_code=400)
        if isinstance(wait, bool) or not isinstance(wait, int):
            return JSONResponse({"error": "wait: must be an integer"}, status_code=400)
        frame = await run_in_threadpool(read_frame, ref.path, None, False)
        waiting = frame.operator_wait
        if waiting is None or waiting.wait != wait:
            return JSONResponse({"error": "no such operator step is waiting"}, status_code=409)
        address = request.client.host if request.client else None
        if not await run_in_threadpool(claim_confirmation, ref.path, wait, "web", address):
            return JSONResponse({"error": "already confirmed", "confirmed": waiting.confirmed}, status_code=409)
        return JSONResponse({"confirmed": True, "wait": wait, "by": "web", "address": address})

    async def not_found(request: Request, exc):
        return PlainTextResponse(f"404 Not Found: {exc}\n", status_code=404)

    routes = [
        Route("/", index, methods=["GET"]),
        Route("/runs/{run_id}", run_page, methods=["GET"]),
        Route("/runs/{run_id}/files/{path:path}", run_file_response, methods=["GET"]),
        Route("/static/{name:path}", static_file, methods=["GET"]),
        Route("/api/runs", api_runs, methods=["GET"]),
        Route("/api/stream", stream_runs, methods=["GET"]),
        Route("/api/runs/{run_id}", api_run, methods=["GET"]),
        Route("/api/runs/{run_id}/stream", stream_run, methods=["GET"]),
        Route("/api/runs/{run_id}/operator", confirm_operator, methods=["POST"]),
    ]
    app = Starlette(routes=routes, exception_handlers={_NotFound: not_found})
    return TokenGate(app, token, port)


class _NotFound(Exception):
    pass


def run_signature(ref) -> tuple:
    """watch's ``folder_signature``, and the folders' times: a file added (``labflux analyze``'s)."""
    times: list[int | None] = []
    for folder in (ref.path, ref.path / "analysis"):
        try:
            times.append(os.lstat(folder).st_mtime_ns)
        except OSError:
            times.append(None)
    return folder_signature(ref.path), tuple(times)


class FrameCache:
    """``read(ref)`` kept while the run folder's ``folder_signature`` is the same: a finished run
    is read once; a running one again when a file changed, or after ``RUNNING_REFRESH_S`` (its
    wall time and ETA go on). Shared by every request and stream; at most ``size`` runs."""

    def __init__(self, read, size: int = 256):
        self.read = read
        self.size = size
        self._kept: dict[pathlib.Path, tuple[tuple, float, dict]] = {}
        self._lock = threading.Lock()

    def get(self, ref) -> dict:
        sig = run_signature(ref)
        now = time.monotonic()
        with self._lock:
            kept = self._kept.get(ref.path)
        if (
            kept is not None
            and kept[0] == sig
            and (kept[2].get("status") != "running" or now - kept[1] < RUNNING_REFRESH_S)
        ):
            return kept[2]
        value = self.read(ref)
        with self._lock:
            if len(self._kept) >= self.size:
                self._kept.pop(next(iter(self._kept)))
            self._kept[ref.path] = (sig, now, value)
        return value


def _detail(ref, allow_operator: bool) -> dict:
    try:
        return read_detail(ref, allow_operator)
    except (UserError, OSError, ValueError, KeyError) as exc:  # a file torn or being replaced: said, not raised
        return {"id": ref.run_id, "status": "unreadable", "error": str(exc)}


def _event_stream(request: Request, signature, payload, refresh_while, wrap: str | None = None) -> StreamingResponse:
    """Server-sent events: ``payload()`` now, and again whenever ``signature()`` changes (or
    every ``RUNNING_REFRESH_S`` while ``refresh_while(last payload)``)."""

    async def events():
        loop = asyncio.get_running_loop()
        last_sig, last_sent, last = object(), loop.time(), None
        while True:
            sig = signature()
            now = loop.time()
            if sig != last_sig or (last is not None and refresh_while(last) and now - last_sent >= RUNNING_REFRESH_S):
                last_sig = sig
                last = await run_in_threadpool(payload)
                data = json.dumps({wrap: last} if wrap else last, allow_nan=False)
                yield f"data: {data}\n\n"
                last_sent = now
            elif now - last_sent >= KEEPALIVE_S:
                yield ": keepalive\n\n"
                last_sent = now
            await asyncio.sleep(POLL_S)

    return StreamingResponse(events(), media_type="text/event-stream", headers={"X-Accel-Buffering": "no"})
