"""Convert many CAD files, each in a worker process, into GLB files and one report.

In:  CAD file paths, an output directory, a `prep.config.Settings`.
Out: OUT/<name>.glb per converted file and OUT/report.json (schema in `REPORT_SCHEMA`),
     all written atomically; a failed file gets a report entry with its error and no GLB.
Units: mm in the report (deviations, lengths), seconds for times, bytes for sizes.

Each file runs in a separate process: OCCT can crash or hang on bad data, and a crash
must cost one file, not the batch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import os
import re
import signal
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


def convert_file(source: str, output: str, settings, hint: dict | None = None) -> dict:
    """Convert one file (runs inside a worker). Never raises for bad data: the entry
    carries status "failed" and the one-line error.

    `hint` ({"resolved": key, "entry": report entry}, from the cache) is the last run's
    result for the same input under other settings: when the settings in effect for each
    of this file's parts (`resolved_key`) are still the same, that entry is returned, marked
    cached, without meshing anything."""
    from .cad import read_cad
    from .gltf import write_scene
    from .part import Scene

    t0 = time.perf_counter()
    entry = {"source": source, "output": None, "status": "failed", "error": None,
             "material": settings.material, "validation": None, "preview": None}
    try:
        model = read_cad(source, codepage=settings.name_codepage)
        t_read = time.perf_counter() - t0
        instances = np.bincount([n.part for n in model.nodes if n.part is not None],
                                minlength=len(model.prototypes))
        # Material rules match a part by its own name and by the names it is placed under.
        names = [[proto.name] for proto in model.prototypes]
        for node in model.nodes:
            if node.part is not None and node.name and node.name not in names[node.part]:
                names[node.part].append(node.name)
        part_settings = [settings.for_part(proto.name) for proto in model.prototypes]
        resolved = resolved_key(model, names, part_settings)
        if hint is not None and hint.get("resolved") == resolved:
            return dict(hint["entry"], cached=True, resolved_key=resolved,
                        seconds=time.perf_counter() - t0)
        entry["resolved_key"] = resolved
        # Sew every prototype before meshing any: sewing's time bound forks a child, and
        # a fork is only safe before OCCT's mesher has started its thread pool.
        t_s = time.perf_counter()
        sewn = [_sew_prototype(proto, ps, model.max_edge_tolerance_mm)
                for proto, ps in zip(model.prototypes, part_settings)]
        t_sew = time.perf_counter() - t_s
        parts, meshes, materials, extras, lods = [], [], [], [], []
        t_mesh = t_measure = t_weld = t_uv = t_lod = 0.0
        for k, (sew_info, ps) in enumerate(zip(sewn, part_settings)):
            presets = _face_presets(sew_info["proto"], tuple(names[k]), ps)
            part, mesh = _mesh_prototype(sew_info, ps, presets)
            index = []
            for p in presets:
                if p not in materials:
                    materials.append(p)
                index.append(materials.index(p))
            part = dataclasses.replace(part, face_material=np.asarray(index, dtype=np.int32))
            mesh["materials"] = sorted({p.name for p in presets})
            levels = []
            if settings.lods and part.n_triangles:
                from .lod import build_lods

                t_l = time.perf_counter()
                levels = build_lods(part, settings.lods)
                t_lod += time.perf_counter() - t_l
            lods.append(tuple((level, info.screen_coverage) for level, info in levels))
            mesh["lods"] = [asdict(info) for _, info in levels]
            extras.append({"prep": {"part": k, "source": os.path.basename(source),
                                    "tolerance_mm": mesh["tolerance_mm"],
                                    "max_deviation_mm": mesh["max_deviation_mm"],
                                    "p99_deviation_mm": mesh["p99_deviation_mm"],
                                    "guarantee": mesh["guarantee"], "version": __version__}})
            t_mesh += mesh.pop("_seconds_mesh")
            t_measure += mesh.pop("_seconds_measure")
            t_weld += mesh["healing"]["weld_seconds"]
            t_uv += mesh["uv"]["seconds"]
            mesh["instances"] = int(instances[k])
            parts.append(part)
            meshes.append(mesh)
        tolerance = min((m["tolerance_mm"] for m in meshes), default=None)
        worst_max = max((m["max_deviation_mm"] for m in meshes), default=0.0)
        provenance = {
            "prep_version": __version__,
            "source": os.path.basename(source),
            "unit": model.unit,
            "tolerance_mm": tolerance,
            "angle_deg": settings.angle_deg,
            "max_deviation_mm": worst_max,
            "chord_tolerance_mm": settings.chord_tolerance_mm,
            "chord_tolerance_rel": settings.chord_tolerance_rel,
            "materials": sorted({p.name for p in materials}),
        }
        scene = Scene(source, model.nodes, model.roots, tuple(parts), model.unit, provenance,
                      materials=tuple(materials), part_extras=tuple(extras),
                      mm_per_repeat=settings.mm_per_repeat, up_axis=settings.up_axis,
                      part_lods=tuple(lods) if any(lods) else (),
                      # Open surfaces show their back; closed solids never do (culling).
                      double_sided=tuple(m["open_edges"] > 0 for m in meshes))
        t_w = time.perf_counter()
        sizes = write_scene(scene, output, fmt=settings.gltf_format)
        t_write = time.perf_counter() - t_w
        statuses = [m["guarantee"] for m in meshes]
        order = ["budget_triangles", "budget_time", "rounds", "stalled", "model_tolerance", "off", "met"]
        heal = [m["healing"] for m in meshes]

        def total(key):
            vals = [h[key] for h in heal if h[key] is not None]
            return sum(vals) if vals else None

        entry.update({
            "output": output, "status": "ok", "format": model.format, "unit": model.unit,
            "triangles": int(sum(p.n_triangles for p in parts)),
            "triangles_drawn": int(sum(p.n_triangles * int(n) for p, n in zip(parts, instances))),
            "max_deviation_mm": worst_max,
            "p99_deviation_mm": max((m["p99_deviation_mm"] for m in meshes), default=0.0),
            # Sewing widens the tolerance of the edges it joins to cover their gap: the
            # sewn model's own tolerance is then what the mesh can be held to.
            "model_tolerance_mm": max([model.max_edge_tolerance_mm]
                                      + [m["model_tolerance_mm"] for m in meshes
                                         if m["model_tolerance_mm"] > m["tolerance_mm"]]),
            "tolerance_mm": tolerance,
            "guarantee": next((s for s in order if s in statuses), "met"),
            "open_edges": int(total("open_edges_after")), "open_edge_length_mm": float(total("open_length_after_mm")),
            "open_edges_before": int(total("open_edges_before")),
            "open_edge_length_before_mm": float(total("open_length_before_mm")),
            "crack_length_mm": total("crack_length_after_mm"),
            "non_manifold_edges": int(total("non_manifold_after")),
            "tjunctions_fixed": int(total("tjunctions_fixed")),
            "degenerate_removed": int(total("degenerate_removed")),
            "sew_bound_hit": sorted({h["sew_skipped"] for h in heal if h["sew_bound_hit"]}) or None,
            "xatlas_seconds": float(sum(m["uv"]["xatlas_seconds"] for m in meshes)),
            "uv_fallbacks": int(sum(m["uv"]["fallback"] for m in meshes)),
            "materials": sorted({p.name for p in materials}),
            "bytes": sizes,
            "seconds_by_stage": {"read": t_read, "sew": t_sew, "mesh": t_mesh, "measure": t_measure,
                                 "weld": t_weld, "uv": t_uv, "lod": t_lod, "write": t_write},
            "meshes": meshes,
        })
    except PrepError as err:
        entry["error"] = str(err) if err.path else f"{source}: {err}"
    except MemoryError:
        entry["error"] = f"{source}: out of memory" + _limit_note(settings)
    except Exception as err:  # a bug or an unexpected kernel failure: report it, go on
        if "OutOfMemory" in type(err).__name__:  # OCCT's Standard_OutOfMemory
            entry["error"] = f"{source}: out of memory in OCCT" + _limit_note(settings)
            entry["seconds"] = time.perf_counter() - t0
            return entry
        last = traceback.extract_tb(err.__traceback__)[-1]
        entry["error"] = (f"{source}: internal error {type(err).__name__}: {err} "
                          f"(at {os.path.basename(last.filename)}:{last.lineno})").replace("\n", " ")
    entry["seconds"] = time.perf_counter() - t0
    return entry


def _sew_prototype(proto, part_settings, file_tolerance_mm: float) -> dict:
    """Sew one prototype's faces (when its settings ask for it). Returns {"proto": the
    prototype to mesh, "sewn": the SewResult or None, "tolerance_mm": the healing
    tolerance, "diagonal_mm": the bounding-box diagonal (`shape_diagonal`)}."""
    from .heal import default_sewing_tolerance, prototype_with_shape, sew
    from .tessellate import shape_diagonal

    diag = shape_diagonal(proto.shape)
    tol = part_settings.sewing_tolerance_mm
    if tol is None:
        tol = default_sewing_tolerance(diag, file_tolerance_mm)
    info = {"proto": proto, "sewn": None, "tolerance_mm": float(tol), "diagonal_mm": diag}
    if part_settings.sew and proto.faces:
        result = sew(proto.shape, tolerance_mm=tol, max_faces=part_settings.sew_max_faces,
                     max_seconds=part_settings.sew_max_seconds)
        info["sewn"] = result
        info["proto"] = prototype_with_shape(proto, result)
    return info


def resolved_key(model, names: list[list[str]], part_settings: list) -> str:
    """sha256 of the settings in effect for each of a file's parts: its override applied
    (`Settings.for_part`) and the presets its faces get, rather than every override and
    rule of the run; so a change to the rim's override does not rebuild a file without a
    rim. Run-wide settings are part of it through each part's settings key."""
    per_part = []
    for proto, nm, ps in zip(model.prototypes, names, part_settings):
        presets = _face_presets(proto, tuple(nm), ps)
        used = sorted({json.dumps(asdict(p), sort_keys=True, default=str) for p in presets})
        own = dataclasses.replace(ps, material_rules=(), presets=(), material=None).key()
        per_part.append([proto.name, own, used])
    return hashlib.sha256(json.dumps(per_part, sort_keys=True).encode()).hexdigest()


