"""Confirming an operator step that waits for a person: whoever comes first counts.

When a run waits for a person (a console prompt), the runner journals ``operator_waiting``
with a number ``wait`` unique in the run. The step is confirmed by creating the file
``operator-NNNN.confirmed.json`` in the run folder, exclusively (``O_EXCL``): the console's Enter
and the web page's button (``labflux serve --allow-operator``) both try, and the one that
creates it counts; the other finds it there. The runner then journals ``operator_confirmed``
with who confirmed it and from where.

The file is written whole under a temporary name and then linked to its own (``os.link``:
exclusive and atomic), so a reader never finds it half written. It and its temporary name
are the only things ``labflux serve`` ever writes into a run folder.

Whether a web page can confirm at all: a server started with ``--allow-operator`` holds a
shared lock on ``CONFIRMER_LOCK_NAME`` in each folder of runs it serves, for as long as it
runs (``offer_confirmations``); the console offers the page only while one does
(``web_can_confirm``), so it never points a person at a page that cannot take the step.
"""

from __future__ import annotations

import fcntl
import json
import os
import pathlib

from labflux.store.writer import utc_now

#: Where a wait's confirmation goes, in the run folder.
CONFIRMATION_NAME = "operator-{wait:04d}.confirmed.json"
#: Who may confirm a step.
CONFIRMERS = ("console", "web")
#: In a folder of runs: held (shared) by each ``labflux serve --allow-operator`` serving it.
CONFIRMER_LOCK_NAME = ".labflux-serve-confirms.lock"


def confirmation_path(run_dir, wait: int) -> pathlib.Path:
    if isinstance(wait, bool) or not isinstance(wait, int) or not 0 <= wait < 10_000:
        raise ValueError(f"operator wait number {wait!r}: must be an integer 0-9999")
    return pathlib.Path(run_dir) / CONFIRMATION_NAME.format(wait=wait)


def claim_confirmation(run_dir, wait: int, by: str, address: str | None = None, user: str | None = None) -> bool:
    """Confirm wait ``wait`` of the run in ``run_dir`` as ``by`` (from ``address``; ``user``: the
    web page's person, ``labflux serve``'s user name); False when it was already confirmed (by
    whoever came first). Never follows a symlink, never overwrites."""
    if by not in CONFIRMERS:
        raise ValueError(f"confirmed by {by!r}: must be one of {CONFIRMERS}")
    path = confirmation_path(run_dir, wait)
    record = {"wait": wait, "by": by, "address": address, "utc": utc_now()}
    if user is not None:
        record["user"] = user
    if path.exists() or path.is_symlink():
        return False
    temporary = path.with_name(f"{path.name}.{os.getpid()}-{os.urandom(4).hex()}.tmp")
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(temporary, flags, 0o644)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(temporary, path, follow_symlinks=False)  # exclusive: the first one made counts
        except FileExistsError:
            return False
    finally:
        os.unlink(temporary)
    return True


def read_confirmation(run_dir, wait: int) -> dict | None:
    """Who confirmed wait ``wait`` (``{"by", "address", "utc"}``), None while nobody has. A file
    being written (empty, torn) reads as confirmed by an unknown confirmer."""
    path = confirmation_path(run_dir, wait)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except OSError:
        return {"wait": wait, "by": "unknown", "address": None}
    try:
        record = json.loads(text)
    except json.JSONDecodeError:
        return {"wait": wait, "by": "unknown", "address": None}
    return record if isinstance(record, dict) else {"wait": wait, "by": "unknown", "address": None}


class ConfirmationDoor:
    """One wait of one run, for the operator that prompts the person (``ConsoleOperator``)."""

    def __init__(self, run_dir, wait: int):
        self.run_dir = pathlib.Path(run_dir)
        self.wait = wait

    def claim(self, by: str, address: str | None = None, user: str | None = None) -> bool:
        return claim_confirmation(self.run_dir, self.wait, by, address, user)

    def confirmation(self) -> dict | None:
        return read_confirmation(self.run_dir, self.wait)

    def web_can_confirm(self) -> bool:
        return web_can_confirm(self.run_dir)


def offer_confirmations(runs_dir) -> int | None:
    """Say, for as long as this process runs (or until ``os.close`` of the returned descriptor),
    that a web page can confirm the steps of the runs in ``runs_dir``; None where the folder
    cannot take the lock file (read-only): then nobody is told so."""
    try:
        fd = os.open(
            pathlib.Path(runs_dir) / CONFIRMER_LOCK_NAME, os.O_RDONLY | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644
        )
    except OSError:
        return None
    fcntl.flock(fd, fcntl.LOCK_SH)
    return fd


def web_can_confirm(run_dir) -> bool:
    """Whether a ``labflux serve --allow-operator`` serving the folder of this run runs now."""
    path = pathlib.Path(os.path.realpath(run_dir)).parent / CONFIRMER_LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True  # a server holds it
    except OSError:
        return False
    finally:
        os.close(fd)  # closing drops a lock taken here
    return False
