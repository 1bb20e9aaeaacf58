"""The run lock: the process writing a run folder holds it, so a reader tells a live run from one
whose process is gone (kill -9, a full disk or a read-only folder that ended it before its
manifest could say so), and a second process cannot write the same run (two ``--resume``).

The lock is an advisory ``flock`` on ``.labflux-run.lock`` in the run folder, as the instruments'
port locks are (``labflux.drivers.locks``): the kernel drops it when its process ends, even by
kill -9, so a lock file nobody holds is a run nobody runs. The file says who took it last.
A reader asks by taking a shared lock for an instant (never blocking, never writing); the
holder takes its exclusive lock retrying for ``TAKE_S``, so a reader's instant never refuses a run.
"""

from __future__ import annotations

import fcntl
import json
import os
import pathlib
import socket
import time

from labflux.errors import UserError

#: the lock's file in the run folder (hidden: not a file of the run's data)
LOCK_NAME = ".labflux-run.lock"
#: how long a run retries taking its lock while a reader holds it for an instant [s]
TAKE_S = 2.0

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


class RunLock:
    """The lock of one run folder, held by the process that runs it (``acquire``/``release``)."""

    def __init__(self, run_dir):
        self.path = pathlib.Path(run_dir) / LOCK_NAME
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> RunLock:
        """Take the lock, or a ``UserError`` naming the process that runs the folder now."""
        if self._fd is not None:
            return self
        try:  # never through a symbolic link planted at its name
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | _NOFOLLOW | _CLOEXEC, 0o644)
        except OSError as exc:
            raise UserError(f"{self.path}: cannot take the run's lock ({exc.strerror or exc})") from None
        deadline = time.monotonic() + TAKE_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() < deadline:
                    time.sleep(0.01)
                    continue
                who = _holder(fd)
                os.close(fd)
                raise UserError(
                    f"{self.path.parent}: run by labflux {who} now; stop it (labflux stop "
                    f"{self.path.parent}) or wait for it to end"
                ) from None
        os.ftruncate(fd, 0)
        holder = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S")}
        os.pwrite(fd, json.dumps(holder).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def _holder(fd: int) -> str:
    try:
        who = json.loads(os.pread(fd, 4096, 0))
        return f"process {who['pid']} on {who['host']} (since {who['since']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


def lock_held(run_dir) -> bool | None:
    """Whether a live process holds the run folder's lock: True, False (its lock file is there
    and nobody holds it: the process is gone), None (no lock file: a run of before the lock, or
    a folder that cannot be read)."""
    path = pathlib.Path(run_dir) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY | _NOFOLLOW | _CLOEXEC)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return None
    finally:
        os.close(fd)  # closing drops the shared lock taken, if it was
    return False
