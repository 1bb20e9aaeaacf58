"""The emergency stop: asking the process that holds the rig (a run, ``instrument shaker set``)
to stop, from another process (``labflux instrument shaker off``, ``labflux stop RUN_DIR``, and
``labflux.shaker_off``, ``labflux.stop`` from Python).

The request is a file, not a signal. The holder polls for it on a thread of its own (a
``StopListener``), so the request reaches a run whatever thread it runs on (``labflux.run`` in
a notebook: a SIGTERM there would end the process with the generator left on), carries who
asked and why, and is answered in a file beside it, so the asker learns the holder's own
confirmed state instead of guessing it from a process that went away. A process id that is
not a labflux listener (an older labflux, a stopped process) simply does not answer.

Files, in ``stop/`` beside the port locks (``LABFLUX_LOCK_DIR``, as ``drivers/locks.py``):
``<pid>.request.json`` (``id``, ``from_pid``, ``reason``, ``utc``), written by the asker;
``<pid>.answer.json`` (``id``, ``state``: "stopping", then "off" or "unknown", ``detail``,
``run_dir``), written by the holder. Both are replaced whole (written aside, then renamed).

The holder answers "stopping" at once; its run stops at its next beat (a chunk of balance
readings, a step) as Ctrl-C stops it (shaker ramped down and off, files closed, the state in
the journal and manifest) and answers with the state its shutdown confirmed. If its loop does
not get there within ``grace_s`` (a long call, an operator step), the listener switches the
output off itself over the path that does not wait on a busy link (``Rig.emergency_off``): "off"
is answered when the generator confirmed it; otherwise the answer stays "stopping" (with what
was sent) and the final word is the holder's own shutdown's, so an asker never reads "unknown"
from the listener just before the shutdown confirms off. The run stops at its next beat. A request stays
until it is answered: a stopped holder that runs again stops. Requests older than the
listener are stale (a process id used again) and removed.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

#: the run's logger, by its name (``labflux.running.runlog.log``: safety does not import running)
log = logging.getLogger("labflux.run")

#: how long an asker waits for the holder's first answer by default (the product's own timeout)
ANSWER_S = 5.0
#: how long it then waits for the holder's confirmed state
FINISH_S = 30.0
#: how long a holder's loop has to stop before its listener switches the output off itself
GRACE_S = 3.0


def stop_dir() -> Path:
    """Where requests and answers are: ``stop/`` in the port locks' folder."""
    base = os.environ.get("LABFLUX_LOCK_DIR") or f"/tmp/labflux-locks-{os.getuid()}"
    return Path(base) / "stop"


def _paths(pid: int) -> tuple[Path, Path]:
    d = stop_dir()
    return d / f"{pid}.request.json", d / f"{pid}.answer.json"


