"""What kind of CAD file a path holds, and which files a set of inputs names.

In:  file paths, or directories to search recursively.
Out: "step" / "iges" / "gzip" from the content (`sniff_format`; the extension is only a
     hint), the sorted list of CAD files (`find_cad_files`), with the paths the search met
     and could not take and why (`skipped`); the temp folder a gzip input is unpacked into
     (`gz_temp_dir`) and the sweep of those a killed worker left (`remove_gz_copies`).

No OCP here: the batch's parent process finds and sniffs its inputs without loading
OpenCASCADE.
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import tempfile
from pathlib import Path

from prep.errors import CadReadError

SNIFF_BYTES = 64 * 1024
CAD_SUFFIXES = (".stp", ".step", ".igs", ".iges")


def sniff_format(path: str | os.PathLike) -> str:
    """Return "step" or "iges" from the file's content, or raise CadReadError.

    Checks that the file is complete (a STEP file must end with END-ISO-10303-21;, an IGES
    file with its Terminate record), because OCCT reads a truncated file without complaint
    and silently returns part of the model.
    """
    path = str(path)
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as fh:
            head = fh.read(SNIFF_BYTES)
            fh.seek(max(0, size - 4096))
            tail = fh.read()
    except OSError as err:
        raise CadReadError(f"cannot read file ({err.strerror})", path) from err
    if size == 0 or not head.strip():
        raise CadReadError("file is empty", path)
    if head[:2] == b"\x1f\x8b":
        return "gzip"
    # Comments may precede the header (one corpus file starts with /* ... */).
    text = re.sub(rb"/\*.*?\*/", b"", head, flags=re.S).lstrip()
    if text.startswith(b"ISO-10303-21"):
        if b"END-ISO-10303-21" not in tail:
            raise CadReadError("truncated STEP file: no END-ISO-10303-21; terminator", path)
        return "step"
    lines = [ln for ln in head.splitlines() if ln.strip()]
    if lines and len(lines[0]) >= 73 and lines[0][72:73] in (b"S", b"G"):
        last = [ln for ln in tail.splitlines() if ln.strip()]
        if not last or len(last[-1]) < 73 or last[-1][72:73] != b"T":
            raise CadReadError("truncated IGES file: no Terminate (T) record at the end", path)
        return "iges"
    if b"ISO-10303-28" in head[:2000] or b"<?xml" in head[:100]:
        raise CadReadError("STEP-XML (ISO 10303-28) is not supported; export ISO 10303-21", path)
    start = head[:16].decode("latin-1")
    raise CadReadError(f"not a STEP or IGES file (starts with {start!r})", path)


def find_cad_files(inputs, skipped: list | None = None) -> list[Path]:
    """Expand files and directories (recursively, any case of .stp .step .igs .iges) into a
    sorted, de-duplicated list. A named file is taken whatever its extension.

    With a `skipped` list, every path the search met and could not take is appended to it
    as (path, reason): a folder that cannot be listed, a CAD-named symbolic link whose
    target is missing, a CAD-named entry that is not a regular file (a FIFO would block the
    reader). Files without a CAD extension are not inputs and are not listed. Symbolic
    links to folders are not followed (as before: no loops, no file found twice).
    """
    out: list[Path] = []
    missed: list[tuple[str, str]] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            _walk(p, out, missed)
        else:
            out.append(p)
    seen, unique = set(), []
    for p in sorted(out, key=lambda q: str(q)):
        key = os.path.realpath(p)
        if key not in seen:
            seen.add(key)
            unique.append(p)
    if skipped is not None:
        skipped.extend(sorted(set(missed)))
    return unique


def _walk(top: Path, out: list[Path], missed: list[tuple[str, str]]) -> None:
    def unreadable(err: OSError) -> None:
        missed.append((str(err.filename or top), f"cannot read folder ({err.strerror or err})"))

    for folder, _, names in os.walk(top, onerror=unreadable):
        for name in names:
            q = Path(folder) / name
            try:
                mode = os.stat(q).st_mode  # follows links: a link to a file is that file
            except OSError as err:
                if os.path.islink(q):
                    target = os.readlink(q)
                    if _is_cad_name(name) or _is_cad_name(target):
                        missed.append((str(q), f"dangling symbolic link (to {target})"))
                elif _is_cad_name(name):
                    missed.append((str(q), f"cannot read file ({err.strerror or err})"))
                continue
            if not _is_cad_name(name):
                continue
            if stat.S_ISREG(mode):
                out.append(q)
            else:
                missed.append((str(q), "not a regular file"))


def _is_cad_name(name: str) -> bool:
    return Path(name).suffix.lower() in CAD_SUFFIXES


# --------------------------------------------------------------------------- gzip copies

GZ_TEMP_PREFIX = "prep-gz-"
_GZ_TEMP = re.compile(rf"^{GZ_TEMP_PREFIX}(\d+)-")


def gz_temp_dir() -> str:
    """A new folder in the system temp folder for one gzip input's unpacked copy, named
    after this process so that `remove_gz_copies` can find it once the process is gone
    (a worker killed at the part timeout cannot remove its own)."""
    return tempfile.mkdtemp(prefix=f"{GZ_TEMP_PREFIX}{os.getpid()}-")


def remove_gz_copies(pid: int | None = None) -> int:
    """Remove the unpacked gzip copies that process `pid` left (a worker just killed), or,
    with None, those of every process that is no longer running. Returns how many."""
    root = tempfile.gettempdir()
    try:
        names = os.listdir(root)
    except OSError:
        return 0
    removed = 0
    for name in names:
        m = _GZ_TEMP.match(name)
        if not m:
            continue
        owner = int(m.group(1))
        if pid is not None and owner != pid:
            continue
        if pid is None and _alive(owner):
            continue
        shutil.rmtree(os.path.join(root, name), ignore_errors=True)
        removed += 1
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # another user's process, or not a pid of ours to judge
    return True
