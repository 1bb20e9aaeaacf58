"""What a person does from ``labflux serve``'s pages beyond seeing: stop a run (an operator),
start a queued protocol or campaign and resume a stopped run or campaign (an admin).

- A stop goes through ``labflux.safety.stop_run``, the path of ``labflux stop``, in the server's
  process (on a worker thread): the run's process is asked to stop; the request's reason names
  the person (``web page: operator ada from 10.0.0.7``) and the run journals it in its
  ``interrupted`` record (``stopped on request (web page: operator ada …, process N)``). A
  hardware run whose process does not answer gets the off over its generator's port when the
  server was given the generator's model (``labflux serve`` passes the hardware rig file's
  ``GeneratorConfig``: the web does not import the backends).
- A start or a resume is a ``labflux run …`` / ``labflux campaign run …`` child process in a
  session of its own (``start_new_session``), its output in a log file beside the queue: the
  server never drives the rig itself, and the run goes on when the server stops.
- The queue: ``*.toml`` files in ``queue/`` under a served folder; a file with ``[[run]]`` tables
  is a campaign, any other a protocol. Starting one claims it once (``queue/.NAME.started.json``,
  made exclusively, saying who and when); its run or campaign folder goes into the served folder.
- Every action, allowed or refused, is a line of the served folder's actions log
  (``ACTIONS_LOG_NAME``: JSON lines, appended and synced): when, who, their role, from where,
  what, on what, and how it went. A stop is also in the run's own journal (above).
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import shlex
import subprocess
import sys
import time
import tomllib

from labflux.safefile import open_append
from labflux.safety.stop_run import stop_run
from labflux.store.reader import read_manifest
from labflux.web.users import Identity

QUEUE_DIR_NAME = "queue"
#: The server's actions log, in each served folder.
ACTIONS_LOG_NAME = ".labflux-serve-actions.jsonl"
#: A queued file's name (its stem names it on the page).
QUEUE_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]{0,120}\.toml")
#: How long a start or resume waits to see its child alive before saying it started [s].
START_CHECK_S = 1.0
#: How long the web's stop waits for the run's first answer and then its final state [s]
#: (``labflux stop``'s defaults).
STOP_ANSWER_S, STOP_FINISH_S = 5.0, 30.0


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def journal_action(root, identity: Identity, address: str | None, action: str, target: str, outcome: str, **more):
    """One line of ``root``'s actions log."""
    record = {
        "utc": _utc(),
        "who": identity.name,
        "role": identity.role,
        "address": address,
        "action": action,
        "target": target,
        "outcome": outcome,
        **more,
    }
    with open_append(pathlib.Path(root) / ACTIONS_LOG_NAME) as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_actions(root, last: int = 50) -> list[dict]:
    try:
        lines = (pathlib.Path(root) / ACTIONS_LOG_NAME).read_text(encoding="utf-8").splitlines()
    except OSError:
        return []
    out = []
    for line in lines[-last:]:
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def who_asks(identity: Identity, address: str | None) -> str:
    return f"web page: {identity.role} {identity.name}" + (f" from {address}" if address else "")


def stop(run_dir, identity: Identity, address: str | None, generator_model=None) -> dict:
    """Stop the run in ``run_dir`` as ``labflux stop`` does, the person named in the request."""
    report = stop_run(
        run_dir,
        answer_s=STOP_ANSWER_S,
        finish_s=STOP_FINISH_S,
        generator_model=generator_model,
        reason=who_asks(identity, address),
    )
    return {"state": report.state, "lines": report.lines}


# -- the queue --------------------------------------------------------------------------------


def queue_entries(root) -> list[dict]:
    """The queued files of one served folder: name, kind, and who started it (None: queued)."""
    folder = pathlib.Path(root) / QUEUE_DIR_NAME
    try:
        names = sorted(e.name for e in os.scandir(folder) if e.is_file(follow_symlinks=False))
    except OSError:
        return []
    out = []
    for name in names:
        if not QUEUE_NAME_RE.fullmatch(name):
            continue
        kind = queued_kind(folder / name)
        claim = _read_json(folder / f".{name}.started.json")
        out.append({"name": name, "kind": kind, "started": claim})
    return out


