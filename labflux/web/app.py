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
    GET  /api/me                           who the token is: name, role, what it may do
    GET  /api/campaigns                    the campaigns (folders with a campaign.jsonl), their runs, timetables
    GET  /api/queue                        the queued protocols and campaigns (queue/*.toml)
    POST /api/runs/<id>/operator           confirm the waiting operator step (an operator)
    POST /api/runs/<id>/stop               stop the run, as labflux stop (an operator)
    POST /api/runs/<id>/resume             resume the stopped run (an admin)
    POST /api/campaigns/<id>/resume        resume the stopped campaign (an admin)
    POST /api/queue/start                  start a queued protocol or campaign, {"name": FILE} (an admin)

Who may do what is the token's role (``labflux.web.users``); every POST needs the token in a
header (a cross-site form cannot send one) and is journaled with who and when
(``labflux.web.actions``).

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
from labflux.web import actions, auth
from labflux.web.campaigns import campaign_folders, campaign_json, find_campaign, resume_campaign_words
from labflux.web.catalog import Catalog, run_file
from labflux.web.feeds import RUNNING_REFRESH_S, Feed, Feeds
from labflux.web.gate import TOKEN_KEY, BodyRefused, TokenGate, identity_of, read_small_json
from labflux.web.gate import say as say_error
from labflux.web.guard import ConnectionGuard
from labflux.web.users import ABILITIES, CONFIRM, RESUME, START, STOP, UserBook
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


async def body_value(request: Request, key: str, shape: str):
    """(the JSON body's ``key``, None), or (None, the answer refusing the body: 413 or 400 when
    it is too big, too deep or not JSON, 400 when it is not an object holding ``key``)."""
    try:
        body = await read_small_json(request)
    except BodyRefused as exc:
        return None, JSONResponse({"error": str(exc)}, status_code=exc.status)
    value = body.get(key) if isinstance(body, dict) else None
    if value is None:
        return None, JSONResponse({"error": f"the body must be JSON {shape}"}, status_code=400)
    return value, None


def create_app(
    run_dirs,
    token: str,
    port: int = 8765,
    allow_operator: bool = False,
    guard=None,
    users_file=None,
    generator_model=None,
) -> TokenGate:
    """The app for the runs under ``run_dirs`` (a Starlette app behind ``TokenGate``); ``token``
    (the shared one: an observer, an operator with ``allow_operator``) or a token of
    ``users_file`` is required of every request; ``guard`` (a ``ConnectionGuard``; a default one
    if None) bounds the live streams a client holds; ``generator_model`` (the hardware rig
    file's ``GeneratorConfig``, given by the CLI) lets a stop send the off over a hardware run's
    generator port as ``labflux stop`` does."""
    catalog = Catalog(run_dirs)
    guard = guard if guard is not None else ConnectionGuard()
    book = UserBook(token, "operator" if allow_operator else "observer", users_file)
    confirms = allow_operator or bool(book.roles() & {"operator", "admin"})
    pages = {name: (STATIC_DIR / name).read_text(encoding="utf-8") for name in ("index.html", "run.html")}

    def page(name: str, request: Request) -> Response:
        # the page sends the token back in a header to act (a cross-site form cannot): only a
        # token that may act is put in it, and only in its own holder's page
        identity = identity_of(request)
        acts = bool(ABILITIES.get(identity.role))
        text = (
            pages[name]
            .replace("{{operator_token}}", request.scope[TOKEN_KEY] if acts else "")
            .replace("{{role}}", identity.role)
            .replace("{{user}}", identity.name)
        )
        return Response(text, media_type="text/html")

    static = {
        p.relative_to(STATIC_DIR).as_posix(): p
        for p in STATIC_DIR.rglob("*")
        if p.is_file() and not p.name.endswith(".html")
    }

    rows_cache, details_cache = FrameCache(read_row), FrameCache(lambda ref: _detail(ref, confirms))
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
        return page("index.html", request)

    async def run_page(request: Request):
        found(request)
        return page("run.html", request)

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

    def acting(request: Request, ability: str):
        """(who, None) when the request may do ``ability``, else (None, the 403 to answer)."""
        identity = identity_of(request)
        if not identity.may(ability):
            if ability == CONFIRM and identity.name == "shared":
                why = "this server does not confirm operator steps (start it with --allow-operator)"
            else:
                needs = "an operator or an admin" if ability in (CONFIRM, STOP) else "an admin"
                why = f"{identity.name} is {identity.role}: to {ability} needs {needs}"
            return None, JSONResponse({"error": why}, status_code=403)
        header = auth.bearer(request.headers.get("authorization")) or request.headers.get(auth.TOKEN_HEADER)
        if not auth.same_token(header, request.scope[TOKEN_KEY]):
            return None, JSONResponse(
                {"error": "the token must come in a header (X-Labflux-Token or Authorization)"}, status_code=403
            )
        return identity, None

    def address_of(request: Request) -> str | None:
        return request.client.host if request.client else None

    async def logged(root, identity, address, action, target, outcome, **more) -> None:
        try:
            await run_in_threadpool(actions.journal_action, root, identity, address, action, target, outcome, **more)
        except OSError as exc:  # the folder read-only or full: said, the action stands
            say_error(f"the actions log of {root}: {exc}")

    async def confirm_operator(request: Request):
        ref = found(request)
        identity, refused = acting(request, CONFIRM)
        if refused is not None:
            return refused
        wait, refused = await body_value(request, "wait", '{"wait": N}')
        if refused is not None:
            return refused
        if isinstance(wait, bool) or not isinstance(wait, int):
            return JSONResponse({"error": "wait: must be an integer"}, status_code=400)
        frame = await run_in_threadpool(read_frame, ref.path, None, False)
        waiting = frame.operator_wait
        if waiting is None or waiting.wait != wait:
            return JSONResponse({"error": "no such operator step is waiting"}, status_code=409)
        address = address_of(request)
        if not await run_in_threadpool(claim_confirmation, ref.path, wait, "web", address, identity.name):
            return JSONResponse({"error": "already confirmed", "confirmed": waiting.confirmed}, status_code=409)
        await logged(ref.root, identity, address, CONFIRM, ref.run_id, "confirmed", wait=wait)
        return JSONResponse({"confirmed": True, "wait": wait, "by": "web", "user": identity.name, "address": address})

    async def stop_run(request: Request):
        ref = found(request)
        identity, refused = acting(request, STOP)
        if refused is not None:
            return refused
        address = address_of(request)
        try:
            said = await run_in_threadpool(actions.stop, ref.path, identity, address, generator_model)
        except UserError as exc:
            return JSONResponse({"error": str(exc)}, status_code=409)
        await logged(ref.root, identity, address, STOP, ref.run_id, said["state"])
        return JSONResponse(public({"stopped": ref.run_id, "by": identity.name, **said}, roots))

    async def resume_run(request: Request):
        ref = found(request)
        identity, refused = acting(request, RESUME)
        if refused is not None:
            return refused
        address = address_of(request)
        row = await run_in_threadpool(rows_cache.read, ref)
        try:
            said = await run_in_threadpool(
                actions.resume_run, ref.path, row.get("status"), row.get("status") == "running", identity, address
            )
        except actions.Refused as exc:
            await logged(ref.root, identity, address, RESUME, ref.run_id, f"refused: {exc}")
            return JSONResponse(public({"error": str(exc)}, roots), status_code=exc.status)
        await logged(ref.root, identity, address, RESUME, ref.run_id, "started", pid=said["pid"])
        return JSONResponse(public(said, roots))

    def campaigns() -> list[dict]:
        return public([{**campaign_json(cid, path)} for cid, path, _ in campaign_folders(roots)], roots)

    async def api_campaigns(request: Request):
        return JSONResponse({"campaigns": await run_in_threadpool(campaigns)})

    async def resume_campaign(request: Request):
        identity, refused = acting(request, RESUME)
        if refused is not None:
            return refused
        cid = request.path_params["campaign_id"]
        folder = find_campaign(roots, cid)
        if folder is None:
            raise _NotFound("no such campaign")
        address = address_of(request)
        shown = await run_in_threadpool(campaign_json, cid, folder)
        if shown["status"] != "stopped":
            return JSONResponse({"error": f"the campaign is {shown['status']}: nothing to resume"}, status_code=409)
        try:
            words = resume_campaign_words(folder)
            pid, _ = await run_in_threadpool(actions.spawn, words, folder, f".resume.{int(time.time())}")
        except (ValueError, actions.Refused) as exc:
            await logged(folder.parent, identity, address, RESUME, cid, f"refused: {exc}")
            return JSONResponse(public({"error": str(exc)}, roots), status_code=409)
        await logged(folder.parent, identity, address, RESUME, cid, "started", pid=pid)
        return JSONResponse(public({"resumed": cid, "pid": pid}, roots))

    def queue() -> list[dict]:
        return [{**e, "root": i} for i, root in enumerate(roots) for e in actions.queue_entries(root)]

    async def api_queue(request: Request):
        return JSONResponse(public({"queue": await run_in_threadpool(queue)}, roots))

    async def start_queued(request: Request):
        identity, refused = acting(request, START)
        if refused is not None:
            return refused
        name, refused = await body_value(request, "name", '{"name": "FILE.toml"}')
        if refused is None and not isinstance(name, str):
            refused = JSONResponse({"error": 'the body must be JSON {"name": "FILE.toml"}'}, status_code=400)
        if refused is not None:
            return refused
        root = next((r for r in roots if any(e["name"] == name for e in actions.queue_entries(r))), None)
        if root is None:
            return JSONResponse({"error": f"no such queued file: {name[:100]}"}, status_code=404)
        address = address_of(request)
        try:
            said = await run_in_threadpool(actions.start_queued, root, name, identity, address)
        except actions.Refused as exc:
            await logged(root, identity, address, START, name, f"refused: {exc}")
            return JSONResponse(public({"error": str(exc)}, roots), status_code=exc.status)
        await logged(root, identity, address, START, name, "started", pid=said["pid"], kind=said["kind"])
        return JSONResponse(public(said, roots))

    async def me(request: Request):
        identity = identity_of(request)
        return JSONResponse(
            {"name": identity.name, "role": identity.role, "may": sorted(ABILITIES.get(identity.role, ()))}
        )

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
        Route("/api/runs/{run_id}/stop", stop_run, methods=["POST"]),
        Route("/api/runs/{run_id}/resume", resume_run, methods=["POST"]),
        Route("/api/me", me, methods=["GET"]),
        Route("/api/campaigns", api_campaigns, methods=["GET"]),
        Route("/api/campaigns/{campaign_id}/resume", resume_campaign, methods=["POST"]),
        Route("/api/queue", api_queue, methods=["GET"]),
        Route("/api/queue/start", start_queued, methods=["POST"]),
    ]
    app = Starlette(routes=routes, exception_handlers={_NotFound: not_found})
    app.state.feeds, app.state.guard = feeds, guard  # for the tests and the bench
    gate = TokenGate(app, token, port, guard, book)
    gate.confirms = confirms  # whether a page can confirm a step (the server tells the console)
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
