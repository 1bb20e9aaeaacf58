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

The streams are shared (``labflux.web.feeds``): one task a thing watched polls the folders'
sizes and times (``folder_signature``: a few ``stat`` calls each ``POLL_S``) and reads a frame
only when something changed, once for every client watching, so an idle server costs nothing
to speak of and a hundred open pages cost what one does. Every request needs the token
(``labflux.web.gate``); connections and streams are bounded (``labflux.web.guard``); no
answer names a path on the server (``labflux.web.views.public``).
"""

from __future__ import annotations

import os
import pathlib
import threading
import time

from starlette.applications import Starlette
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import (
    FileResponse,
    JSONResponse,
    PlainTextResponse,
    Response,
    StreamingResponse,
)
from starlette.routing import Route

from labflux.errors import UserError
from labflux.store.confirm import claim_confirmation
from labflux.watch.frame import folder_signature, read_frame
from labflux.web import auth
from labflux.web.catalog import Catalog, run_file
from labflux.web.feeds import RUNNING_REFRESH_S, Feed, Feeds
from labflux.web.gate import BodyRefused, TokenGate, read_small_json
from labflux.web.guard import ConnectionGuard
from labflux.web.views import public, read_detail, read_row, stray_row

STATIC_DIR = pathlib.Path(__file__).parent / "static"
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


def create_app(run_dirs, token: str, port: int = 8765, allow_operator: bool = False, guard=None) -> TokenGate:
    """The app for the runs under ``run_dirs`` (a Starlette app behind ``TokenGate``); ``token``
    is required of every request; ``guard`` (a ``ConnectionGuard``; a default one if None)
    bounds the live streams a client holds."""
    catalog = Catalog(run_dirs)
    guard = guard if guard is not None else ConnectionGuard()
    pages = {name: (STATIC_DIR / name).read_text(encoding="utf-8") for name in ("index.html", "run.html")}
    # the page sends the token back in a header to confirm a step (a cross-site form cannot)
    pages["run.html"] = pages["run.html"].replace("{{operator_token}}", token if allow_operator else "")
    static = {
        p.relative_to(STATIC_DIR).as_posix(): p
        for p in STATIC_DIR.rglob("*")
        if p.is_file() and not p.name.endswith(".html")
    }

    rows_cache, details_cache = FrameCache(read_row), FrameCache(lambda ref: _detail(ref, allow_operator))
    roots = catalog.roots
    feeds = Feeds()

    def rows() -> list[dict]:
        listed = [rows_cache.get(ref) for ref in catalog.runs()]
        return public([*listed, *(stray_row(name) for name in catalog.strays())], roots)

    def detail(ref) -> dict:
        return public(details_cache.get(ref), roots)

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
        return JSONResponse(await run_in_threadpool(detail, ref))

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

    def stream(request: Request, key, make) -> Response:
        ticket = guard.stream_opened(request.client)
        if ticket is None:
            return PlainTextResponse(
                f"429 Too Many Requests: this address holds {guard.max_streams_per_client} live streams already "
                f"(close a page, or start labflux serve with a larger --max-streams-per-client)\n",
                status_code=429,
            )

        async def events():
            try:
                async for chunk in feeds.subscribe(key, make):
                    yield chunk
            finally:
                ticket.release()

        return StreamingResponse(
            events(),
            media_type="text/event-stream",
            headers={"X-Accel-Buffering": "no"},
            background=BackgroundTask(ticket.release),
        )

    async def stream_runs(request: Request):
        return stream(
            request,
            "runs",
            lambda: Feed(
                catalog.signature, rows, lambda payload: any(r.get("status") == "running" for r in payload), wrap="runs"
            ),
        )

    async def stream_run(request: Request):
        ref = found(request)
        return stream(
            request,
            ("run", ref.path),
            lambda: Feed(
                lambda: run_signature(ref), lambda: detail(ref), lambda payload: payload.get("status") == "running"
            ),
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
            body = await read_small_json(request)
        except BodyRefused as exc:
            return JSONResponse({"error": str(exc)}, status_code=exc.status)
        wait = body.get("wait") if isinstance(body, dict) else None
        if wait is None:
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
    app.state.feeds, app.state.guard = feeds, guard  # for the tests and the bench
    gate = TokenGate(app, token, port, guard)
    gate.catalog_roots = roots  # the served folders, resolved (the server marks them for the console)
    return gate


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

    def __init__(self, read, size: int = 4096):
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
