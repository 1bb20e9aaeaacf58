"""Writing files that a planted symbolic link cannot redirect, and reading files a person names
without trusting what they are.

A file is created under a name of its own: whatever is at that name already (a stale
temporary file, a symbolic link someone left there) is removed first, and the new file is
opened with ``O_EXCL | O_NOFOLLOW``, so the bytes always land in the folder named, never
through a link to somewhere else. ``os.replace`` then renames it over the final name, which
replaces a link there instead of writing through it. A temporary file is removed when writing
it fails (a full disk leaves no ``.tmp`` behind).

A file a person names (a protocol, a rig file) is read by ``read_regular``: only a regular
file (not a device such as ``/dev/zero``, a FIFO, a socket or a folder), its size checked
before reading (``stat``) and while reading (at most ``limit_bytes + 1`` bytes are read, so a
file that grows under the reader is caught too). It is opened non-blocking: a FIFO put in its
place between the check and the open does not hang the open, and is refused by ``fstat``.
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_NONBLOCK = getattr(os, "O_NONBLOCK", 0)


class NotRegularFile(OSError):
    """What a person named is not a regular file: ``kind`` says what it is ("a folder", ...)."""

    def __init__(self, path, kind: str):
        super().__init__(f"{path}: {kind}, not a regular file")
        self.kind = kind


class FileTooLarge(OSError):
    """A file over the reader's limit (``size_bytes``: at least that many)."""

    def __init__(self, path, size_bytes: int, limit_bytes: int):
        super().__init__(f"{path}: {size_bytes} bytes, over the {limit_bytes}-byte limit")
        self.size_bytes, self.limit_bytes = size_bytes, limit_bytes


def file_kind(mode: int) -> str:
    """What a file of this ``st_mode`` is, in words."""
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a FIFO (a named pipe)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "a regular file" if stat.S_ISREG(mode) else "not a file"


def read_regular(path, limit_bytes: int) -> bytes:
    """The bytes of the regular file at ``path`` (a symbolic link to one is followed), at most
    ``limit_bytes``: ``NotRegularFile`` for anything else, ``FileTooLarge`` for a larger one
    (checked before reading and while reading), ``OSError`` as the system gives it."""
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise NotRegularFile(path, file_kind(st.st_mode))
    if st.st_size > limit_bytes:
        raise FileTooLarge(path, st.st_size, limit_bytes)
    fd = os.open(path, os.O_RDONLY | _NONBLOCK | _CLOEXEC)
    try:
        st = os.fstat(fd)  # what was opened, which may not be what was checked
        if not stat.S_ISREG(st.st_mode):
            raise NotRegularFile(path, file_kind(st.st_mode))
        chunks: list[bytes] = []
        got = 0
        while got <= limit_bytes:
            chunk = os.read(fd, limit_bytes + 1 - got)
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
    finally:
        os.close(fd)
    if got > limit_bytes:
        raise FileTooLarge(path, got, limit_bytes)
    return b"".join(chunks)


def _clear(path: Path) -> None:
    """Remove a file or link at ``path`` (never a folder: that is an error to report)."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(21, "Is a directory", str(path))
    os.unlink(path)


def open_new(path, read_back: bool = False):
    """A new, empty file at ``path`` opened for writing (binary); with ``read_back`` also for
    reading what was written (``w+b``)."""
    path = Path(path)
    _clear(path)
    flags = (os.O_RDWR if read_back else os.O_WRONLY) | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC
    fd = os.open(path, flags, 0o644)
    return os.fdopen(fd, "w+b" if read_back else "wb")


def open_append(path):
    """``path`` opened for appending text (UTF-8), created when missing; a symbolic link there
    is refused (``OSError``: too many levels of symbolic links), not followed."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | _NOFOLLOW | _CLOEXEC, 0o644)
    return os.fdopen(fd, "a", encoding="utf-8")


def atomic_write_bytes(path, data: bytes, durable: bool = True) -> str:
    """``data`` into ``path`` through ``path.tmp`` and a rename; its SHA-256 (hex)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open_new(tmp) as fh:
            fh.write(data)
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        remove_quietly(tmp)
        raise
    return hashlib.sha256(data).hexdigest()


def remove_quietly(path) -> None:
    """Remove a temporary file if it is there (a link is removed, not its target)."""
    try:
        if not stat.S_ISDIR(os.lstat(path).st_mode):
            os.unlink(path)
    except OSError:
        pass