def _face_presets(proto, names: tuple[str, ...], part_settings) -> list:
    """The `prep.materials.Preset` of each of the (sewn) prototype's faces, by the
    material rules (or the `material` that replaces them)."""
    rgb = []
    for c in proto.face_colors:
        if not np.isfinite(c).all():
            c = proto.color
        ok = c is not None and np.isfinite(c).all()
        rgb.append(tuple(round(float(x), 6) for x in c[:3]) if ok else None)
    layers = proto.face_layers or tuple(() for _ in proto.faces)
    return part_settings.presets_of(names, rgb, list(layers))


def _mesh_prototype(sew_info: dict, part_settings, presets: list):
    """Mesh, measure and heal one (sewn) prototype; `presets` per face decide its UVs and
    tangents. Returns (Part, the report's mesh entry with "_seconds_mesh" and
    "_seconds_measure" for the caller to pop)."""
    from .heal import REASON_NO_FREE_EDGES, free_edge_points
    from .tessellate import mesh_prototype, remeasure_changed
    from .weld import edge_stats, heal_mesh

    proto, sr, tol = sew_info["proto"], sew_info["sewn"], sew_info["tolerance_mm"]
    diag = sew_info["diagonal_mm"]  # sewing moves edges by at most the tolerance
    part, rep = mesh_prototype(proto, part_settings.mesh_settings(diag), diagonal_mm=diag)
    healing = {
        "sewing_tolerance_mm": tol, "sewn": sr is not None and sr.skipped_reason is None,
        "sew_seconds": sr.seconds if sr else 0.0, "sew_skipped": sr.skipped_reason if sr else "sew off",
        "sew_bound_hit": bool(sr is not None and sr.bound_hit),
        "brep_free_edges_before": sr.free_edges_in if sr else None,
        "brep_free_length_before_mm": sr.free_boundary_length_in_mm if sr else None,
        "brep_free_edges": sr.free_edges if sr else None,
        "brep_free_length_mm": sr.free_boundary_length_mm if sr else None,
        "weld_seconds": 0.0,
    }
    healed_dev = 0.0
    if part_settings.weld:
        # The sewn B-rep's free edges are its true boundary, which healing leaves open. An
        # unsewn B-rep (sewing off, failed or over a bound) calls every patch edge free,
        # so it cannot tell cracks from boundary: then every open edge is a candidate.
        trusted = sr is not None and sr.skipped_reason in (None, REASON_NO_FREE_EDGES)
        points = free_edge_points(sr.shape, tol / 2) if trusted else None
        unhealed = part
        # Thin holes and cracks up to the chord tolerance wide are closed too: the chord
        # error already lets the mesh stand that far off the surface, and the changed
        # triangles are measured again below.
        part, w = heal_mesh(part, tolerance_mm=tol, crease_deg=part_settings.crease_deg,
                            boundary_points=points, fill_width_mm=rep.tolerance_mm)
        t_m = time.perf_counter()
        healed_dev, changed = remeasure_changed(proto.faces, unhealed, part)
        healing["remeasure_seconds"] = time.perf_counter() - t_m
        healing.update({
            "open_edges_before": w.open_edges_before, "open_length_before_mm": w.open_length_before_mm,
            "open_edges_after": w.open_edges_after, "open_length_after_mm": w.open_length_after_mm,
            "boundary_length_after_mm": w.boundary_length_after_mm,
            "crack_length_after_mm": w.crack_length_after_mm,
            "non_manifold_before": w.non_manifold_before, "non_manifold_after": w.non_manifold_after,
            "tjunctions_fixed": w.tjunctions_fixed, "degenerate_removed": w.degenerate_removed,
            "holes_filled": w.holes_filled,
            "merged_points": w.merged_points, "refused_merges": w.refused_merges,
            "crease_splits": w.crease_splits, "flipped_triangles": w.flipped_triangles,
            "max_moved_mm": w.max_moved_mm, "weld_seconds": w.seconds,
            "triangles_changed": changed, "changed_max_deviation_mm": healed_dev,
        })
    else:
        stats = edge_stats(part.positions, part.triangles, max(diag * 1e-9, 1e-9))
        healing.update({
            "open_edges_before": stats.open_edges, "open_length_before_mm": stats.open_length_mm,
            "open_edges_after": stats.open_edges, "open_length_after_mm": stats.open_length_mm,
            "boundary_length_after_mm": None, "crack_length_after_mm": None,
            "non_manifold_before": stats.non_manifold_edges, "non_manifold_after": stats.non_manifold_edges,
            "tjunctions_fixed": 0, "degenerate_removed": 0, "holes_filled": 0, "merged_points": 0,
            "refused_merges": 0,
            "crease_splits": 0, "flipped_triangles": 0, "max_moved_mm": 0.0,
            "triangles_changed": 0, "changed_max_deviation_mm": 0.0, "remeasure_seconds": 0.0,
        })
    t_uv = time.perf_counter()
    part, uv_entry = _surface_data(part, proto, part_settings, presets)
    uv_entry["seconds"] = time.perf_counter() - t_uv
    # The triangles healing changed were measured again (remeasure_changed); the others
    # keep their samples. The max over both is what the written mesh holds (the samples of
    # triangles healing replaced stay in, which can only overstate it).
    max_dev = max(rep.max_deviation_mm, healed_dev)
    mesh = {
        "name": proto.name, "triangles": part.n_triangles,
        "max_deviation_mm": max_dev, "mesh_max_deviation_mm": rep.max_deviation_mm,
        "p99_deviation_mm": rep.p99_deviation_mm,
        "tolerance_mm": rep.tolerance_mm, "model_tolerance_mm": rep.model_tolerance_mm,
        "guarantee": rep.guarantee, "faces": rep.faces, "faces_refined": rep.faces_refined,
        "faces_over": rep.faces_over, "faces_unmeasured": rep.faces_unmeasured,
        "faces_area_mismatch": rep.faces_area_mismatch,
        "estimated_triangles": rep.estimated_triangles, "rounds": rep.rounds,
        "open_edges": healing["open_edges_after"], "message": rep.message, "healing": healing,
        "uv": uv_entry,
        "_seconds_mesh": rep.seconds_mesh,
        "_seconds_measure": rep.seconds_measure + healing["remeasure_seconds"],
    }
    return part, mesh


