"""One instrument, one owner: a link holds a lock on its port for as long as it is open, so a
second labflux process (a run, an ``instrument`` command) cannot drive the same instrument.

The lock is an advisory ``flock`` on a file per port in ``LABFLUX_LOCK_DIR`` (default
``/tmp/labflux-locks-<uid>``); the kernel drops it when its process ends, even by kill -9, so a
crash never leaves an instrument locked. The file says who holds it.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import TextIO

from labflux.drivers.errors import PortInUse


def lock_dir() -> Path:
    return Path(os.environ.get("LABFLUX_LOCK_DIR") or f"/tmp/labflux-locks-{os.getuid()}")


class PortLock:
    """The lock of one port (a device path, a URL or a VISA resource string)."""

    def __init__(self, port: str):
        self.port = port
        self.path = lock_dir() / f"{hashlib.sha1(port.encode()).hexdigest()[:16]}.lock"
        self._fh: TextIO | None = None

    @property
    def held(self) -> bool:
        return self._fh is not None

    def acquire(self) -> None:
        """Take the lock, or raise ``PortInUse`` naming the process that holds it."""
        if self._fh is not None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.path, "a+", encoding="utf-8")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip()
            fh.close()
            try:
                who = json.loads(holder)
                text = f"process {who['pid']} ({who['command']}, since {who['since']})"
            except (ValueError, KeyError, TypeError):
                who, text = None, "another process"
            error = PortInUse(f"{self.port}: in use by labflux {text}; stop it, or wait for it to finish")
            error.holder = who if isinstance(who, dict) else None  #: the lock file's pid, command, port, since
            raise error from None
        fh.seek(0)
        fh.truncate()
        fh.write(
            json.dumps(
                {
                    "pid": os.getpid(),
                    "command": " ".join(sys.argv[:4]) or "python",
                    "port": self.port,
                    "since": time.strftime("%Y-%m-%dT%H:%M:%S"),
                }
            )
        )
        fh.flush()
        self._fh = fh

    def release(self) -> None:
        if self._fh is None:
            return
        fh, self._fh = self._fh, None
        try:
            fh.truncate(0)
            fcntl.flock(fh, fcntl.LOCK_UN)
        finally:
            fh.close()


class Unowned:
    """No lock: the port opened past its holder (``Transport(..., take_lock=False)``), for an
    emergency off when the process that holds it does not answer."""

    held = False

    def __init__(self, port: str):
        self.port = port

    def acquire(self) -> None:
        pass

    def release(self) -> None:
        pass
