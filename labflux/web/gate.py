"""The ASGI gate in front of ``labflux serve``'s app: the token on every request (one value a
request; the shared token or a user's, ``labflux.web.users``: who it is goes into the request's
scope, ``identity_of``), request bodies bounded, the security headers on every answer, and an error in the
app answered 500 with one line on stderr, never a traceback.

What a request may carry (``labflux.web.auth``): the token as ``?token=``, in the port's cookie,
as ``Authorization: Bearer`` or ``X-Labflux-Token``. Without it: 401, and the connection is
closed (``Connection: close``); with two different values: 400. A body announced longer than
``MAX_BODY_BYTES``: 413 before a byte of it is read. A request that passes is reported to the
connection guard (``labflux.web.guard``), which then lets its connection stay open.
"""

from __future__ import annotations

import json
import sys
from http.cookies import CookieError, SimpleCookie
from urllib.parse import urlencode

from starlette.requests import Request
from starlette.responses import PlainTextResponse, RedirectResponse

from labflux.web import auth
from labflux.web.users import Identity, UserBook

#: The largest request body read [bytes]: the one body the server takes is ``{"wait": N}``.
MAX_BODY_BYTES = 4096

SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cache-Control": "no-store",
}
_SECURITY_NAMES = {h.lower() for h in SECURITY_HEADERS}
#: Where the gate leaves, in the request's scope, who it is (``Identity``) and the token it showed.
IDENTITY_KEY, TOKEN_KEY = "labflux.identity", "labflux.token"


def identity_of(request: Request) -> Identity:
    """Who sent ``request`` (the gate let it in)."""
    return request.scope[IDENTITY_KEY]


def say(line: str) -> None:
    """One line on the server's stderr (an error of one request, a refusal)."""
    print(f"labflux serve: {' '.join(line.split())[:300]}", file=sys.stderr, flush=True)


def _cookie_values(request: Request, name: str) -> list[str | None]:
    """Every value the request's Cookie headers give the cookie ``name`` (a name sent twice
    counts twice)."""
    values: list[str | None] = []
    for header in request.headers.getlist("cookie"):
        for part in header.split(";"):
            key, eq, value = part.strip().partition("=")
            if eq and key == name:
                try:
                    parsed = SimpleCookie(f"{key}={value}")
                    values.append(parsed[key].value if key in parsed else value)
                except CookieError:
                    values.append(value)
    return values


def presented(request: Request, cookie: str) -> list[str | None]:
    """Every token value the request carries, wherever it carries them; a GET with ``?token=``
    is a sign-in (another person's address opened in the same browser): its cookie, which the
    answer replaces, does not count."""
    signing_in = request.method == "GET" and bool(request.query_params.getlist("token"))
    return [
        *request.query_params.getlist("token"),
        *(auth.bearer(h) for h in request.headers.getlist("authorization")),
        *request.headers.getlist(auth.TOKEN_HEADER),
        *([] if signing_in else _cookie_values(request, cookie)),
    ]


class TokenGate:
    """ASGI middleware: every HTTP request needs the token, else 401 and nothing of a run.
    ``guard`` (a ``ConnectionGuard`` or None) hears of each request that passed."""

    def __init__(self, app, token: str, port: int, guard=None, book=None):
        self.app = app
        self.token = token
        #: the tokens it knows and who each is (``labflux.web.users``); the shared token alone if None
        self.book = book if book is not None else UserBook(token)
        self.cookie = auth.cookie_name(port)
        self.guard = guard
        self.catalog_roots: list = []  #: the served folders (set by ``create_app``)
        self.confirms = False  #: whether some token may confirm a step (set by ``create_app``)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        given, two = auth.presented_tokens(presented(request, self.cookie))
        if two:
            await self._refuse(scope, receive, send, 400, "400 Bad Request: one token value a request (it came twice)")
            return
        identity = self.book.who(given)
        if identity is None:
            response = PlainTextResponse(
                "401 Unauthorized: this labflux server needs its access token (open the URL it printed, "
                "or send Authorization: Bearer TOKEN)\n",
                status_code=401,
                headers={"WWW-Authenticate": 'Bearer realm="labflux"', "Connection": "close", **SECURITY_HEADERS},
            )
            await response(scope, receive, send)
            return
        if self.guard is not None:
            self.guard.authenticated(scope.get("client"))
        length = request.headers.get("content-length")
        if length is not None and (not length.strip().isdigit() or int(length) > MAX_BODY_BYTES):
            await self._refuse(
                scope, receive, send, 413, f"413 Content Too Large: a request body holds at most {MAX_BODY_BYTES} bytes"
            )
            return
        if request.query_params.get("token") is not None and request.method == "GET":
            # the token goes into the cookie and out of the address bar (and the history)
            rest = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
            target = request.url.path + (f"?{urlencode(rest)}" if rest else "")
            redirect = RedirectResponse(target, status_code=303, headers=SECURITY_HEADERS)
            redirect.set_cookie(self.cookie, given or "", httponly=True, samesite="strict", path="/")
            await redirect(scope, receive, send)
            return

        scope[IDENTITY_KEY], scope[TOKEN_KEY] = identity, given
        started = False

        async def send_with_headers(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                headers = [
                    (k, v) for k, v in message.get("headers", []) if k.decode("latin-1").lower() not in _SECURITY_NAMES
                ]
                headers += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in SECURITY_HEADERS.items()]
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_headers)
        except Exception as exc:  # one line, never a traceback, whatever the request was
            say(f"{request.method} {request.url.path}: {type(exc).__name__}: {exc}")
            if not started:
                await PlainTextResponse("500 Internal Server Error\n", status_code=500, headers=SECURITY_HEADERS)(
                    scope, receive, send
                )

    @staticmethod
    async def _refuse(scope, receive, send, status: int, text: str) -> None:
        response = PlainTextResponse(
            text + "\n", status_code=status, headers={"Connection": "close", **SECURITY_HEADERS}
        )
        await response(scope, receive, send)


#: The deepest JSON a body may nest (``{"wait": 3}`` is 1).
MAX_JSON_DEPTH = 8


class BodyRefused(Exception):
    """A request body refused: ``status`` (400 or 413) and a one-line reason."""

    def __init__(self, status: int, reason: str):
        super().__init__(reason)
        self.status = status


def json_depth(text: str) -> int:
    """How deep ``text``'s arrays and objects nest (strings skipped), without parsing it."""
    depth = deepest = 0
    in_string = escaped = False
    for c in text:
        if in_string:
            if escaped:
                escaped = False
            elif c == "\\":
                escaped = True
            elif c == '"':
                in_string = False
        elif c == '"':
            in_string = True
        elif c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth -= 1
    return deepest


async def read_small_json(request: Request, max_bytes: int = MAX_BODY_BYTES, max_depth: int = MAX_JSON_DEPTH):
    """The request's body as JSON, read no further than ``max_bytes`` (a chunked body too) and
    nested no deeper than ``max_depth``; ``BodyRefused`` (413 or 400) otherwise. An empty body
    is ``{}``."""
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > max_bytes:
            raise BodyRefused(413, f"the body holds at most {max_bytes} bytes")
    try:
        text = bytes(body).decode("utf-8") or "{}"
    except UnicodeDecodeError:
        raise BodyRefused(400, "the body is not UTF-8") from None
    if json_depth(text) > max_depth:
        raise BodyRefused(400, f"the body nests deeper than {max_depth}")
    try:
        return json.loads(text)
    except (ValueError, RecursionError):
        raise BodyRefused(400, "the body is not JSON") from None
