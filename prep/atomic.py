"""Atomic file output: temp files beside the targets, fsync, rename over them; and the
output directory's lock.

In:  a target path and the bytes to write (a list of chunks), or several such pairs that
     belong together (a .gltf and its .bin); an output directory to claim for one batch.
Out: the file, complete, or no change at all (`write_atomically`); every file of a set
     replaced, or none (`write_set_atomically`); a one-line PrepError when it can't be
     written. `claim_output_dir`: the directory, made if missing and locked for this
     process (OUT/.prep-lock), or a ConfigError saying why not.

Temp names are `.<target name>.<pid>.<8 hex>.tmp`, the target name shortened so that the
whole fits NAME_MAX (255 bytes); prep.jobs.batch sweeps those of dead processes.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
from pathlib import Path

from prep.errors import ConfigError, PrepError

NAME_MAX = 255  # bytes in one path component (Linux, macOS, Windows alike)
LOCK_NAME = ".prep-lock"

# The pid whose child this process must be for its writes to land (`writes_only_for`):
# a batch worker whose batch is gone writes nothing into OUT.
_OWNER_PID: int | None = None


def writes_only_for(parent_pid: int | None) -> None:
    """From now on, refuse to rename a finished temp file over its target unless this
    process's parent is still `parent_pid` (None: always write). A worker calls it at
    start: if its batch dies, the worker is reparented and writes nothing more."""
    global _OWNER_PID
    _OWNER_PID = parent_pid


def _check_owner(path: Path) -> None:
    if _OWNER_PID is not None and os.getppid() != _OWNER_PID:
        raise PrepError("not written: the batch that started this worker is gone", path=str(path))


def write_atomically(path: Path, parts: list[bytes], *, what: str = "output") -> None:
    """Write to a temp file beside `path`, fsync, rename over; nothing is left on failure."""
    write_set_atomically([(Path(path), parts)], what=what)


def write_set_atomically(files: list[tuple[Path, list[bytes]]], *, what: str = "output") -> None:
    """Write several files that belong together (a .gltf and its .bin): every one to its
    temp file first, and only when all are complete, each renamed over its target. A
    failure before the renames changes nothing; one during them (rare: the targets are
    in the same directory) puts back the old files from hard links made beforehand.
    Nothing is left on failure but what was there before."""
    temps: list[Path] = []
    try:
        for path, parts in files:
            temps.append(_write_temp(Path(path), parts, what))
        _check_owner(Path(files[0][0]))
        _rename_all([(tmp, Path(path)) for tmp, (path, _) in zip(temps, files)], what)
    except BaseException:
        for tmp in temps:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        raise
    for directory in {Path(path).parent for path, _ in files}:
        _fsync_directory(directory)


def temp_name(target_name: str) -> str:
    """The temp file name for `target_name`: `.<name>.<pid>.<8 hex>.tmp`, the name cut
    (at a character boundary) so that the whole is at most NAME_MAX bytes."""
    tail = f".{os.getpid()}.{secrets.token_hex(4)}.tmp"
    room = NAME_MAX - 1 - len(tail)
    raw = os.fsencode(target_name)
    if len(raw) > room:
        raw = raw[:room]
        # A cut UTF-8 character would make a name some filesystems refuse: drop its bytes.
        while raw and (raw[-1] & 0xC0) == 0x80:
            raw = raw[:-1]
        if raw and raw[-1] >= 0xC0:
            raw = raw[:-1]
    return "." + os.fsdecode(raw) + tail


def _write_temp(path: Path, parts: list[bytes], what: str) -> Path:
    directory = path.parent
    # O_EXCL with our own name instead of mkstemp: mkstemp makes the file 0600, and the
    # rename would carry that over to the output; 0666 here lets the umask decide.
    tmp = directory / temp_name(path.name)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    except OSError as e:
        raise PrepError(f"cannot write {what}: {_why(e, directory)}", path=str(path)) from None
    try:
        with os.fdopen(fd, "wb") as f:
            for chunk in parts:
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise PrepError(f"cannot write {what}: {_why(e, directory)}", path=str(path)) from None
        raise
    return tmp


def _rename_all(moves: list[tuple[Path, Path]], what: str) -> None:
    """Rename each temp over its target; on a failure, undo the renames done so far."""
    if len(moves) == 1:
        tmp, path = moves[0]
        try:
            os.replace(tmp, path)
        except OSError as e:
            raise PrepError(f"cannot write {what}: {_why(e, path.parent)}", path=str(path)) from None
        return
    backups: dict[Path, tuple[Path | None, bool]] = {p: _hard_link_backup(p) for _, p in moves}
    done: list[Path] = []
    try:
        for tmp, path in moves:
            os.replace(tmp, path)
            done.append(path)
    except OSError as e:
        for path in reversed(done):
            old, existed = backups[path]
            with contextlib.suppress(OSError):
                if old is not None:
                    os.replace(old, path)
                elif not existed:
                    os.unlink(path)
                # else: an old file that could not be linked; the new one is better than none
        failed = moves[len(done)][1]
        raise PrepError(f"cannot write {what}: {_why(e, failed.parent)}", path=str(failed)) from None
    finally:
        for old, _ in backups.values():
            if old is not None:
                with contextlib.suppress(OSError):
                    os.unlink(old)


def _hard_link_backup(path: Path) -> tuple[Path | None, bool]:
    """(a second name for the current `path`, a temp name so that a crash leaves it to the
    stale-temp sweep, or None where there is no file or it cannot be linked; whether
    something is there)."""
    backup = path.parent / temp_name(path.name)
    try:
        os.link(path, backup, follow_symlinks=False)
    except OSError:
        return None, os.path.lexists(path)
    return backup, True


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


# --------------------------------------------------------------------------- the output directory

class OutputLock:
    """An exclusive flock on OUT/.prep-lock, held by one batch at a time; `release` (or the
    process's end, however it ends) lets the next one in."""

    def __init__(self, path: Path, fd: int):
        self.path = path
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is None:
            return
        # Unlinked while still locked: a batch waiting on this inode then finds it gone
        # and takes the new file's lock instead (claim_output_dir checks the inode).
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> OutputLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def claim_output_dir(out_dir: Path) -> OutputLock:
    """Make `out_dir` (and its parents) if missing and lock it for this batch.

    Raises ConfigError (one line) where it names an existing file, lies under a file, is
    a dangling link, cannot be made or written, or another batch holds its lock.
    """
    import fcntl  # POSIX only; nothing else here needs it

    out_dir = Path(out_dir)
    if out_dir.is_symlink() and not out_dir.exists():
        raise ConfigError(f"output directory {out_dir} is a dangling symbolic link (to {os.readlink(out_dir)})")
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"output directory {out_dir} is an existing file, not a directory")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        reason = ("a part of the path is a file, not a directory"
                  if e.errno in (errno.ENOTDIR, errno.EEXIST) else e.strerror or str(e))
        raise ConfigError(f"cannot make output directory {out_dir}: {reason}") from None
    path = out_dir / LOCK_NAME
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        except OSError as e:
            raise ConfigError(f"cannot write into output directory {out_dir}: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = _lock_holder(fd)
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                who = f" (pid {holder})" if holder else ""
                raise ConfigError(f"output directory {out_dir} is in use by another prep batch{who}; "
                                  "wait for it to finish or choose another -o") from None
            raise ConfigError(f"cannot lock output directory {out_dir}: {e.strerror or e}") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder released and removed it while we waited: lock the new one
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return OutputLock(path, fd)


def _lock_holder(fd: int) -> int | None:
    with contextlib.suppress(OSError, ValueError):
        return int(os.pread(fd, 32, 0).split()[0])
    return None