# xatlas measured here at about 0.37 ms per triangle on a 78 k-triangle rim (28.5 s) and
# growing faster than linearly; a part predicted past its time bound goes straight to
# surface UVs instead of spending the bound first.
XATLAS_SECONDS_PER_TRIANGLE = 0.4e-3


def _surface_data(part, proto, part_settings, presets: list):
    """Texture coordinates and tangent frames, only where the part's materials sample a
    texture or need a frame (`prep.materials`). Returns (part, the report's "uv" entry).

    One part has one set of vertex data: where its faces have several presets, the one
    on the most faces among those needing most decides (a paint part with a rubber seal
    gets the paint's atlas; the seal's primitive then writes neither attribute)."""
    from .materials import needs

    counts: dict = {}
    for p in presets:
        counts[p] = counts.get(p, 0) + 1
    # Needing more (texcoord + tangent > tangent > nothing) wins, then the face count.
    top = max(counts, key=lambda p: (p.needs.texcoord + p.needs.tangent, counts[p]), default=None)
    need = needs(top, part_settings.tangent_source, part_settings.uv_mode)
    names = sorted({p.name for p in presets})
    entry = {"material": ", ".join(names) if names else None, "texcoord": need.texcoord, "tangent_source": None,
             "mode_used": None, "fallback": False, "fallback_reason": None, "xatlas_seconds": 0.0,
             "charts": None, "stretch_median": None, "stretch_p99": None, "mirrored_triangles": None,
             "vertices_before": len(part.positions), "vertices_after": len(part.positions),
             "frame_errors": None}
    if need.texcoord:
        from .uv import UVSettings, texcoords

        mode = need.uv_mode or "atlas"
        early = None
        if mode == "atlas" and part.n_triangles * XATLAS_SECONDS_PER_TRIANGLE > part_settings.uv_max_seconds:
            mode = "surface"
            early = (f"xatlas skipped: {part.n_triangles} triangles predicted over "
                     f"uv_max_seconds ({part_settings.uv_max_seconds:g} s)")
        settings = UVSettings(mode=mode, mm_per_repeat=part_settings.mm_per_repeat,
                              atlas_resolution=part_settings.atlas_resolution,
                              atlas_padding=part_settings.atlas_padding,
                              max_cost=part_settings.atlas_max_cost,
                              max_chart_area=part_settings.atlas_max_chart_area_mm2 or 0.0,
                              max_seconds=part_settings.uv_max_seconds)
        part, u = texcoords(part, proto.faces, settings)
        entry.update({"mode_used": u.mode_used, "fallback": bool(u.fallback or early),
                      "fallback_reason": early or u.fallback_reason, "xatlas_seconds": u.xatlas_seconds or 0.0,
                      "charts": u.charts, "stretch_median": u.stretch_median, "stretch_p99": u.stretch_p99,
                      "mirrored_triangles": u.mirrored_triangles, "vertices_after": len(part.positions)})
    if need.tangent:
        from .tangents import frame_errors, with_tangents

        part = with_tangents(part, need.tangent_source, proto.faces)
        entry.update({"tangent_source": need.tangent_source, "vertices_after": len(part.positions),
                      "frame_errors": frame_errors(part.normals, part.tangent)})
    return part, entry