def queued_kind(path: pathlib.Path) -> str:
    """ "campaign" (``[[run]]`` tables), "protocol", or "unreadable"."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return "unreadable"
    return "campaign" if isinstance(data.get("run"), list) else "protocol"


def _read_json(path: pathlib.Path) -> dict | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


class Refused(Exception):
    """An action refused: ``status`` (404, 409) and a one-line reason."""

    def __init__(self, status: int, reason: str):
        super().__init__(reason)
        self.status = status


def labflux_argv(words: list[str]) -> list[str]:
    """``labflux WORDS…`` as this Python runs it."""
    return [sys.executable, "-m", "labflux.cli", *words]


def start_queued(root, name: str, identity: Identity, address: str | None) -> dict:
    """Start ``queue/NAME`` of the served folder ``root`` (claimed once) as a child process."""
    root = pathlib.Path(root)
    folder = root / QUEUE_DIR_NAME
    path = folder / name
    if not QUEUE_NAME_RE.fullmatch(name or "") or not path.is_file() or path.is_symlink():
        raise Refused(404, f"no such queued file: {name}")
    kind = queued_kind(path)
    if kind == "unreadable":
        raise Refused(409, f"{name}: not a TOML file")
    claim = folder / f".{name}.started.json"
    record = {"by": identity.name, "role": identity.role, "address": address, "utc": _utc()}
    try:
        fd = os.open(claim, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
    except FileExistsError:
        raise Refused(409, f"{name}: started already ({_read_json(claim) or 'by someone'})") from None
    words = ["campaign", "run", str(path), "--out", str(root)] if kind == "campaign" else ["run", str(path)]
    if kind == "protocol":
        words += ["--out", str(root), "--quiet"]
    try:
        pid, log = spawn(words, folder, f"{pathlib.Path(name).stem}.{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}")
    except BaseException:
        os.close(fd)
        claim.unlink(missing_ok=True)  # it did not start: it stays queued
        raise
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(json.dumps({**record, "pid": pid, "log": log.name}) + "\n")
    return {"started": name, "kind": kind, "pid": pid, "log": f"{QUEUE_DIR_NAME}/{log.name}"}


def resume_words(run_dir) -> list[str]:
    """The words after ``labflux`` of the command the run's manifest says resumes it; a command
    that is not ``labflux run … --resume …`` or ``labflux campaign run … --resume …`` is refused."""
    command = read_manifest(run_dir).get("resume_command")
    if not isinstance(command, str) or not command.strip():
        raise Refused(409, "the run's manifest gives no command to resume it")
    try:
        words = shlex.split(command)
    except ValueError:
        raise Refused(409, "the run's resume command cannot be read") from None
    if words[:2] != ["labflux", "run"] or "--resume" not in words:
        raise Refused(409, f"the run's resume command is not labflux run … --resume: {command}")
    if any(w == "--notify" or w.startswith("--notify=") for w in words):
        # a command of the shell's from a file in the run folder: not run on a web page's word
        raise Refused(409, f"the run's resume command runs a --notify command: resume it at the console: {command}")
    return words[1:]


def resume_run(run_dir, status: str, alive: bool, identity: Identity, address: str | None) -> dict:
    """Resume the stopped run in ``run_dir`` with the command its manifest records."""
    if status == "complete":
        raise Refused(409, "the run is complete: nothing to resume")
    if status == "running" or alive:
        raise Refused(409, "the run is still running (its process holds it): stop it first")
    words = resume_words(run_dir)
    if "--quiet" not in words:
        words.append("--quiet")
    run_dir = pathlib.Path(run_dir)
    pid, log = spawn(words, run_dir.parent, f".resume-{run_dir.name}.{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}")
    return {"resumed": run_dir.name, "pid": pid, "command": shlex.join(["labflux", *words])}


#: The children started, reaped when they end (they run on in sessions of their own).
_children: list[subprocess.Popen] = []


def spawn(words: list[str], log_folder: pathlib.Path, stem: str) -> tuple[int, pathlib.Path]:
    """``labflux WORDS…`` detached (a session of its own, no terminal), its output in
    ``log_folder/STEM.log``; the child's pid once it has lived ``START_CHECK_S`` (a child that
    failed at once: ``Refused`` 409 with its last line)."""
    _children[:] = [c for c in _children if c.poll() is None]
    log = log_folder / f"{stem}.log"
    with open(log, "ab") as out:
        child = subprocess.Popen(
            labflux_argv(words),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            close_fds=True,
        )
    try:
        code = child.wait(START_CHECK_S)
    except subprocess.TimeoutExpired:
        _children.append(child)
        return child.pid, log
    if code == 0:
        return child.pid, log
    try:
        last = log.read_text(encoding="utf-8", errors="replace").strip().splitlines()[-1:]
    except OSError:
        last = []
    raise Refused(409, f"labflux {words[0]} exited {code} at once: {last[0] if last else 'no output'}")
