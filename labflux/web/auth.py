"""The access token of ``labflux serve``: chosen at random each start, or kept in a file
(mode 0600); every request must carry it, compared in constant time.

A request carries the token as ``?token=`` (a browser: answered with an HttpOnly, SameSite=Strict
cookie and a redirect to the same address without it), in that cookie, or as
``Authorization: Bearer TOKEN`` (scripts). A request without it gets 401 and nothing else.
The operator's confirmation (the one request that writes) needs the token in a header
(``Authorization: Bearer`` or ``X-Labflux-Token``): a cross-site form cannot set one.
"""

from __future__ import annotations

import hmac
import os
import pathlib
import re
import secrets
import stat

from labflux.errors import UserError

#: A token: URL-safe characters, long enough not to be guessed.
TOKEN_RE = re.compile(r"[A-Za-z0-9_-]{32,256}")
#: Bytes of randomness in a new token.
TOKEN_BYTES = 32
#: The header the page sends the token in for the operator's confirmation.
TOKEN_HEADER = "x-labflux-token"


def new_token() -> str:
    return secrets.token_urlsafe(TOKEN_BYTES)


def load_or_create_token(path) -> str:
    """The token kept in ``path``; a new one written there (mode 0600) when there is none. A file
    that others may read, or that holds no token, is refused (one line)."""
    path = pathlib.Path(path)
    try:
        st = path.lstat()
    except FileNotFoundError:
        token = new_token()
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
        except OSError as exc:
            raise UserError(f"--token-file {path}: cannot write it ({exc.strerror})") from None
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(token + "\n")
        return token
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISREG(st.st_mode):
        raise UserError(f"--token-file {path}: not a regular file")
    if st.st_mode & 0o077:
        raise UserError(
            f"--token-file {path}: others may read it (mode {stat.S_IMODE(st.st_mode):o}); "
            f"chmod 600 it or remove it for a new one"
        )
    try:
        token = path.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"--token-file {path}: unreadable ({exc})") from None
    if not TOKEN_RE.fullmatch(token):
        raise UserError(f"--token-file {path}: holds no token (32 or more of A-Z a-z 0-9 _ -); remove it for a new one")
    return token


def same_token(given: str | None, token: str) -> bool:
    """Constant-time comparison of a presented token with the server's."""
    if not given:
        return False
    return hmac.compare_digest(given.encode("utf-8", "replace"), token.encode("ascii"))


def bearer(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer TOKEN`` header."""
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    return value.strip() if scheme.lower() == "bearer" else None


def cookie_name(port: int) -> str:
    """One cookie a port: two servers on one host (cookies ignore the port) do not clobber each other."""
    return f"labflux_token_{int(port)}"