def _worker(conn) -> None:
    """Worker process: convert the files it is sent until it gets None."""
    # Its own process group, so that killing the worker also kills the sewing child it
    # may have forked (prep.heal.sew's time bound), which would otherwise run on.
    os.setpgrp()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone (a Dask worker shut down): nothing left to do
        if task is None:
            return
        _limit_memory(getattr(task[2], "memory_limit_mb", None))
        try:
            entry = convert_file(*task)
        except MemoryError:  # raised outside convert_file's own handler (while reporting)
            entry = _failed(task[0], f"{task[0]}: out of memory", None)
        conn.send(entry)


def _limit_note(settings) -> str:
    limit = getattr(settings, "memory_limit_mb", None)
    return f" (memory_limit_mb is {limit:g})" if limit else ""


def _limit_memory(limit_mb: float | None) -> None:
    """Cap this process's data (heap and anonymous mappings) at `limit_mb`.

    RLIMIT_DATA rather than RLIMIT_AS: OCCT's and glibc's threads reserve address space
    they never touch (64 MiB malloc arenas, thread stacks), which RLIMIT_AS counts and
    RLIMIT_DATA, since Linux 4.7, does not until it is made writable. Children (the sewing
    fork, the xatlas process) inherit the cap.
    """
    if limit_mb is None:
        return
    import importlib
    import resource

    # Load the libraries first: their start-up allocations are not the file's, and
    # OpenBLAS (under scipy) retries a failed allocation at load forever (seen: a worker
    # spinning for 10 minutes under a 300 MB cap) instead of failing.
    for name in ("scipy.linalg", "scipy.spatial", "prep.cad", "prep.heal", "prep.tessellate",
                 "prep.weld", "prep.uv", "prep.tangents", "prep.gltf", "prep.lod", "pymeshlab"):
        try:
            importlib.import_module(name)
        except ImportError:
            pass

    limit = int(limit_mb * 2**20)
    _, hard = resource.getrlimit(resource.RLIMIT_DATA)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_DATA, (limit, hard))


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
            # Not a daemon: a daemonic process may not fork the sewing child. run_batch
            # stops every worker in its `finally`, so none outlives the batch.
            self.proc = self.ctx.Process(target=_worker, args=(child,), daemon=False)
            self.proc.start()
            child.close()
            self.conn = parent
        self.conn.send(task)
        self.task = task
        self.started = time.monotonic()

    def kill(self) -> None:
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)  # the worker and its children
            except (ProcessLookupError, PermissionError):
                pass  # the group is gone already (or was never made: died at start)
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


