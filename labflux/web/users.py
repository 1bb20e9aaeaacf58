"""The people of ``labflux serve``: named tokens with roles, kept hashed in a users file.

Roles, each with what the one before may do:

- ``observer``: sees the runs and campaigns;
- ``operator``: also confirms a waiting operator step and stops a run (``labflux.safety.stop_run``);
- ``admin``: also starts a queued protocol or campaign and resumes a stopped run or campaign.

``labflux serve --add-user NAME --role ROLE`` makes a token (256 random bits, ``auth.new_token``),
prints it once and keeps only its SHA-256 (a random 256-bit token needs no slow hash: nothing
shorter than itself can be guessed); a presented token is hashed and compared with every kept
hash in constant time. The file (``USERS_FILE_NAME``: beside ``--token-file``, else in the user's
config folder) is JSON, mode 0600, refused when others may read it, replaced whole (written
aside, then renamed)::

    {"schema": 1, "users": [{"name": "ada", "role": "operator", "sha256": "…", "created_utc": "…"}]}

The server's shared token (printed in its URL, ``--token-file``) is the ``shared`` user: an
observer, or an operator with ``--allow-operator``; never an admin.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import pathlib
import re
import stat
import time
from dataclasses import dataclass

from labflux.errors import UserError
from labflux.web.auth import new_token

ROLES = ("observer", "operator", "admin")
#: What each role may do beyond seeing.
CONFIRM, STOP, START, RESUME = "confirm", "stop", "start", "resume"
ABILITIES = {"observer": frozenset(), "operator": frozenset({CONFIRM, STOP})}
ABILITIES["admin"] = ABILITIES["operator"] | {START, RESUME}
#: The users file's name, beside ``--token-file`` or in the config folder.
USERS_FILE_NAME = "labflux-serve-users.json"
USERS_SCHEMA = 1
#: A user's name: what journals and the actions log say.
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
#: The name of the server's shared token.
SHARED = "shared"


@dataclass(frozen=True)
class Identity:
    """Who a request is: a user's name and role (``SHARED``: the server's own token)."""

    name: str
    role: str

    def may(self, ability: str) -> bool:
        return ability in ABILITIES.get(self.role, frozenset())


def default_users_file(token_file=None) -> pathlib.Path:
    """Beside ``token_file`` when there is one; else ``$XDG_CONFIG_HOME/labflux/`` (``~/.config``)."""
    if token_file:
        return pathlib.Path(token_file).resolve().parent / USERS_FILE_NAME
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return pathlib.Path(base) / "labflux" / USERS_FILE_NAME


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "replace")).hexdigest()


def check_name(name: str) -> str:
    if not NAME_RE.fullmatch(name or "") or name == SHARED:
        raise UserError(
            f"--add-user {name!r}: a name is 1-64 of A-Z a-z 0-9 . _ - starting with a letter or digit"
            + (f" ({SHARED!r} is the server's own token)" if name == SHARED else "")
        )
    return name


def check_role(role: str) -> str:
    if role not in ROLES:
        raise UserError(f"--role {role!r}: must be one of {', '.join(ROLES)}")
    return role


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def read_users(path) -> list[dict]:
    """The users kept in ``path`` ([] when there is no file); a file others may read, not a
    regular file, or not a users file: ``UserError`` (one line)."""
    path = pathlib.Path(path)
    try:
        st = path.lstat()
    except FileNotFoundError:
        return []
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISREG(st.st_mode):
        raise UserError(f"--users-file {path}: not a regular file")
    if st.st_mode & 0o077:
        raise UserError(f"--users-file {path}: others may read it (mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UserError(f"--users-file {path}: not a labflux users file ({exc})") from None
    users = data.get("users") if isinstance(data, dict) else None
    if not isinstance(users, list) or data.get("schema") != USERS_SCHEMA:
        raise UserError(f"--users-file {path}: not a labflux users file (schema {USERS_SCHEMA} with a list of users)")
    good = []
    for u in users:
        if (
            isinstance(u, dict)
            and isinstance(u.get("name"), str)
            and u.get("role") in ROLES
            and isinstance(u.get("sha256"), str)
            and re.fullmatch(r"[0-9a-f]{64}", u["sha256"])
        ):
            good.append(u)
        else:
            raise UserError(f"--users-file {path}: a user entry is damaged ({str(u)[:80]}); remove it or the file")
    return good


def _write_users(path: pathlib.Path, users: list[dict]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(json.dumps({"schema": USERS_SCHEMA, "users": users}, indent=1) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except OSError as exc:
        raise UserError(f"--users-file {path}: cannot write it ({exc.strerror})") from None


def add_user(path, name: str, role: str) -> str:
    """A new token for ``name`` with ``role``, its hash kept in ``path``; the token is returned
    (to be shown once: it is kept nowhere). A name already there is refused."""
    check_name(name)
    check_role(role)
    path = pathlib.Path(path)
    users = read_users(path)
    if any(u["name"] == name for u in users):
        raise UserError(f"--add-user {name}: already in {path} (--remove-user {name} first for a new token)")
    token = new_token()
    users.append({"name": name, "role": role, "sha256": token_hash(token), "created_utc": _utc()})
    _write_users(path, users)
    return token


def remove_user(path, name: str) -> None:
    path = pathlib.Path(path)
    users = read_users(path)
    if not any(u["name"] == name for u in users):
        raise UserError(f"--remove-user {name}: no such user in {path}")
    _write_users(path, [u for u in users if u["name"] != name])


def list_users(path) -> list[tuple[str, str]]:
    """(name, role) of each user: never a token, never a hash."""
    return [(u["name"], u["role"]) for u in read_users(path)]


class UserBook:
    """The tokens a server knows: its shared one and the users file's, read again when the file
    changes (``--add-user`` while it serves); ``who(token)`` is the identity, or None."""

    def __init__(self, shared_token: str, shared_role: str = "observer", path=None):
        self.shared_token = shared_token
        self.shared = Identity(SHARED, check_role(shared_role))
        self.path = pathlib.Path(path) if path is not None else None
        self._seen: tuple | None = None
        self._users: list[dict] = []
        self.reload()

    def _signature(self) -> tuple | None:
        if self.path is None:
            return None
        try:
            st = self.path.lstat()
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size, st.st_ino, st.st_mode)

    def reload(self) -> None:
        sig = self._signature()
        if sig == self._seen:
            return
        self._users = read_users(self.path) if self.path is not None else []
        self._seen = sig

    def roles(self) -> set[str]:
        return {u["role"] for u in self._users} | {self.shared.role}

    def who(self, token: str | None) -> Identity | None:
        if not token:
            return None
        if hmac.compare_digest(token.encode("utf-8", "replace"), self.shared_token.encode("ascii")):
            return self.shared
        try:
            self.reload()
        except UserError:
            pass  # damaged while serving: the users read last stay
        digest = token_hash(token).encode("ascii")
        found = None
        for u in self._users:  # every one compared: the time says nothing of which matched
            if hmac.compare_digest(digest, u["sha256"].encode("ascii")):
                found = Identity(u["name"], u["role"])
        return found
