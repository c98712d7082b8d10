"""Convert many CAD files, each in a worker process, into GLB files and one report.

In:  CAD file paths, an output directory, a `prep.config.settings.Settings`.
Out: OUT/<name>.glb per converted file and OUT/report.json (schema in `REPORT_SCHEMA`),
     all written atomically; a failed file gets a report entry with its error and no GLB.
Units: mm in the report (deviations, lengths), seconds for times, bytes for sizes.

Each file runs in a separate process (`prep.jobs.worker`, or `prep.jobs.cluster` on Dask);
the conversion itself is `prep.pipeline.convert_file`.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import re
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from prep import __version__
from prep.atomic import write_atomically
from prep.errors import PrepError

REPORT_SCHEMA = """report.json:
{
  "prep_version": str, "settings": {...the Settings in effect...},
  "totals": {"files": int, "ok": int, "failed": int, "cached": int (unchanged since the last
             run, not converted again), "triangles": int, "xatlas_seconds": float,
             "uv_fallbacks": int, "seconds": float},
  "parts": [ one entry per input file:
    {"source": path, "output": path of the .glb (or .gltf) or null, "status": "ok" | "failed",
     "error": one-line message or null, "cached": bool (this entry is the last run's: the
         input, the settings and prep are unchanged, and so is the output),
     "triangles": int (stored, each prototype once), "triangles_drawn": int (with instances),
     "max_deviation_mm": float (measured on the written mesh: the triangles healing changed
         are measured again), "p99_deviation_mm": float (worst prototype's p99),
     "tolerance_mm": float (requested), "model_tolerance_mm": float (file's worst edge tolerance),
     "guarantee": "met" | "model_tolerance" | "budget_triangles" | "budget_time" | "rounds" | "stalled" | "off",
     "open_edges": int, "open_edge_length_mm": float (after healing),
     "open_edges_before": int, "open_edge_length_before_mm": float (the mesh before healing,
         after sewing), "crack_length_mm": float or null (open length off the B-rep's free
         boundary: cracks left), "non_manifold_edges": int,
     "tjunctions_fixed": int, "degenerate_removed": int,
     "sew_bound_hit": null or [why sewing was skipped: face count or time bound],
     "xatlas_seconds": float (all parts), "uv_fallbacks": int (parts that fell back to surface UVs),
     "unit": file's length unit, "format": "step" | "iges",
     "material": the preset that replaced the material rules (--material), or null,
     "materials": [preset names the faces got, sorted],
     "bytes": {"POSITION": int, "NORMAL": int, "TEXCOORD_0": int, "TANGENT": int, "indices": int,
               "images": int (embedded PNG textures), "json": int, "total": int (file size;
               .gltf + .bin together)},
     "seconds": float,
     "validation": null, or with validate_gltf: {errors, warnings, infos, codes} from the
         Khronos glTF-Validator, or {skipped: why} where it is not installed,
     "preview": null, or with preview_images the PNG's path (null and a preview_error if
         the renderer failed),
     "seconds_by_stage": {"read": s, "sew": s, "mesh": s, "measure": s, "weld": s, "uv": s, "lod": s,
                          "write": s},
     "meshes": [per prototype: {"name", "materials" (its faces' presets), "lods" (per level: ratio,
                triangles, hausdorff_mm to the full mesh, screen_coverage, seconds), "triangles", "instances", "max_deviation_mm",
                "mesh_max_deviation_mm", "p99_deviation_mm", "tolerance_mm", "guarantee",
                "faces", "faces_refined", "faces_over", "faces_unmeasured",
                "faces_area_mismatch" (faces whose mesh area is unlike the trimmed face's), "open_edges",
                "message", "healing": {"sewing_tolerance_mm", "sewn", "sew_seconds",
                "sew_skipped", "sew_bound_hit", "brep_free_edges_before",
                "brep_free_length_before_mm", "brep_free_edges", "brep_free_length_mm",
                "open_edges_before", "open_length_before_mm", "open_edges_after",
                "open_length_after_mm", "boundary_length_after_mm", "crack_length_after_mm",
                "non_manifold_before", "non_manifold_after", "tjunctions_fixed",
                "degenerate_removed", "holes_filled", "merged_points", "refused_merges", "crease_splits",
                "flipped_triangles", "max_moved_mm", "triangles_changed",
                "changed_max_deviation_mm", "remeasure_seconds", "weld_seconds"},
                "uv": {"material", "texcoord", "tangent_source", "mode_used", "fallback",
                "fallback_reason", "xatlas_seconds", "charts", "stretch_median", "stretch_p99",
                "mirrored_triangles", "vertices_before", "vertices_after", "frame_errors",
                "seconds"}}]}
  ]
}"""


def output_names(files: list[Path], suffix: str = ".glb") -> list[str]:
    """A unique output file name per input: the stem, disambiguated by a short hash of the
    path where two inputs share a stem, plus `suffix` (".glb" or ".gltf")."""
    stems = [f.stem for f in files]
    names = []
    for f, stem in zip(files, stems):
        if stems.count(stem) > 1:
            stem = f"{stem}-{hashlib.sha256(str(f).encode()).hexdigest()[:8]}"
        names.append(stem + suffix)
    return names

def run_batch(files: list[Path], out_dir: Path, settings, *, jobs: int = 1, progress=None,
              started=None, force: bool = False) -> dict:
    """Convert every file, `jobs` at a time; write OUT/report.json (and report.html).

    Files whose content, settings and prep version match the last run's and whose outputs
    are unchanged are not converted again (`prep.jobs.cache`; `force` rebuilds them all, and
    `settings.cache` off disables the cache). The rest run on local worker processes or,
    with `settings.executor == "dask"` or a `settings.scheduler`, on a Dask cluster; in
    both a worker that dies (a segfault inside OCCT) or runs past
    `settings.part_timeout_s` fails its file only. `progress(entry)` is called as each file
    finishes, `started(source)` as each one starts on a local worker.
    """
    from prep.jobs import cache

    out_dir.mkdir(parents=True, exist_ok=True)
    _remove_stale_temps(out_dir)
    names = output_names(files, "." + settings.gltf_format)
    results: dict[str, dict] = {}
    keys: dict[str, str | None] = {}
    contents: dict[str, str | None] = {}
    t0 = time.perf_counter()
    timeout = float(getattr(settings, "part_timeout_s", 900.0))

    def finish(entry: dict) -> None:
        entry.setdefault("cached", False)
        resolved = entry.pop("resolved_key", None)
        # A fresh conversion, or a last-run entry the worker found still right under
        # today's overrides and rules (it then carries the resolved key): record it under
        # today's key, so the next run finds it at once.
        fresh = not entry["cached"] or resolved is not None
        if fresh and entry.get("output") is not None and settings.cache:
            k = keys.get(entry["source"])
            if entry["status"] == "ok" and k is not None:
                cache.store(entry["output"], k, entry, contents.get(entry["source"]), resolved)
        results[entry["source"]] = entry
        if progress:
            progress(entry)

    todo = []
    for f, n in zip(files, names):
        src, out = str(f), str(out_dir / n)
        if settings.cache:
            t_k = time.perf_counter()
            try:
                keys[src], contents[src] = cache.keys(src, settings)
            except OSError:
                keys[src] = contents[src] = None  # unreadable: the conversion reports why
            hit, hint = (None, None) if force else cache.find(out, keys[src], contents[src])
            if hit is not None:
                finish(dict(hit, cached=True, seconds=time.perf_counter() - t_k))
                continue
            cache.forget(out)  # rebuilt now: a kill before the new record must not trust the old
            todo.append((src, out, settings, hint))
            continue
        todo.append((src, out, settings))

    if todo and (settings.executor == "dask" or settings.scheduler):
        from prep.jobs.cluster import run_dask

        run_dask(todo, settings, jobs, timeout, finish)
    elif todo:
        from prep.jobs.worker import run_local

        run_local(todo, jobs, timeout, finish, started)
    parts = [results[str(f)] for f in files]
    if getattr(settings, "preview_images", False):
        _write_previews(parts, out_dir, settings)
    if getattr(settings, "validate_gltf", False):
        _validate_outputs(parts)
    report = {
        "prep_version": __version__,
        "settings": _settings_dict(settings),
        "totals": {
            "files": len(parts),
            "ok": sum(p["status"] == "ok" for p in parts),
            "failed": sum(p["status"] != "ok" for p in parts),
            "cached": sum(bool(p.get("cached")) for p in parts),
            "triangles": int(sum(p.get("triangles") or 0 for p in parts)),
            "xatlas_seconds": float(sum(p.get("xatlas_seconds") or 0.0 for p in parts)),
            "uv_fallbacks": int(sum(p.get("uv_fallbacks") or 0 for p in parts)),
            "seconds": time.perf_counter() - t0,
        },
        "parts": parts,
    }
    write_json_atomic(out_dir / "report.json", report)
    if getattr(settings, "report_html", False):
        from prep.report.html import write_html

        write_html(report, out_dir / "report.html")
    return report


def _validate_outputs(parts: list[dict]) -> None:
    """The Khronos glTF-Validator over every output (one node process for all): each ok
    entry gets "validation": {"errors", "warnings", "infos", "codes" (of the errors and
    warnings)}, or {"skipped": why} where the validator is not installed."""
    from prep.gltf.validate import validate_gltf, validator_problem

    ok = [p for p in parts if p["status"] == "ok" and p.get("output")]
    if not ok:
        return
    problem = validator_problem()
    if problem:
        for p in ok:
            p["validation"] = {"skipped": problem}
        return
    try:
        reports = validate_gltf([p["output"] for p in ok])
    except PrepError as err:
        for p in ok:
            p["validation"] = {"skipped": str(err)}
        return
    for p in ok:
        r = reports[p["output"]]
        p["validation"] = {"errors": r["numErrors"], "warnings": r["numWarnings"], "infos": r["numInfos"],
                           "codes": sorted({m.get("code") for m in r["messages"] if m.get("severity", 3) <= 1})}


def _write_previews(parts: list[dict], out_dir: Path, settings) -> None:
    """A preview PNG per converted output (OUT/previews/<stem>.png), drawn by prep's
    renderer in a process of its own: a GL driver that crashes or hangs costs the
    pictures, not the batch. Each entry gets "preview": its path, or None with
    "preview_error" saying why."""
    from prep.report.html import preview_path

    todo = []
    for p in parts:
        if p["status"] != "ok" or not p.get("output"):
            continue
        png = preview_path(out_dir, p["output"])
        p["preview"] = str(png)
        if p.get("cached") and png.is_file() and png.stat().st_mtime >= Path(p["output"]).stat().st_mtime:
            continue  # the picture of an unchanged output is still right
        todo.append((p["output"], str(png)))
    if not todo:
        return
    (out_dir / "previews").mkdir(exist_ok=True)
    ctx = multiprocessing.get_context("spawn")
    errors = ctx.Queue()
    proc = ctx.Process(target=_render_previews, args=(todo, (settings.preview_width, settings.preview_height),
                                                      errors))
    proc.start()
    proc.join(timeout=max(60.0, 10.0 * len(todo)))  # a minute, or 10 s a picture
    if proc.is_alive():
        proc.kill()
        proc.join()
    failed = {}
    while not errors.empty():
        src, why = errors.get()
        failed[src] = why
    for p in parts:
        png = p.get("preview")
        if png is None:
            continue
        if p["output"] in failed or not Path(png).is_file():
            p["preview"] = None
            p["preview_error"] = failed.get(p["output"], "the renderer process died or timed out")


def _render_previews(todo: list[tuple[str, str]], size: tuple[int, int], errors) -> None:
    """In the preview process: render each (glTF, PNG) pair; report failures on `errors`."""
    try:
        from prep.render.api import preview_file
    except Exception as err:  # moderngl or EGL missing: say so for every picture
        for src, _ in todo:
            errors.put((src, f"no renderer ({type(err).__name__}: {err})"))
        return
    for src, png in todo:
        try:
            preview_file(src, png, size, up="y")
        except Exception as err:
            errors.put((src, f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"))

_TEMP = re.compile(r"^\..+\.(\d+)\.[0-9a-f]{8}\.tmp$")  # prep.atomic's temp names


def _remove_stale_temps(out_dir: Path) -> None:
    """Delete temp files that a killed run (kill -9, power loss) left in `out_dir` and its
    cache and preview folders; those of a process still running are left alone."""
    for folder in (out_dir, out_dir / ".prep-cache", out_dir / "previews"):
        try:
            names = os.listdir(folder)
        except OSError:
            continue
        for name in names:
            m = _TEMP.match(name)
            if not m:
                continue
            try:
                os.kill(int(m.group(1)), 0)
                continue  # its writer is alive (another run into the same folder)
            except ProcessLookupError:
                pass
            except (PermissionError, OverflowError):
                continue
            try:
                os.unlink(folder / name)
            except OSError:
                pass


def _settings_dict(settings) -> dict:
    try:
        d = asdict(settings)
    except TypeError:
        d = dict(vars(settings))
    return json.loads(json.dumps(d, default=str))


def write_json_atomic(path: Path, data) -> None:
    """Write JSON (NaN written as null) atomically: temp file beside `path`, rename."""
    text = json.dumps(_finite(data), indent=1, ensure_ascii=False, allow_nan=False, default=_json_default)
    write_atomically(Path(path), [text.encode("utf-8") + b"\n"], what="report")


def _finite(obj):
    """NaN and infinity are not JSON: write them as null."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)) and not np.isfinite(obj):
        return None
    return obj


def _json_default(obj):
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    return str(obj)
