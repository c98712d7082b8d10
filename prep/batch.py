"""Convert many CAD files, each in a worker process, into GLB files and one report.

In:  CAD file paths, an output directory, a `prep.config.Settings`.
Out: OUT/<name>.glb per converted file and OUT/report.json (schema in `REPORT_SCHEMA`),
     all written atomically; a failed file gets a report entry with its error and no GLB.
Units: mm in the report (deviations, lengths), seconds for times, bytes for sizes.

Each file runs in a separate process: OCCT can crash or hang on bad data, and a crash
must cost one file, not the batch.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import time
import traceback
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import __version__
from .atomic import write_atomically
from .errors import PrepError

REPORT_SCHEMA = """report.json:
{
  "prep_version": str, "settings": {...the Settings in effect...},
  "totals": {"files": int, "ok": int, "failed": int, "triangles": int, "seconds": float},
  "parts": [ one entry per input file:
    {"source": path, "output": path of the GLB or null, "status": "ok" | "failed",
     "error": one-line message or null,
     "triangles": int (stored, each prototype once), "triangles_drawn": int (with instances),
     "max_deviation_mm": float, "p99_deviation_mm": float (worst prototype's p99),
     "tolerance_mm": float (requested), "model_tolerance_mm": float (file's worst edge tolerance),
     "guarantee": "met" | "model_tolerance" | "budget_triangles" | "budget_time" | "rounds" | "stalled" | "off",
     "open_edges": int, "open_edge_length_mm": float, "non_manifold_edges": int,
     "unit": file's length unit, "format": "step" | "iges", "material": preset or null,
     "bytes": {"POSITION": int, "NORMAL": int, "indices": int, "json": int, "total": int},
     "seconds": float, "seconds_by_stage": {"read": s, "mesh": s, "measure": s, "write": s},
     "meshes": [per prototype: {"name", "triangles", "instances", "max_deviation_mm",
                "p99_deviation_mm", "tolerance_mm", "guarantee", "faces", "faces_refined",
                "faces_over", "faces_unmeasured", "open_edges", "message"}]}
  ]
}"""


def output_names(files: list[Path]) -> list[str]:
    """A unique GLB file name per input: the stem, disambiguated by a short hash of the
    path where two inputs share a stem."""
    stems = [f.stem for f in files]
    names = []
    for f, stem in zip(files, stems):
        if stems.count(stem) > 1:
            stem = f"{stem}-{hashlib.sha256(str(f).encode()).hexdigest()[:8]}"
        names.append(stem + ".glb")
    return names


def convert_file(source: str, output: str, settings) -> dict:
    """Convert one file (runs inside a worker). Never raises for bad data: the entry
    carries status "failed" and the one-line error."""
    from .cad import read_cad
    from .gltf import write_glb
    from .part import Scene
    from .tessellate import mesh_prototype, shape_diagonal
    from .weld import edge_stats

    t0 = time.perf_counter()
    entry = {"source": source, "output": None, "status": "failed", "error": None,
             "material": settings.material}
    try:
        model = read_cad(source, codepage=settings.name_codepage)
        t_read = time.perf_counter() - t0
        instances = np.bincount([n.part for n in model.nodes if n.part is not None],
                                minlength=len(model.prototypes))
        parts, meshes = [], []
        t_mesh = t_measure = 0.0
        worst = {"max": 0.0, "p99": 0.0}
        open_total = nm_total = 0
        open_len = 0.0
        tolerance = None
        for k, proto in enumerate(model.prototypes):
            part_settings = settings.for_part(proto.name)
            diag = shape_diagonal(proto.shape)
            mesh_settings = part_settings.mesh_settings(diag)
            part, rep = mesh_prototype(proto, mesh_settings, diagonal_mm=diag)
            tolerance = rep.tolerance_mm if tolerance is None else min(tolerance, rep.tolerance_mm)
            t_mesh += rep.seconds_mesh
            t_measure += rep.seconds_measure
            stats = edge_stats(part.positions, part.triangles, max(diag * 1e-9, 1e-9))
            open_total += stats.open_edges
            open_len += stats.open_length_mm
            nm_total += stats.non_manifold_edges
            worst["max"] = max(worst["max"], rep.max_deviation_mm)
            worst["p99"] = max(worst["p99"], rep.p99_deviation_mm)
            parts.append(part)
            meshes.append({
                "name": proto.name, "triangles": rep.triangles, "instances": int(instances[k]),
                "max_deviation_mm": rep.max_deviation_mm, "p99_deviation_mm": rep.p99_deviation_mm,
                "tolerance_mm": rep.tolerance_mm, "model_tolerance_mm": rep.model_tolerance_mm,
                "guarantee": rep.guarantee, "faces": rep.faces, "faces_refined": rep.faces_refined,
                "faces_over": rep.faces_over, "faces_unmeasured": rep.faces_unmeasured,
                "estimated_triangles": rep.estimated_triangles, "rounds": rep.rounds,
                "open_edges": stats.open_edges, "message": rep.message,
            })
        provenance = {
            "prep_version": __version__,
            "source": os.path.basename(source),
            "unit": model.unit,
            "tolerance_mm": tolerance,
            "angle_deg": settings.angle_deg,
            "max_deviation_mm": worst["max"],
            "material": settings.material,
        }
        scene = Scene(source, model.nodes, model.roots, tuple(parts), model.unit, provenance)
        t_w = time.perf_counter()
        sizes = write_glb(scene, output)
        t_write = time.perf_counter() - t_w
        statuses = [m["guarantee"] for m in meshes]
        order = ["budget_triangles", "budget_time", "rounds", "stalled", "model_tolerance", "off", "met"]
        entry.update({
            "output": output, "status": "ok", "format": model.format, "unit": model.unit,
            "triangles": int(sum(p.n_triangles for p in parts)),
            "triangles_drawn": int(sum(p.n_triangles * int(n) for p, n in zip(parts, instances))),
            "max_deviation_mm": worst["max"], "p99_deviation_mm": worst["p99"],
            "tolerance_mm": tolerance, "model_tolerance_mm": model.max_edge_tolerance_mm,
            "guarantee": next((s for s in order if s in statuses), "met"),
            "open_edges": open_total, "open_edge_length_mm": open_len,
            "non_manifold_edges": nm_total, "bytes": sizes,
            "seconds_by_stage": {"read": t_read, "mesh": t_mesh, "measure": t_measure, "write": t_write},
            "meshes": meshes,
        })
    except PrepError as err:
        entry["error"] = str(err) if err.path else f"{source}: {err}"
    except MemoryError:
        entry["error"] = f"{source}: out of memory"
    except Exception as err:  # a bug or an unexpected kernel failure: report it, go on
        last = traceback.extract_tb(err.__traceback__)[-1]
        entry["error"] = (f"{source}: internal error {type(err).__name__}: {err} "
                          f"(at {os.path.basename(last.filename)}:{last.lineno})").replace("\n", " ")
    entry["seconds"] = time.perf_counter() - t0
    return entry


def _worker(conn) -> None:
    """Worker process: convert the files it is sent until it gets None."""
    while True:
        task = conn.recv()
        if task is None:
            return
        conn.send(convert_file(*task))


class _Slot:
    """One worker process and the file it is converting."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.proc = None
        self.conn = None
        self.task = None
        self.started = 0.0

    def start(self, task) -> None:
        if self.proc is None or not self.proc.is_alive():
            parent, child = self.ctx.Pipe()
            self.proc = self.ctx.Process(target=_worker, args=(child,), daemon=True)
            self.proc.start()
            child.close()
            self.conn = parent
        self.conn.send(task)
        self.task = task
        self.started = time.monotonic()

    def kill(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.join()
        self.proc = self.conn = self.task = None

    def stop(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.conn.send(None)
            self.proc.join(timeout=10)
        self.kill()


def _failed(src: str, error: str, seconds: float | None) -> dict:
    return {"source": src, "output": None, "status": "failed", "error": error, "seconds": seconds}


def run_batch(files: list[Path], out_dir: Path, settings, *, jobs: int = 1, progress=None) -> dict:
    """Convert every file, `jobs` worker processes at a time; write OUT/report.json.

    A worker that dies (a segfault inside OCCT) or runs past `settings.part_timeout_s`
    fails its file only: it is killed, replaced, and the other files go on.
    `progress(entry)` is called as each file finishes.
    """
    from multiprocessing.connection import wait

    out_dir.mkdir(parents=True, exist_ok=True)
    names = output_names(files)
    pending = [(str(f), str(out_dir / n), settings) for f, n in zip(files, names)]
    pending.reverse()  # pop() from the end keeps the input order
    results: dict[str, dict] = {}
    t0 = time.perf_counter()
    timeout = float(getattr(settings, "part_timeout_s", 900.0))
    # spawn: a forked child would inherit OCCT's global state and any threads mid-flight.
    ctx = multiprocessing.get_context("spawn")
    slots = [_Slot(ctx) for _ in range(max(1, min(jobs, len(pending))))]

    def finish(entry: dict) -> None:
        results[entry["source"]] = entry
        if progress:
            progress(entry)

    try:
        while pending or any(s.task for s in slots):
            for slot in slots:
                if slot.task is None and pending:
                    slot.start(pending.pop())
            busy = [s for s in slots if s.task]
            now = time.monotonic()
            next_deadline = min(s.started + timeout for s in busy)
            ready = wait([s.conn for s in busy], timeout=max(0.0, min(next_deadline - now, 5.0)))
            for slot in busy:
                src = slot.task[0]
                if slot.conn in ready:
                    try:
                        entry = slot.conn.recv()
                    except (EOFError, OSError):
                        code = slot.proc.exitcode if slot.proc else None
                        slot.kill()
                        finish(_failed(src, f"{src}: the worker process crashed (exit code {code}) "
                                            "inside OCCT on this file", None))
                        continue
                    slot.task = None
                    finish(entry)
                elif time.monotonic() - slot.started > timeout:
                    slot.kill()
                    finish(_failed(src, f"{src}: timed out after {timeout:g} s (part_timeout_s); "
                                        "the worker was killed", timeout))
    finally:
        for slot in slots:
            slot.stop()
    parts = [results[str(f)] for f in files]
    report = {
        "prep_version": __version__,
        "settings": _settings_dict(settings),
        "totals": {
            "files": len(parts),
            "ok": sum(p["status"] == "ok" for p in parts),
            "failed": sum(p["status"] != "ok" for p in parts),
            "triangles": int(sum(p.get("triangles") or 0 for p in parts)),
            "seconds": time.perf_counter() - t0,
        },
        "parts": parts,
    }
    write_json_atomic(out_dir / "report.json", report)
    return report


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