def _write_whole(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(json.dumps(data), encoding="utf-8")
    os.replace(tmp, path)


def _read(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's: alive
        return True
    return True


class StopRequested(KeyboardInterrupt):
    """A person asked this run to stop from another process (``labflux stop``, ``instrument
    shaker off``): it stops as Ctrl-C stops it."""


# -- the holder's side ----------------------------------------------------------------------------


class StopListener:
    """Watches for a stop request addressed to this process; ``on_request(request)`` is told
    once (from the listener's thread). ``fallback_off()`` (-> "off" | "unknown") switches the
    output off when no final answer came ``grace_s`` after the request. ``answer(state,
    detail)``: the holder's final word (the state its shutdown confirmed)."""

    def __init__(
        self,
        on_request: Callable[[dict], None],
        fallback_off: Callable[[], str] | None = None,
        run_dir: Path | str | None = None,
        grace_s: float = GRACE_S,
        poll_s: float = 0.2,
    ):
        self.on_request = on_request
        self.fallback_off = fallback_off
        self.run_dir = str(run_dir) if run_dir is not None else None
        self.grace_s = float(grace_s)
        self.poll_s = float(poll_s)
        self.pid = os.getpid()
        self.request_path, self.answer_path = _paths(self.pid)
        self.request: dict | None = None
        self._started = time.time()
        self._final = threading.Event()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="labflux-stop-listener", daemon=True)

    @property
    def requested(self) -> bool:
        return self.request is not None

    def start(self) -> StopListener:
        try:  # a request left for an earlier process of this id is not ours
            if self.request_path.stat().st_mtime < self._started - 1.0:
                self.request_path.unlink()
        except OSError:
            pass
        self._thread.start()
        return self

    def answer(self, state: str, detail: str) -> None:
        """The final answer to a request, if one came ("off" only when confirmed)."""
        with self._lock:
            if self.request is None:
                return
            self._final.set()
            _write_whole(
                self.answer_path,
                {
                    "id": self.request.get("id"),
                    "pid": self.pid,
                    "state": state,
                    "detail": detail,
                    "run_dir": self.run_dir,
                    "utc": _utc(),
                },
            )
            try:
                self.request_path.unlink()
            except OSError:
                pass

    def close(self, state: str | None = None, detail: str = "") -> None:
        """Stop listening; a request still unanswered gets ``state`` and ``detail``."""
        if state is not None:
            self.answer(state, detail)
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2)

    def _watch(self) -> None:
        while not self._stop.wait(self.poll_s):
            request = _read(self.request_path)
            if request is None:
                continue
            self.request = request
            _write_whole(
                self.answer_path,
                {
                    "id": request.get("id"),
                    "pid": self.pid,
                    "state": "stopping",
                    "detail": "stopping",
                    "run_dir": self.run_dir,
                    "utc": _utc(),
                },
            )
            log.warning("stop requested by process %s: %s", request.get("from_pid"), request.get("reason"))
            try:
                self.on_request(request)
            except Exception as exc:  # noqa: BLE001 - the fallback below still switches the output off
                log.error("stop request: %s", exc)
            if self._final.wait(self.grace_s) or self._stop.is_set():
                return
            state = "unknown"
            if self.fallback_off is not None:
                try:
                    state = self.fallback_off()
                except Exception as exc:  # noqa: BLE001 - the state stays unknown, and is said to be
                    log.error("stop request: switching the output off failed: %s", exc)
            log.warning(
                "stop request: the loop did not stop within %g s; output switched off at once: %s", self.grace_s, state
            )
            late = f"the holder's loop did not stop within {self.grace_s:g} s; its stop listener sent the output off at once"
            with self._lock:
                if self._final.is_set():  # the holder's shutdown answered meanwhile: its word stands
                    return
            if state == "off":
                self.answer("off", f"{late}: off (confirmed by the generator); the run stops at its next step")
                return
            # not confirmed here (the link busy, or already closed by the holder's own shutdown):
            # no final word from the listener, which would be read before the shutdown's own
            # (the asker said "UNKNOWN", then found the output off): the holder's answer stays due
            with self._lock:
                if self._final.is_set():
                    return
                _write_whole(
                    self.answer_path,
                    {
                        "id": request.get("id"),
                        "pid": self.pid,
                        "state": "stopping",
                        "detail": f"{late}, not confirmed by the generator yet; waiting for the holder's shutdown",
                        "run_dir": self.run_dir,
                        "utc": _utc(),
                    },
                )
            return


# -- the asker's side -----------------------------------------------------------------------------


@dataclass
class StopOutcome:
    pid: int
    alive: bool  #: the process existed when asked
    answered: bool  #: it answered the request (at least "stopping")
    state: str | None  #: its final word: "off" (confirmed), "unknown", None (no final answer)
    detail: str
    run_dir: str | None
    request_path: Path


def ask_to_stop(
    pid: int, reason: str, answer_s: float = ANSWER_S, finish_s: float = FINISH_S, poll_s: float = 0.05
) -> StopOutcome:
    """Ask process ``pid`` to stop; wait ``answer_s`` for its answer and ``finish_s`` more for its
    final state. The request stays where no answer came (the holder stops when it runs again)."""
    request_path, answer_path = _paths(pid)
    if not process_alive(pid):
        return StopOutcome(pid, False, False, None, "the process is gone", None, request_path)
    rid = uuid.uuid4().hex
    _write_whole(request_path, {"id": rid, "from_pid": os.getpid(), "reason": reason, "utc": _utc()})
    answer = None
    deadline = time.monotonic() + answer_s
    while time.monotonic() < deadline:
        got = _read(answer_path)
        if got is not None and got.get("id") == rid:
            answer = got
            break
        if not process_alive(pid):
            break
        time.sleep(poll_s)
    if answer is None:
        return StopOutcome(pid, process_alive(pid), False, None, "no answer", None, request_path)
    deadline = time.monotonic() + finish_s
    while answer.get("state") == "stopping" and time.monotonic() < deadline:
        time.sleep(poll_s)
        got = _read(answer_path)
        if got is not None and got.get("id") == rid:
            answer = got
        elif not process_alive(pid):
            break
    state = answer.get("state")
    return StopOutcome(
        pid,
        True,
        True,
        state if state in ("off", "unknown") else None,
        str(answer.get("detail", "")),
        answer.get("run_dir"),
        request_path,
    )


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
