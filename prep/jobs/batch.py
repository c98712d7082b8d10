"""Convert many CAD files, in worker processes, into GLB files and one report.

In:  CAD file paths, an output directory, a `prep.config.settings.Settings`.
Out: OUT/<name>.glb per converted file and OUT/report.json (`prep.report.records.Report`;
     its JSON Schema is prep/schema/report.schema.json), all written atomically; a failed
     file gets a report entry with its error and no GLB.
Units: mm in the report (deviations, lengths), seconds for times, bytes for sizes.

Files convert in worker processes, started once per batch and reused (`prep.jobs.worker`,
or `prep.jobs.cluster` on Dask); the conversion itself is `prep.pipeline.convert_file`.
This process loads neither OCCT nor the mesh stack (numpy alone).
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import re
import time
from pathlib import Path

import numpy as np

from prep import __version__
from prep.atomic import claim_output_dir, write_atomically
from prep.errors import ConfigError, PrepError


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
              started=None, force: bool = False, skipped=()) -> dict:
    """Convert every file, `jobs` at a time; write OUT/report.json (and report.html).

    Files whose content, settings and prep version match the last run's and whose outputs
    are unchanged are not converted again (`prep.jobs.cache`; `force` rebuilds them all, and
    `settings.jobs.cache` off disables the cache). The rest run on local worker processes or,
    with `settings.jobs.executor == "dask"` or a `settings.jobs.scheduler`, on a Dask cluster; in
    both a worker that dies (a segfault inside OCCT) or runs past
    `settings.jobs.part_timeout_s` fails its file only. `progress(entry)` is called as each file
    finishes, `started(source)` as each one starts on a local worker.

    One batch at a time per OUT: OUT is checked and locked first (`prep.atomic.
    claim_output_dir`; ConfigError, exit 2, for a file, a path under a file, a dangling
    link, or a lock another batch holds). `skipped` ((path, reason) pairs, from
    `find_cad_files`) get "skipped" entries. No output replaces an input. A cache record
    or report.html that cannot be written is a line in the report's "write_errors" (and a
    warning on stderr), not the end of the batch.
    """
    with claim_output_dir(out_dir):
        return _run_batch(files, Path(out_dir), settings, jobs=jobs, progress=progress, started=started,
                          force=force, skipped=skipped)


def _run_batch(files, out_dir: Path, settings, *, jobs, progress, started, force, skipped) -> dict:
    from prep.jobs import cache

    _remove_stale_temps(out_dir)
    _check_report_paths(files, out_dir)
    write_errors: list[str] = []
    inputs = {os.path.realpath(f) for f in files}
    names = output_names(files, "." + settings.output.gltf_format)
    results: dict[str, dict] = {}
    keys: dict[str, str | None] = {}
    contents: dict[str, str | None] = {}
    t0 = time.perf_counter()
    timeout = float(settings.jobs.part_timeout_s)
    run_settings, settings = settings, file_settings(settings)

    def finish(entry: dict) -> None:
        from prep.report.records import entry_from_dict

        resolved = entry.pop("resolved_key", None)
        # Through its record: a cache hit's JSON (keys sorted) reads like a fresh entry.
        entry = entry_from_dict(entry).to_dict()
        # A fresh conversion, or a last-run entry the worker found still right under
        # today's overrides and rules (it then carries the resolved key): record it under
        # today's key, so the next run finds it at once.
        fresh = not entry["cached"] or resolved is not None
        if fresh and entry.get("output") is not None and settings.jobs.cache:
            k = keys.get(entry["source"])
            if entry["status"] == "ok" and k is not None:
                try:
                    cache.store(entry["output"], k, entry, contents.get(entry["source"]), resolved)
                except (PrepError, OSError) as err:  # the output stands; the next run redoes it
                    _write_error(write_errors, f"cache record not written (converted again next run): {err}")
        results[entry["source"]] = entry
        if progress:
            progress(entry)

    dask = settings.jobs.executor == "dask" or bool(settings.jobs.scheduler)
    if dask:  # the cluster converts: a local worker started at the command's entry has nothing to do
        from prep.jobs.worker import discard_prestarted

        discard_prestarted()
    todo = []
    pool = None
    try:
        for f, n in zip(files, names):
            src, out = str(f), str(out_dir / n)
            clash = next((p for p in cache.outputs_of(out) if os.path.realpath(p) in inputs), None)
            if clash is not None:
                from prep.report.records import FailedFile

                finish(FailedFile(source=src, error=f"{src}: not converted: its output {clash} would overwrite "
                                  "an input; rename the input or choose another -o", seconds=0.0).to_dict())
                continue
            task = (src, out, settings)
            if settings.jobs.cache:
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
                task = (src, out, settings, hint)
            if dask:
                todo.append(task)
                continue
            if pool is None:
                from prep.jobs.worker import LocalPool

                pool = LocalPool(jobs, timeout, finish, started)
            # A worker starts on its first file at once, and loads OCCT while this
            # process checks the other inputs.
            pool.submit(task)
        if pool is not None:
            _load_report_modules(settings)  # meanwhile, on the other core
            pool.run()
        elif todo:
            from prep.jobs.cluster import run_dask

            run_dask(todo, settings, jobs, timeout, finish)
        merged = None
        if run_settings.scene.merge:
            entries = [results[str(f)] for f in files]
            merged = _merge(entries, names, out_dir, run_settings, pool, timeout, force, write_errors)
        if pool is not None:
            pool.release()  # the workers exit while the report is written
        return _write_report([results[str(f)] for f in files], skipped, out_dir, run_settings, write_errors, t0,
                             merged=merged)
    finally:
        if pool is not None:
            pool.close()


def file_settings(settings):
    """The settings each file converts under. With `scene.merge` the scene stage runs once
    over the merged scene, not per file: the files get the scene section's defaults (and
    merge, so that they keep their scene data), and a change to the scene settings
    rebuilds the merged scene only, not the files."""
    if not settings.scene.merge:
        return settings
    from prep.config import table

    defaults = {k: table.BY_KEY[k].default for k in table.SECTION_KEYS["scene"]}
    return settings.with_options(**dict(defaults, merge=True))


def merged_name(names: list[str], suffix: str) -> str:
    """The merged scene's file name: scene<suffix>, unless an input's output has it."""
    name = "scene" + suffix
    k = 1
    while name in names:
        name = f"scene-merged{'' if k == 1 else k}{suffix}"
        k += 1
    return name


def _merge(entries: list[dict], names: list[str], out_dir: Path, settings, pool, timeout: float, force: bool,
           write_errors: list[str]) -> dict:
    """OUT/scene.glb from the converted files' scene data, in a worker (the stage renders
    and simplifies; this process stays light), or the last run's where nothing it depends
    on changed; returns its `MergedScene` entry."""
    from prep.jobs import cache
    from prep.pipeline import scene_data_path

    suffix = "." + settings.output.gltf_format
    out = str(out_dir / merged_name(names, suffix))
    inputs = tuple((e["source"], e["output"]) for e in entries if e.get("status") == "ok" and e.get("output"))
    digests = []
    for src, o in inputs:
        try:
            digests.append([os.path.basename(o), cache.file_digest(scene_data_path(o))])
        except OSError:
            digests.append([os.path.basename(o), None])
    key = hashlib.sha256(json.dumps([__version__, settings.key(), digests]).encode()).hexdigest()
    if settings.jobs.cache and not force and all(d for _, d in digests):
        hit, _ = cache.find(out, key, None)
        if hit is not None:
            return dict(hit, cached=True)
    cache.forget(out)
    got: list[dict] = []
    task = (out, out, settings, None, inputs)
    if pool is None:
        from prep.jobs.worker import LocalPool

        pool = LocalPool(1, timeout, got.append)
        try:
            pool.submit(task)
            pool.run()
        finally:
            pool.close()
    else:
        finish, pool.finish = pool.finish, got.append
        try:
            pool.submit(task)
            pool.run()
        finally:
            pool.finish = finish
    from prep.report.records import MergedScene

    entry = got[0] if got else {}
    if "sources" not in entry:  # the worker died: its failed entry is a file's
        entry = MergedScene(status="failed", error=entry.get("error") or f"{out}: the merge gave no result",
                            sources=tuple(s for s, _ in inputs)).to_dict()
    if entry.get("status") == "ok" and settings.jobs.cache:
        try:
            cache.store(out, key, entry)
        except (PrepError, OSError) as err:
            _write_error(write_errors, f"cache record not written (merged again next run): {err}")
    return entry


def _write_report(parts: list[dict], skipped, out_dir: Path, settings, write_errors: list[str],
                  t0: float, merged: dict | None = None) -> dict:
    """The converted files' entries and the skipped paths' into OUT/report.json (and
    report.html, previews, validation as the settings ask); returns the report. `t0`:
    the batch's start (perf_counter), for its total time."""
    from prep.report.records import Report, SkippedPath, Totals, entry_from_dict

    parts = list(parts)
    for path, why in skipped:
        _log.warning("skipped: %s: %s", path, why)
        parts.append(SkippedPath(source=str(path), error=f"{path}: skipped: {why}").to_dict())
    if settings.output.preview_images:
        _write_previews(parts, out_dir, settings)
    if settings.output.validate_gltf:
        _validate_outputs(parts)
    records = tuple(entry_from_dict(p) for p in parts)
    from prep.report.records import MergedScene

    report = Report(prep_version=__version__, settings=_settings_dict(settings),
                    totals=Totals.of(records, time.perf_counter() - t0), parts=records,
                    scene=None if merged is None else MergedScene.from_dict(merged)).to_dict()
    if settings.output.report_html:
        from prep.report.html import write_html

        try:
            write_html(report, out_dir / "report.html")
        except PrepError as err:  # report.json (below) still holds everything the page shows
            _write_error(write_errors, f"report.html not written: {err}")
    if write_errors:
        report["write_errors"] = list(write_errors)
    write_json_atomic(out_dir / "report.json", report)
    return report