def run_batch(files: list[Path], out_dir: Path, settings, *, jobs: int = 1, progress=None,
              started=None, force: bool = False) -> dict:
    """Convert every file, `jobs` at a time; write OUT/report.json (and report.html).

    Files whose content, settings and prep version match the last run's and whose outputs
    are unchanged are not converted again (`prep.cache`; `force` rebuilds them all, and
    `settings.cache` off disables the cache). The rest run on local worker processes or,
    with `settings.executor == "dask"` or a `settings.scheduler`, on a Dask cluster; in
    both a worker that dies (a segfault inside OCCT) or runs past
    `settings.part_timeout_s` fails its file only. `progress(entry)` is called as each file
    finishes, `started(source)` as each one starts on a local worker.
    """
    from . import cache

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
        _run_dask(todo, settings, jobs, timeout, finish)
    elif todo:
        _run_local(todo, jobs, timeout, finish, started)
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
        from .report import write_html

        write_html(report, out_dir / "report.html")
    return report


def _validate_outputs(parts: list[dict]) -> None:
    """The Khronos glTF-Validator over every output (one node process for all): each ok
    entry gets "validation": {"errors", "warnings", "infos", "codes" (of the errors and
    warnings)}, or {"skipped": why} where the validator is not installed."""
    from .validate import validate_gltf, validator_problem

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
    from .report import preview_path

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
        from .render.api import preview_file
    except Exception as err:  # moderngl or EGL missing: say so for every picture
        for src, _ in todo:
            errors.put((src, f"no renderer ({type(err).__name__}: {err})"))
        return
    for src, png in todo:
        try:
            preview_file(src, png, size, up="y")
        except Exception as err:
            errors.put((src, f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"))


def _run_local(tasks: list[tuple], jobs: int, timeout: float, finish, started=None,
               slots: list | None = None) -> None:
    """Run `tasks` (source, output, settings) on `jobs` worker processes, or on the given
    `slots`, which are then kept running for the caller's next call."""
    from multiprocessing.connection import wait

    pending = list(reversed(tasks))  # pop() from the end keeps the input order
    keep = slots is not None
    if slots is None:
        # spawn: a forked child would inherit OCCT's global state and threads mid-flight.
        ctx = multiprocessing.get_context("spawn")
        slots = [_Slot(ctx) for _ in range(max(1, min(jobs, len(pending))))]
    try:
        while pending or any(s.task for s in slots):
            for slot in slots:
                if slot.task is None and pending:
                    slot.start(pending.pop())
                    if started:
                        started(slot.task[0])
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
                        limit = getattr(slot.task[2], "memory_limit_mb", None)
                        slot.kill()
                        why = (f"; memory_limit_mb is {limit:g}, so it may have run out of memory"
                               if limit else "")
                        finish(_failed(src, f"{src}: the worker process crashed (exit code {code}) "
                                            f"inside OCCT on this file{why}", None))
                        continue
                    slot.task = None
                    finish(entry)
                elif time.monotonic() - slot.started > timeout:
                    slot.kill()
                    finish(_failed(src, f"{src}: timed out after {timeout:g} s (part_timeout_s); "
                                        "the worker was killed", timeout))
    finally:
        if not keep:
            for slot in slots:
                slot.stop()


def _run_dask(tasks: list[tuple], settings, jobs: int, timeout: float, finish) -> None:
    """Run `tasks` on a Dask distributed cluster: `settings.scheduler`, or a local cluster
    of `jobs` single-threaded worker processes. Each task converts in a worker process of
    its own inside the Dask worker (`_dask_task`), so a crash or hang in OCCT costs that
    file, as locally, and not a Dask worker."""
    import dask
    from distributed import Client, LocalCluster, as_completed

    # Dask workers are daemonic by default, and a daemonic process may not start the
    # conversion process.
    with dask.config.set({"distributed.worker.daemon": False}):
        cluster = None
        try:
            if settings.scheduler:
                try:
                    client = Client(settings.scheduler, timeout=30)
                except (OSError, TimeoutError) as err:
                    raise PrepError(f"cannot reach the Dask scheduler {settings.scheduler} ({err})") from None
            else:
                cluster = LocalCluster(n_workers=max(1, min(jobs, len(tasks))), threads_per_worker=1,
                                       processes=True, dashboard_address=None)
                client = Client(cluster)
            with client:
                futures = {client.submit(_dask_task, task, timeout, pure=False,
                                         key=f"prep-{i}-{hashlib.sha256(task[0].encode()).hexdigest()[:12]}"):
                           task[0] for i, task in enumerate(tasks)}
                for fut in as_completed(futures):
                    src = futures[fut]
                    try:
                        entry = fut.result()
                    except Exception as err:  # the Dask worker itself died, or the task could not run
                        entry = _failed(src, f"{src}: the Dask task failed ({type(err).__name__}: "
                                             f"{str(err).splitlines()[0] if str(err) else ''})", None)
                    finish(entry)
                # Let each Dask worker end its conversion process now, while it can: a
                # worker shut down with one still waiting is killed after a grace period.
                try:
                    client.run(_stop_dask_slot)
                except Exception:  # a worker already gone: nothing to stop there
                    pass
        finally:
            if cluster is not None:
                cluster.close()


_DASK_SLOT = None


def _stop_dask_slot() -> None:
    """Run on each Dask worker at the end of a batch: stop its conversion process."""
    global _DASK_SLOT
    if _DASK_SLOT is not None:
        _DASK_SLOT.stop()
        _DASK_SLOT = None


def _dask_task(task: tuple, timeout: float) -> dict:
    """One conversion inside a Dask worker, in a conversion process kept per Dask worker."""
    global _DASK_SLOT
    if multiprocessing.current_process().daemon:
        # A daemonic Dask worker (an external cluster started without
        # DASK_DISTRIBUTED__WORKER__DAEMON=False) cannot start one: convert in place.
        return convert_file(*task)
    if _DASK_SLOT is None:
        import atexit

        _DASK_SLOT = _Slot(multiprocessing.get_context("spawn"))
        # Before multiprocessing's own exit handler, which would join the conversion
        # process while it still waits for work from us.
        atexit.register(_DASK_SLOT.stop)
    out: list[dict] = []
    _run_local([task], 1, timeout, out.append, slots=[_DASK_SLOT])
    return out[0]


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
