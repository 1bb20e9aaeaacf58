"""The access token of ``labflux serve``: chosen at random each start, or kept in a file
(mode 0600); every request must carry it, compared in constant time.

A request carries the token as ``?token=`` (a browser: answered with an HttpOnly, SameSite=Strict
cookie and a redirect to the same address without it), in that cookie, or as
``Authorization: Bearer TOKEN`` (scripts). A request without it gets 401 and nothing else; one
that carries two different values (``?token=bad&token=GOOD``, a header and a cookie that
differ) gets 400: a request has one token value, however it is sent.
The operator's confirmation (the one request that writes) needs the token in a header
(``Authorization: Bearer`` or ``X-Labflux-Token``): a cross-site form cannot set one.
"""

from __future__ import annotations

import hmac
import math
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
#: A kept token must hold at least this much entropy [bits] (``token_entropy_bits``).
MIN_TOKEN_BITS = 128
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
    bits = token_entropy_bits(token)
    if bits < MIN_TOKEN_BITS:
        raise UserError(
            f"--token-file {path}: the token is too easy to guess (about {bits:.0f} bits, {MIN_TOKEN_BITS} needed); "
            f"remove the file for a random one"
        )
    return token


def token_entropy_bits(token: str) -> float:
    """The entropy a token holds at most [bits]: its length times log2 of the alphabet its
    characters come from (hex digits 16, lower-case letters 26, digits 10, ...), as for a
    random token; a patterned one (too few distinct characters, or too few distinct steps
    between neighbours: a word typed over and over, one key held, the alphabet in order) gets
    the Shannon entropy of its characters or steps instead, whichever is less. A random
    43-character token (``new_token``) has 258 bits, 32 random hex digits 128."""
    if not token:
        return 0.0
    alphabet = 0
    lower = {c for c in token if "a" <= c <= "z"}
    upper = {c for c in token if "A" <= c <= "Z"}
    alphabet += (16 if lower <= set("abcdef") else 26) if lower else 0
    alphabet += (16 if upper <= set("ABCDEF") else 26) if upper else 0
    hex_only = bool(lower) != bool(upper) and (lower | upper) <= set("abcdefABCDEF")
    alphabet += 0 if hex_only else 10 if any(c.isdigit() for c in token) else 0  # hex: the digits are in its 16
    alphabet += len({c for c in token if not c.isalnum()})
    codes = [ord(c) for c in token]
    steps = [b - a for a, b in zip(codes, codes[1:], strict=False)]
    random_like = (
        len(set(codes)) >= min(len(codes), alphabet) / 2 and len(set(steps)) >= min(len(steps), 2 * alphabet - 1) / 4
    )
    if random_like:
        return len(token) * math.log2(max(alphabet, 1))

    def per_symbol(symbols) -> float:
        counts: dict = {}
        for x in symbols:
            counts[x] = counts.get(x, 0) + 1
        n = sum(counts.values())
        # max: one symbol gives -0.0, said "about -0 bits"
        return max(0.0, -sum(c / n * math.log2(c / n) for c in counts.values())) if n else 0.0

    return len(token) * min(per_symbol(codes), per_symbol(steps) if steps else 0.0)


def presented_tokens(values) -> tuple[str | None, bool]:
    """The one token value a request presents, from every place it may carry one (``values``:
    the query's, the headers', the cookie's, None where absent); ``(None, True)`` when it
    presents two different ones, ``(None, False)`` when none."""
    given = {v for v in values if v}
    if len(given) > 1:
        return None, True
    return (given.pop() if given else None), False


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