_log = logging.getLogger(__name__)
REPORT_FILES = ("report.json", "report.html")


def _load_report_modules(settings) -> None:
    """Import what the batch needs once its files are converted (the records, the page),
    while its workers start: then they are loaded by the time the last file is done."""
    import prep.report.records  # noqa: F401

    if settings.output.report_html:
        import prep.report.html  # noqa: F401


def _write_error(errors: list[str], message: str) -> None:
    message = " ".join(message.split())
    errors.append(message)
    _log.warning("%s", message)


def _check_report_paths(files, out_dir: Path) -> None:
    """ConfigError where an input is the run's own report.json or report.html: writing
    the report would destroy it."""
    reports = {os.path.realpath(out_dir / name) for name in REPORT_FILES}
    for f in files:
        if os.path.realpath(f) in reports:
            raise ConfigError(f"input {f} would be overwritten by the run's report; move it or choose another -o")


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
    size = (settings.output.preview_width, settings.output.preview_height)
    o = settings.output
    stereo = {"stereo": o.preview_stereo, "ipd_mm": o.stereo_ipd_mm, "convergence_mm": o.stereo_convergence_mm}
    proc = ctx.Process(target=_render_previews, args=(todo, size, errors, stereo))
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


def _render_previews(todo: list[tuple[str, str]], size: tuple[int, int], errors, stereo: dict) -> None:
    """In the preview process: render each (glTF, PNG) pair (`stereo`: preview_file's stereo
    keywords); report failures on `errors`."""
    try:
        from prep.render.api import preview_file
    except Exception as err:  # moderngl or EGL missing: say so for every picture
        for src, _ in todo:
            errors.put((src, f"no renderer ({type(err).__name__}: {err})"))
        return
    for src, png in todo:
        try:
            preview_file(src, png, size, up="y", **stereo)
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
        d = settings.as_dict()  # flat: the keys as YAML and the CLI name them
    except AttributeError:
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
