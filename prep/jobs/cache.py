"""The incremental-run cache: which outputs of the last run still hold for this one.

In:  an input CAD file, the `Settings` in effect, the output path(s) a conversion wrote.
Out: OUT/.prep-cache/<output name>.json per converted input, holding the keys it was made
     under, the report entry, and the sha256 of every output file; `find` returns the
     entry when the key matches and every output is still there, byte for byte.
Units: none.

The key is sha256 over: the input's content (not its name or mtime: a file copied or
touched is the same input), `Settings.key()` (every setting that can change an output byte;
the run-only settings such as jobs and the executor are left out) and prep's version (a new
prep may write other bytes). Where only the per-part settings changed (an override, a
material rule, a user preset), a second key without them finds the last run's record, and
the worker, once it has read the file, compares the settings in effect for each of its
parts (`prep.pipeline.resolved_key`): a new rim override does not rebuild a file without a
rim. A cache record is written only after its outputs are in place, so a run
killed between the two rebuilds that input next time rather than trusting a half-known
state.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from prep import __version__
from prep.atomic import write_atomically

CACHE_DIR = ".prep-cache"
_CHUNK = 1 << 20


def file_digest(path: str | os.PathLike) -> str:
    """sha256 hex of a file's content, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def keys(source: str | os.PathLike, settings) -> tuple[str, str]:
    """(the cache key of converting `source` under `settings` with this prep, the same
    without the per-part settings: overrides, material rules, user presets).

    Two runs that differ only in the per-part settings may still give a file the same
    settings in effect for each of its parts, which only the worker, having read the file,
    can tell (`prep.pipeline.resolved_key`); the second key finds such a last run."""
    digest = file_digest(source)
    run_wide = settings.with_options(overrides=(), material_rules=(), presets=())
    out = []
    for name, s in (("settings", settings), ("run_wide", run_wide)):
        payload = {"input": digest, name: s.key(), "prep": __version__}
        out.append(hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest())
    return out[0], out[1]


def outputs_of(output: str | os.PathLike) -> list[Path]:
    """The files a conversion to `output` may write: the .glb, or the .gltf and its .bin;
    then the two it writes only on request: the inspection sidecar
    (`prep.report.inspect.sidecar_path`, report_3d) and the scene data a merged scene reads
    (`prep.pipeline.scene_data_path`, scene.merge)."""
    from prep.report.inspect import sidecar_path

    out = Path(output)
    return (([out, out.with_suffix(".bin")] if out.suffix == ".gltf" else [out])
            + [sidecar_path(out), out.parent / CACHE_DIR / (out.name + ".scene.pickle")])


def _record_path(output: str | os.PathLike) -> Path:
    out = Path(output)
    return out.parent / CACHE_DIR / (out.name + ".json")


def _record(output) -> dict | None:
    try:
        record = json.loads(_record_path(output).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def find(output: str | os.PathLike, cache_key: str, content: str) -> tuple[dict | None, dict | None]:
    """What the last run left for `output`, with its record read and its outputs hashed
    once: (the report entry, when it was made under `cache_key`; else a hint
    {"resolved": its resolved key, "entry": its entry}, when it was made under the same
    run-wide `content` key, for the worker to decide whether the per-part settings match
    too). Both None when there is no record, it fits neither key, or an output is missing
    or changed since (then rebuild rather than report stale bytes)."""
    record = _record(output)
    if record is None or cache_key is None:
        return None, None
    exact = record.get("key") == cache_key
    near = not exact and content is not None and record.get("content_key") == content \
        and bool(record.get("resolved"))
    entry = record.get("entry")
    if not (exact or near) or not _readable(entry):
        return None, None
    files = record.get("outputs", {})
    *written, side, data = outputs_of(output)
    # A sidecar the record lacks was not written (report_3d off, itself in the key): then
    # none may have appeared since either. Scene data is private to the cache: one the
    # record lacks is left from another run's settings (merge is in the key) and ignored.
    if side.name not in files and side.exists():
        return None, None
    for path in written + [p for p in (side, data) if p.name in files]:
        want = files.get(path.name)
        if not path.is_file() or want is None or want != file_digest(path):
            return None, None
    return (entry, None) if exact else (None, {"resolved": record["resolved"], "entry": entry})


def _readable(entry) -> bool:
    """Whether a stored entry still reads as a report record (`prep.report.records`): one
    that does not is rebuilt rather than reported."""
    from prep.report.records import MergedScene, entry_from_dict

    try:
        # The merged scene's record (OUT/scene.glb) or a file's.
        (MergedScene.from_dict if isinstance(entry, dict) and "sources" in entry else entry_from_dict)(entry)
    except ValueError:
        return False
    return True


def store(output: str | os.PathLike, cache_key: str, entry: dict, content: str | None = None,
          resolved: str | None = None) -> None:
    """Record that `output` (already written) is what `cache_key` produces (and, for
    `find`'s hint, its run-wide `content` key and the per-part `resolved` key)."""
    record = {"key": cache_key, "content_key": content, "resolved": resolved, "prep": __version__,
              "outputs": {p.name: file_digest(p) for p in outputs_of(output) if p.is_file()},
              "entry": entry}
    path = _record_path(output)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(record, sort_keys=True, default=str)  # NaN stays NaN: Python reads it back
    write_atomically(path, [text.encode("utf-8")], what="cache record")


def forget(output: str | os.PathLike) -> None:
    """Drop the record for `output` (its input failed this time)."""
    try:
        _record_path(output).unlink()
    except OSError:
        pass
