"""Atomic file output: a temp file beside the target, fsync, rename over it.

In:  a target path and the bytes to write (a list of chunks).
Out: the file, complete, or no change at all; a one-line PrepError when it can't be written.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
from pathlib import Path

from prep.errors import PrepError


def write_atomically(path: Path, parts: list[bytes], *, what: str = "output") -> None:
    """Write to a temp file beside `path`, fsync, rename over; nothing is left on failure."""
    directory = path.parent
    # O_EXCL with our own name instead of mkstemp: mkstemp makes the file 0600, and the
    # rename would carry that over to the output; 0666 here lets the umask decide.
    tmp = directory / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0),
                     0o666)
    except OSError as e:
        raise PrepError(f"cannot write {what}: {_why(e, directory)}", path=str(path)) from None
    try:
        with os.fdopen(fd, "wb") as f:
            for chunk in parts:
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise PrepError(f"cannot write {what}: {_why(e, directory)}", path=str(path)) from None
        raise
    _fsync_directory(directory)


def _why(e: OSError, directory: Path) -> str:
    if e.errno == errno.ENOENT:
        return f"directory {str(directory)!r} does not exist"
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"directory {str(directory)!r} is not writable ({e.strerror})"
    if e.errno == errno.EISDIR:
        return "the output path is a directory"
    return e.strerror or str(e)


def _fsync_directory(directory: Path) -> None:
    # Makes the rename itself durable; not possible on every OS / filesystem, and the file
    # is complete either way, so failures are ignored.
    with contextlib.suppress(OSError, AttributeError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
