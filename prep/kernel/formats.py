"""What kind of CAD file a path holds, and which files a set of inputs names.

In:  file paths, or directories to search recursively.
Out: "step" / "iges" / "gzip" from the content (`sniff_format`; the extension is only a
     hint), or the sorted list of CAD files (`find_cad_files`).

No OCP here: the batch's parent process finds and sniffs its inputs without loading
OpenCASCADE.
"""

from __future__ import annotations

import os
import re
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


def find_cad_files(inputs) -> list[Path]:
    """Expand files and directories (recursively, any case of .stp .step .igs .iges) into a
    sorted, de-duplicated list. A named file is taken whatever its extension."""
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            out.extend(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in CAD_SUFFIXES)
        else:
            out.append(p)
    seen, unique = set(), []
    for p in sorted(out, key=lambda q: str(q)):
        key = os.path.realpath(p)
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique
