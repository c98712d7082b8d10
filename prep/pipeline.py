"""One CAD file through every stage, in this process: read, sew, mesh and measure, heal,
materials, UVs and tangents, levels of detail, glTF.

In:  a CAD file path, the output path, a `prep.config.settings.Settings` (and, from the
     cache, the last run's entry as a hint).
Out: the file's report entry (a dict, `prep.jobs.batch.REPORT_SCHEMA`); the glTF written
     atomically. Never raises for bad data: a failed file's entry says why.
Units: mm, seconds.

The stages are plain functions (`sew_prototype`, `mesh_and_heal`, `surface_data`, ...), so
that a caller can run them one at a time; `prep.jobs.worker` runs `convert_file` in a
worker process.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import traceback
from dataclasses import asdict

import numpy as np

from prep import __version__
from prep.errors import PrepError


def convert_file(source: str, output: str, settings, hint: dict | None = None) -> dict:
    """Convert one file (runs inside a worker). Never raises for bad data: the entry
    carries status "failed" and the one-line error.

    `hint` ({"resolved": key, "entry": report entry}, from the cache) is the last run's
    result for the same input under other settings: when the settings in effect for each
    of this file's parts (`resolved_key`) are still the same, that entry is returned, marked
    cached, without meshing anything."""
    from prep.kernel.read import read_cad
    from prep.gltf.write import write_scene
    from prep.mesh.part import Scene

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
        sewn = [sew_prototype(proto, ps, model.max_edge_tolerance_mm)
                for proto, ps in zip(model.prototypes, part_settings)]
        t_sew = time.perf_counter() - t_s
        parts, meshes, materials, extras, lods = [], [], [], [], []
        t_mesh = t_measure = t_weld = t_uv = t_lod = 0.0
        for k, (sew_info, ps) in enumerate(zip(sewn, part_settings)):
            presets = face_presets(sew_info["proto"], tuple(names[k]), ps)
            part, mesh = mesh_and_heal(sew_info, ps, presets)
            index = []
            for p in presets:
                if p not in materials:
                    materials.append(p)
                index.append(materials.index(p))
            part = dataclasses.replace(part, face_material=np.asarray(index, dtype=np.int32))
            mesh["materials"] = sorted({p.name for p in presets})
            levels = []
            if settings.lods and part.n_triangles:
                from prep.mesh.lod import build_lods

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
        entry["error"] = f"{source}: out of memory" + limit_note(settings)
    except Exception as err:  # a bug or an unexpected kernel failure: report it, go on
        if "OutOfMemory" in type(err).__name__:  # OCCT's Standard_OutOfMemory
            entry["error"] = f"{source}: out of memory in OCCT" + limit_note(settings)
            entry["seconds"] = time.perf_counter() - t0
            return entry
        last = traceback.extract_tb(err.__traceback__)[-1]
        entry["error"] = (f"{source}: internal error {type(err).__name__}: {err} "
                          f"(at {os.path.basename(last.filename)}:{last.lineno})").replace("\n", " ")
    entry["seconds"] = time.perf_counter() - t0
    return entry


def sew_prototype(proto, part_settings, file_tolerance_mm: float) -> dict:
    """Sew one prototype's faces (when its settings ask for it). Returns {"proto": the
    prototype to mesh, "sewn": the SewResult or None, "tolerance_mm": the healing
    tolerance, "diagonal_mm": the bounding-box diagonal (`shape_diagonal`)}."""
    from prep.kernel.sew import default_sewing_tolerance, prototype_with_shape, sew
    from prep.kernel.tessellate import shape_diagonal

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
        presets = face_presets(proto, tuple(nm), ps)
        used = sorted({json.dumps(asdict(p), sort_keys=True, default=str) for p in presets})
        own = dataclasses.replace(ps, material_rules=(), presets=(), material=None).key()
        per_part.append([proto.name, own, used])
    return hashlib.sha256(json.dumps(per_part, sort_keys=True).encode()).hexdigest()


def face_presets(proto, names: tuple[str, ...], part_settings) -> list:
    """The `prep.materials.presets.Preset` of each of the (sewn) prototype's faces, by the
    material rules (or the `material` that replaces them)."""
    rgb = []
    for c in proto.face_colors:
        if not np.isfinite(c).all():
            c = proto.color
        ok = c is not None and np.isfinite(c).all()
        rgb.append(tuple(round(float(x), 6) for x in c[:3]) if ok else None)
    layers = proto.face_layers or tuple(() for _ in proto.faces)
    return part_settings.presets_of(names, rgb, list(layers))


def mesh_and_heal(sew_info: dict, part_settings, presets: list):
    """Mesh, measure and heal one (sewn) prototype; `presets` per face decide its UVs and
    tangents. Returns (Part, the report's mesh entry with "_seconds_mesh" and
    "_seconds_measure" for the caller to pop)."""
    from prep.kernel.sew import REASON_NO_FREE_EDGES, free_edge_points
    from prep.kernel.tessellate import mesh_prototype, remeasure_changed
    from prep.mesh.edges import edge_stats
    from prep.mesh.heal import heal_mesh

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
    part, uv_entry = surface_data(part, proto, part_settings, presets)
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


def surface_data(part, proto, part_settings, presets: list):
    """Texture coordinates and tangent frames, only where the part's materials sample a
    texture or need a frame (`prep.materials.presets`). Returns (part, the report's "uv" entry).

    One part has one set of vertex data: where its faces have several presets, the one
    on the most faces among those needing most decides (a paint part with a rubber seal
    gets the paint's atlas; the seal's primitive then writes neither attribute)."""
    from prep.kernel.surface import FaceSurfaces
    from prep.materials.presets import needs

    surfaces = FaceSurfaces(proto.faces)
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
        from prep.mesh.uv import UVSettings, texcoords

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
        part, u = texcoords(part, surfaces, settings)
        entry.update({"mode_used": u.mode_used, "fallback": bool(u.fallback or early),
                      "fallback_reason": early or u.fallback_reason, "xatlas_seconds": u.xatlas_seconds or 0.0,
                      "charts": u.charts, "stretch_median": u.stretch_median, "stretch_p99": u.stretch_p99,
                      "mirrored_triangles": u.mirrored_triangles, "vertices_after": len(part.positions)})
    if need.tangent:
        from prep.mesh.tangents import frame_errors, with_tangents

        part = with_tangents(part, need.tangent_source, surfaces)
        entry.update({"tangent_source": need.tangent_source, "vertices_after": len(part.positions),
                      "frame_errors": frame_errors(part.normals, part.tangent)})
    return part, entry



def limit_note(settings) -> str:
    limit = getattr(settings, "memory_limit_mb", None)
    return f" (memory_limit_mb is {limit:g})" if limit else ""
