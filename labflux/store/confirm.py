"""Confirming an operator step that waits for a person: whoever comes first counts.

When a run waits for a person (a console prompt), the runner journals ``operator_waiting``
with a number ``wait`` unique in the run. The step is confirmed by creating the file
``operator-NNNN.confirmed.json`` in the run folder, exclusively (``O_EXCL``): the console's Enter
and the web page's button (``labflux serve --allow-operator``) both try, and the one that
creates it counts; the other finds it there. The runner then journals ``operator_confirmed``
with who confirmed it and from where.

This file is the only thing ``labflux serve`` ever writes into a run folder.

A console prompt offers the web page only when a server can take the confirmation: a ``labflux
serve --allow-operator`` says so while it serves (``announce_server``: a notice
``serve/PID.json`` in ``LABFLUX_LOCK_DIR``, default ``/tmp/labflux-locks-<uid>``, beside the port
locks; removed when it stops, ignored once its process is gone), and ``confirming_servers``
lists the live ones that serve the folder a run is in. Otherwise the prompt says to confirm at
the console (the page of a server started later still confirms: the door above is the same).
"""

from __future__ import annotations

import json
import os
import pathlib
import tempfile

from labflux.store.writer import utc_now

#: Where a wait's confirmation goes, in the run folder.
CONFIRMATION_NAME = "operator-{wait:04d}.confirmed.json"
#: Who may confirm a step.
CONFIRMERS = ("console", "web")


def confirmation_path(run_dir, wait: int) -> pathlib.Path:
    if isinstance(wait, bool) or not isinstance(wait, int) or not 0 <= wait < 10_000:
        raise ValueError(f"operator wait number {wait!r}: must be an integer 0-9999")
    return pathlib.Path(run_dir) / CONFIRMATION_NAME.format(wait=wait)


def claim_confirmation(run_dir, wait: int, by: str, address: str | None = None) -> bool:
    """Confirm wait ``wait`` of the run in ``run_dir`` as ``by`` (from ``address``); False when it
    was already confirmed (by whoever came first). Never follows a symlink, never overwrites."""
    if by not in CONFIRMERS:
        raise ValueError(f"confirmed by {by!r}: must be one of {CONFIRMERS}")
    path = confirmation_path(run_dir, wait)
    record = {"wait": wait, "by": by, "address": address, "utc": utc_now()}
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, flags, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())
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

    def claim(self, by: str, address: str | None = None) -> bool:
        return claim_confirmation(self.run_dir, self.wait, by, address)

    def confirmation(self) -> dict | None:
        return read_confirmation(self.run_dir, self.wait)


# -- which servers can confirm a run's steps ------------------------------------------------------


def servers_dir() -> pathlib.Path:
    """Where serving ``labflux serve`` processes leave their notice: ``serve/`` in the port locks'
    folder (``LABFLUX_LOCK_DIR``, as ``drivers/locks.py``)."""
    base = os.environ.get("LABFLUX_LOCK_DIR") or f"/tmp/labflux-locks-{os.getuid()}"
    return pathlib.Path(base) / "serve"


def announce_server(folders, allow_operator: bool, address: str) -> pathlib.Path:
    """This process serves the runs in ``folders`` at ``address`` (its URL without the token);
    ``allow_operator``: it confirms their operator steps. Returns the notice, for
    ``withdraw_server``."""
    where = servers_dir()
    where.mkdir(parents=True, exist_ok=True)
    notice = where / f"{os.getpid()}.json"
    record = {
        "pid": os.getpid(),
        "folders": [os.path.realpath(f) for f in folders],
        "allow_operator": bool(allow_operator),
        "address": address,
        "utc": utc_now(),
    }
    fd, tmp = tempfile.mkstemp(dir=where, prefix=f".{notice.name}.", suffix=".tmp")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(json.dumps(record))
    os.replace(tmp, notice)
    return notice


def withdraw_server(notice) -> None:
    try:
        pathlib.Path(notice).unlink()
    except OSError:
        pass


def confirming_servers(run_dir) -> list[str]:
    """The addresses of the live ``labflux serve --allow-operator`` processes on this machine
    that serve the folder ``run_dir`` is in (its run page can confirm a step), oldest first."""
    folder = os.path.realpath(pathlib.Path(run_dir).parent)
    found = []
    try:
        notices = sorted(servers_dir().glob("*.json"))
    except OSError:
        return []
    for notice in notices:
        try:
            record = json.loads(notice.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if not isinstance(record, dict) or not record.get("allow_operator"):
            continue
        pid = record.get("pid")
        if not isinstance(pid, int) or not _alive(pid):
            continue
        if folder in (record.get("folders") or []):
            found.append((record.get("utc") or "", str(record.get("address") or f"process {pid}")))
    return [address for _, address in sorted(found)]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's: alive
        return True
    return True
