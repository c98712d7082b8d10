"""One CAD file through every stage, in this process: read, sew, mesh and measure, heal,
materials, UVs and tangents, levels of detail, glTF.

In:  a CAD file path and a `prep.config.settings.Settings`; for `convert_file` also the
     output path (and, from the cache, the last run's entry as a hint).
Out: `convert_scene`: the `prep.mesh.part.Scene` and the file's typed report
     (`prep.report.records.FileReport`, its output still None), nothing written; it raises
     `PrepError` for bad data. `convert_file`, what a batch worker runs: that written
     atomically as glTF (with report_3d, and its inspection sidecar OUT/<stem>.inspect.json,
     `prep.report.inspect`), and the file's report.json entry as a dict; it never raises for
     bad data: a failed file's entry says why.
Units: mm, seconds.

The stages are plain functions, each returning its data and its record, so that a caller
can run them one at a time (bench/tradeoff.py and bench/lod.py do):

    read = read_model(source, settings)                                  # ReadModel
    sewn = sew_prototype(proto, read.part_settings[k], read.model.max_edge_tolerance_mm)
    presets = face_presets(sewn.proto, read.names[k], ps)                # Preset per face
    part, mesh = mesh_part(sewn, ps)                                     # Part, MeshReport
    part, healing = heal_part(part, sewn, ps, mesh)                      # Part, HealingRecord
    part, uv = surface_data(part, sewn.proto, ps, presets)               # Part, UVRecord
    scene, report = assemble_scene(read, settings, [MeshedPrototype(...), ...], sew_seconds=s)
    report = write_output(scene, report, "out.glb", "glb")               # FileReport, written

`mesh_and_heal` runs the three per-prototype stages; `convert_scene` runs them all.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
import traceback
from dataclasses import asdict, dataclass

import numpy as np

from prep import __version__
from prep.errors import PrepError


@dataclass(frozen=True)
class ReadModel:
    """A CAD file read, with what each prototype's stages need from the assembly.

    Attributes:
        source: the file's path, as given.
        model: the `prep.kernel.read.CadModel` (mm).
        names: per prototype, its own name, then the instance names it is placed under
            (material rules match a part by any of them).
        part_settings: per prototype, `Settings.for_part(its name)`.
        instances: per prototype, how many nodes place it.
        seconds: reading time (with the resolving of each part's settings), s.
    """

    source: str
    model: object
    names: tuple[tuple[str, ...], ...]
    part_settings: tuple
    instances: tuple[int, ...]
    seconds: float


@dataclass(frozen=True)
class SewnPrototype:
    """One prototype after the sewing stage.

    Attributes:
        proto: the prototype to mesh: the sewn one where sewing ran.
        sewn: the sewing stage's record (`prep.kernel.sew.SewResult`), or None with sewing off.
        tolerance_mm: the sewing and healing tolerance, mm.
        diagonal_mm: the bounding-box diagonal of the unsewn shape, mm (`shape_diagonal`).
    """

    proto: object
    sewn: object | None
    tolerance_mm: float
    diagonal_mm: float


@dataclass(frozen=True)
class MeshedPrototype:
    """One prototype through meshing, healing and surface data: what `assemble_scene` takes.

    Attributes:
        name: the prototype's name.
        part: the healed `Part` with its texcoords and tangents (face materials not set yet).
        presets: the `prep.materials.presets.Preset` of each B-rep face.
        mesh: the tessellation stage's `prep.kernel.tessellate.MeshReport` (times included).
        healing: the sewing and healing record.
        uv: the texcoord and tangent record.
    """

    name: str
    part: object
    presets: tuple
    mesh: object
    healing: object
    uv: object


# The modules every conversion runs, whatever its settings: OCCT (OCP, about a second to
# load) and the mesh stack under it (scipy). Levels of detail (pymeshlab) and textures
# (PIL) load on first use: few runs ask for them.
STAGE_MODULES = ("prep.kernel.read", "prep.kernel.sew", "prep.kernel.tessellate", "prep.kernel.surface",
                 "prep.mesh.edges", "prep.mesh.heal", "prep.mesh.uv", "prep.mesh.tangents",
                 "prep.materials.presets", "prep.gltf.write", "prep.report.inspect", "prep.report.records")


def load_stages() -> None:
    """Import `STAGE_MODULES`, before any stage's clock starts: loading OCCT is no part of
    reading a file, nor loading the mesher of sewing one, so the stage times sum to the
    conversion's. Paid once per process (by a batch worker on its first file, within the
    part timeout, outside the file's time); later calls cost a lookup each."""
    import importlib

    for name in STAGE_MODULES:
        importlib.import_module(name)


def convert_file(source: str, output: str, settings, hint: dict | None = None) -> dict:
    """Convert one file and write it to `output` (runs inside a worker). Returns the
    report.json entry (`FileReport.to_dict()`) plus "resolved_key" for the batch's cache.
    Never raises for bad data: the entry (`FailedFile`) carries status "failed" and the
    one-line error.

    `hint` ({"resolved": key, "entry": report entry}, from the cache) is the last run's
    result for the same input under other settings: when the settings in effect for each
    of this file's parts (`resolved_key`) are still the same, that entry is returned, marked
    cached, without meshing anything."""
    from prep.report.records import FailedFile, PartialRecord, entry_from_dict

    t0 = time.perf_counter()
    partial = None
    try:
        load_stages()
        t0 = time.perf_counter()  # the conversion's clock: loading the stages is no part of it
        read = read_model(source, settings)
        t_r = time.perf_counter()
        resolved = resolved_key(read.model, read.names, read.part_settings)
        # Resolving the parts' settings is reading's last step, and the report's time of it.
        read = dataclasses.replace(read, seconds=read.seconds + time.perf_counter() - t_r)
        if hint is not None and hint.get("resolved") == resolved:
            # The cache hands on only entries that read back as records (cache.find).
            last = dataclasses.replace(entry_from_dict(hint["entry"]), cached=True,
                                       seconds=time.perf_counter() - t0)
            return dict(last.to_dict(), resolved_key=resolved)
        scene, report = convert_scene(source, settings, read=read)
        report = write_output(scene, report, output, settings.output.gltf_format,
                              report_3d=settings.output.report_3d)
        if settings.scene.merge:  # the batch's merged scene reads it (merge_file)
            save_scene_data(scene, output)
        report = dataclasses.replace(report, seconds=time.perf_counter() - t0)
        return dict(report.to_dict(), resolved_key=resolved)
    except PrepError as err:
        error = str(err) if err.path else f"{source}: {err}"
        partial = getattr(err, "partial", None)  # PartialFileError: what the file lost
    except MemoryError:
        error = f"{source}: out of memory" + limit_note(settings)
    except Exception as err:  # a bug or an unexpected kernel failure: report it, go on
        if "OutOfMemory" in type(err).__name__:  # OCCT's Standard_OutOfMemory
            error = f"{source}: out of memory in OCCT" + limit_note(settings)
        else:
            last_frame = traceback.extract_tb(err.__traceback__)[-1]
            error = (f"{source}: internal error {type(err).__name__}: {err} "
                     f"(at {os.path.basename(last_frame.filename)}:{last_frame.lineno})").replace("\n", " ")
    return FailedFile(source=source, error=error, material=settings.materials.material,
                      seconds=time.perf_counter() - t0, partial=PartialRecord.of(partial)).to_dict()


def run_task(source: str, output: str, settings, hint: dict | None = None, inputs=None) -> dict:
    """What a batch worker runs: `convert_file`, or, given `inputs` ((source, output) of
    each converted file), `merge_file` writing the merged scene to `output`."""
    if inputs is not None:
        return merge_file(output, settings, inputs)
    return convert_file(source, output, settings, hint)


def scene_data_path(output) -> str:
    """Where a file converted for a merged scene keeps its `Scene` (OUT/.prep-cache/
    <output name>.scene.pickle): the merge reads the parts from it, not from the glTF,
    which has lost their B-rep faces and tolerances."""
    from pathlib import Path

    out = Path(output)
    return str(out.parent / ".prep-cache" / (out.name + ".scene.pickle"))


def save_scene_data(scene, output) -> None:
    """Write `scene` for `merge_file` (atomically; a pickle: a private cache file of
    this OUT, written and read by the same prep version, never shared)."""
    import pickle
    from pathlib import Path

    from prep.atomic import write_atomically

    path = Path(scene_data_path(output))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, [pickle.dumps(scene, protocol=pickle.HIGHEST_PROTOCOL)], what="scene data")


def load_scene_data(output):
    """The `Scene` `save_scene_data` wrote for `output`; PrepError where it is missing or
    unreadable."""
    import pickle

    path = scene_data_path(output)
    try:
        with open(path, "rb") as fh:
            scene = pickle.load(fh)
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ImportError) as err:
        raise PrepError(f"the scene data of {output} cannot be read ({type(err).__name__}: {err}); "
                        "run again with --force", path=path) from None
    from prep.mesh.part import Scene

    if not isinstance(scene, Scene):
        raise PrepError(f"the scene data of {output} is not a scene; run again with --force", path=path)
    return scene


def merge_scenes(scenes: list, labels: list[str]):
    """One `Scene` of several files' scenes: a root node per file (named by `labels`)
    holding its roots at their own coordinates (the files of one product share its
    frame), the parts and materials of all (materials that are equal shared), each part's
    extras, levels and sidedness carried."""
    from prep.mesh.part import Node, Scene

    nodes, roots, parts, extras, lods, sides, materials = [], [], [], [], [], [], []
    provenance = []
    for sc, label in zip(scenes, labels):
        remap = []
        for m in sc.materials:
            if m not in materials:
                materials.append(m)
            remap.append(materials.index(m))
        remap = np.asarray(remap, dtype=np.int32)

        def own(p):
            if p.face_material is None or not len(remap):
                return p
            return dataclasses.replace(p, face_material=remap[np.asarray(p.face_material)])

        base_part = len(parts)
        parts += [own(p) for p in sc.parts]
        extras += list(sc.part_extras) or [{}] * len(sc.parts)
        lods += [tuple((own(level), cov) for level, cov in levels) for levels in sc.part_lods] \
            if sc.part_lods else [()] * len(sc.parts)
        sides += list(sc.double_sided) or [False] * len(sc.parts)
        root = len(nodes)
        base = root + 1
        nodes.append(Node(name=label, matrix=np.eye(4), children=tuple(base + r for r in sc.roots)))
        roots.append(root)
        nodes += [dataclasses.replace(nd, children=tuple(base + c for c in nd.children),
                                      part=None if nd.part is None else base_part + nd.part) for nd in sc.nodes]
        provenance.append(sc.extras)
    first = scenes[0]
    extras_doc = {"prep_version": __version__, "merged": provenance}
    return Scene("scene", tuple(nodes), tuple(roots), tuple(parts), "mm", extras_doc, materials=tuple(materials),
                 part_extras=tuple(extras), mm_per_repeat=first.mm_per_repeat, up_axis=first.up_axis,
                 part_lods=tuple(lods) if any(lods) else (), double_sided=tuple(sides),
                 deviation_attribute=first.deviation_attribute, quantize=first.quantize,
                 compress=first.compress, compress_fallback=first.compress_fallback)


def merge_file(output: str, settings, inputs) -> dict:
    """Merge the scenes of the converted files `inputs` ((source, output) pairs, whose
    scene data `convert_file` kept) into one, run the scene stage over it and write it to
    `output`; returns the report's `MergedScene` as a dict (status "failed" and the
    one-line error for bad data, never raising for it)."""
    from prep.report.records import ByteCounts, MergedScene

    t0 = time.perf_counter()
    sources = tuple(src for src, _ in inputs)
    try:
        if not inputs:
            raise PrepError("no file was converted, so there is no scene to merge")
        scenes = [load_scene_data(out) for _, out in inputs]
        from pathlib import Path

        merged = merge_scenes(scenes, [Path(src).stem for src in sources])
        record = None
        from prep.scene import stage

        if stage.active(settings.scene):
            tolerances = [float((e.get("prep") or {}).get("tolerance_mm", math.inf)) if e else math.inf
                          for e in merged.part_extras]
            merged, record = stage.run(merged, settings, tolerances, lods=settings.output.lods)
        from prep.gltf.write import write_scene

        sizes = write_scene(merged, output, fmt=settings.output.gltf_format)
        placed = [n.part for n in merged.nodes if n.part is not None]
        triangles = sum(merged.parts[k].n_triangles for k in set(placed))
        drawn = sum(merged.parts[k].n_triangles for k in placed)
        return MergedScene(output=output, sources=sources, triangles=int(triangles), triangles_drawn=int(drawn),
                           bytes=ByteCounts(**sizes), scene=record, seconds=time.perf_counter() - t0).to_dict()
    except PrepError as err:
        error = str(err) if err.path else f"{output}: {err}"
    except MemoryError:
        error = f"{output}: out of memory merging the scene" + limit_note(settings)
    except Exception as err:  # a bug: report it, keep the files' outputs and the report
        last_frame = traceback.extract_tb(err.__traceback__)[-1]
        error = (f"{output}: internal error {type(err).__name__}: {err} "
                 f"(at {os.path.basename(last_frame.filename)}:{last_frame.lineno})").replace("\n", " ")
    return MergedScene(status="failed", error=error, sources=sources, seconds=time.perf_counter() - t0).to_dict()


def convert_scene(source, settings, *, read: ReadModel | None = None):
    """Every stage but writing, in this process: (the `Scene`, its
    `prep.report.records.FileReport` with output, bytes and the write time still None).
    Raises `PrepError` for bad data. `read`: `read_model(source, settings)` when the
    caller has it already (its time still counts in the report)."""
    load_stages()
    from prep.kernel.geometry import forget_evaluators

    # A reused worker must not keep the last file's faces (and their meshes) alive.
    forget_evaluators()
    t0 = time.perf_counter()
    if read is None:
        read = read_model(source, settings)
        before = 0.0
    else:
        before = read.seconds
    # Sew every prototype before meshing any: sewing's time bound forks a child, and
    # a fork is only safe before OCCT's mesher has started its thread pool.
    t_s = time.perf_counter()
    sewn = [sew_prototype(proto, ps, read.model.max_edge_tolerance_mm)
            for proto, ps in zip(read.model.prototypes, read.part_settings)]
    t_sew = time.perf_counter() - t_s
    # Every part's triangle budget before meshing any: a file whose last part is over its
    # budget fails at once, not after the others are meshed (seen: 235 s at 1e-4 mm).
    from prep.kernel.tessellate import estimate_triangles

    t_e = time.perf_counter()
    estimates = [estimate_triangles(s.proto, ps.mesh_settings(s.diagonal_mm), s.diagonal_mm)
                 for s, ps in zip(sewn, read.part_settings)]
    t_p = time.perf_counter()
    presets = [face_presets(s.proto, read.names[k], ps) for k, (s, ps) in enumerate(zip(sewn, read.part_settings))]
    t_estimate, t_presets = t_p - t_e, time.perf_counter() - t_p
    meshed = [mesh_and_heal(s, ps, presets[k], estimates[k])
              for k, (s, ps) in enumerate(zip(sewn, read.part_settings))]
    # A part with no triangles is never a conversion (seen: a vertex at 1e30 left one so).
    empty = [m.name for m in meshed if not m.part.n_triangles]
    if empty:
        from prep.errors import TessellationError

        more = f"; {len(empty) - 1} more parts likewise" if len(empty) > 1 else ""
        raise TessellationError(f"part '{empty[0]}': meshing gave no triangles (no usable geometry){more}")
    scene, report = assemble_scene(read, settings, meshed, sew_seconds=t_sew, mesh_seconds=t_estimate,
                                   uv_seconds=t_presets)
    return scene, dataclasses.replace(report, seconds=before + time.perf_counter() - t0)


def read_model(source, settings) -> ReadModel:
    """Read the CAD file (`prep.kernel.read.read_cad`) and resolve each prototype's names,
    settings and instance count. Raises `CadReadError` for a file that is not usable CAD."""
    from prep.kernel.read import read_cad

    t0 = time.perf_counter()
    model = read_cad(source, codepage=settings.output.name_codepage, allow_partial=settings.jobs.allow_partial)
    seconds = time.perf_counter() - t0
    instances = np.bincount([n.part for n in model.nodes if n.part is not None],
                            minlength=len(model.prototypes))
    # Material rules match a part by its own name and by the names it is placed under.
    names = [[proto.name] for proto in model.prototypes]
    for node in model.nodes:
        if node.part is not None and node.name and node.name not in names[node.part]:
            names[node.part].append(node.name)
    return ReadModel(source=source, model=model, names=tuple(tuple(n) for n in names),
                     part_settings=tuple(settings.for_part(proto.name) for proto in model.prototypes),
                     instances=tuple(int(n) for n in instances), seconds=seconds)


def assemble_scene(read: ReadModel, settings, meshed: list[MeshedPrototype], *, sew_seconds: float,
                   mesh_seconds: float = 0.0, uv_seconds: float = 0.0):
    """The materials, levels of detail and provenance of every meshed prototype, put
    together: (the `Scene`, its `FileReport`, not written; its seconds the sum of the stage
    times, which `convert_scene` replaces by the wall time). `mesh_seconds` and
    `uv_seconds`: time of those stages spent outside the prototypes' records (the triangle
    budgets checked before any part is meshed; the faces' material presets), s."""
    from prep.mesh.part import Scene
    from prep.report.inspect import worst_centroid_mm
    from prep.report.records import FileReport, MeshRecord, StageSeconds

    model, source = read.model, read.source
    parts, records, extras, lods = [], [], [], []
    materials: tuple = ()
    t_mesh, t_measure, t_weld, t_uv, t_lod = mesh_seconds, 0.0, 0.0, uv_seconds, 0.0
    t_optimize = 0.0
    t_ideal = 0.0
    for m in meshed:
        index, materials = material_index(m.presets, materials)
        parts.append(dataclasses.replace(m.part, face_material=index))
    nodes, roots = model.nodes, model.roots
    scene_record, t_scene, gpu_instancing_min = None, 0.0, 0
    if run_scene_stage(settings):
        from prep.scene import stage

        t_s = time.perf_counter()
        staged, scene_record = stage.run(
            Scene(source, nodes, roots, tuple(parts), materials=materials), settings,
            [m.mesh.tolerance_mm for m in meshed])
        parts, nodes, roots = list(staged.parts), staged.nodes, staged.roots
        gpu_instancing_min = staged.gpu_instancing_min
        t_scene = time.perf_counter() - t_s
    placed = ({n.part for n in nodes if n.part is not None} if scene_record is not None
              else set(range(len(parts))))
    for k, m in enumerate(meshed):
        part = parts[k]
        t_l = time.perf_counter()
        # No levels for a part nothing places any more, nor for a tiny part already at its
        # coarsest.
        tiny = scene_record is not None and scene_record.parts[k].tiny is not None
        levels, level_records = lod_levels(part, settings.output.lods) if k in placed and not tiny else ((), ())
        t_lod += time.perf_counter() - t_l
        lods.append(tuple((level, r.screen_coverage) for level, r in zip(levels, level_records)))
        rec = MeshRecord.of(name=m.name, triangles=m.part.n_triangles, mesh=m.mesh, healing=m.healing, uv=m.uv,
                            materials=tuple(sorted({p.name for p in m.presets})), lods=level_records,
                            instances=read.instances[k], worst_deviation_at_mm=worst_centroid_mm(m.part))
        extras.append({"prep": {"part": k, "source": os.path.basename(source),
                                "tolerance_mm": rec.tolerance_mm,
                                "max_deviation_mm": rec.max_deviation_mm,
                                "p99_deviation_mm": rec.p99_deviation_mm,
                                "guarantee": rec.guarantee, "version": __version__}})
        t_mesh += m.mesh.seconds_mesh
        t_measure += m.mesh.seconds_measure + m.healing.remeasure_seconds
        t_optimize += m.mesh.seconds_optimize
        t_ideal += m.mesh.seconds_ideal
        t_weld += m.healing.weld_seconds
        t_uv += m.uv.seconds
        records.append(rec)
    tolerance = min((r.tolerance_mm for r in records), default=None)
    worst_max = max((r.max_deviation_mm for r in records), default=0.0)
    names = sorted({p.name for p in materials})
    provenance = {
        "prep_version": __version__,
        "source": os.path.basename(source),
        "unit": model.unit,
        "tolerance_mm": tolerance,
        "angle_deg": settings.tessellation.angle_deg,
        "max_deviation_mm": worst_max,
        "chord_tolerance_mm": settings.tessellation.chord_tolerance_mm,
        "chord_tolerance_rel": settings.tessellation.chord_tolerance_rel,
        "materials": names,
    }
    scene = Scene(source, nodes, roots, tuple(parts), model.unit, provenance,
                  materials=materials, part_extras=tuple(extras),
                  mm_per_repeat=settings.uv.mm_per_repeat, up_axis=settings.output.up_axis,
                  part_lods=tuple(lods) if any(lods) else (),
                  # Open surfaces show their back; closed solids never do (culling).
                  double_sided=tuple(r.open_edges > 0 for r in records),
                  deviation_attribute=settings.delivery.deviation_attribute,
                  gpu_instancing_min=gpu_instancing_min, **delivery_fields(settings))
    stages = StageSeconds(read=read.seconds, sew=sew_seconds, mesh=t_mesh, measure=t_measure, weld=t_weld,
                          uv=t_uv, lod=t_lod, scene=t_scene, optimize=t_optimize, ideal=t_ideal)
    report = FileReport.of(source=source, material=settings.materials.material, format=model.format,
                           unit=model.unit, meshes=tuple(records),
                           file_edge_tolerance_mm=model.max_edge_tolerance_mm, materials=names,
                           seconds_by_stage=stages, partial=model.partial,
                           seconds=read.seconds + sew_seconds + t_mesh + t_optimize + t_ideal + t_measure
                           + t_weld + t_uv + t_lod + t_scene)
    if scene_record is not None:
        report = dataclasses.replace(report, scene=scene_record, triangles=scene_record.triangles_after,
                                     triangles_drawn=scene_record.triangles_drawn_after)
    return scene, report


def delivery_fields(settings) -> dict:
    """The `Scene` fields the delivery settings set (quantize, compress, compress_fallback)."""
    d = settings.delivery
    return {"quantize": d.quantize, "compress": d.compress, "compress_fallback": d.compress_fallback}


def run_scene_stage(settings) -> bool:
    """Whether a file's conversion runs the scene stage: when it has work, and the batch
    does not merge the files into one scene (then `merge_scenes` runs it over all)."""
    from prep.scene.stage import active

    return active(settings.scene) and not settings.scene.merge



def write_output(scene, report, output: str, fmt: str, *, report_3d: bool = False):
    """Write `scene` to `output` atomically as "glb" or "gltf" (JSON + .bin); returns
    `report` with the output, its byte counts and the write time. With `report_3d`, the
    inspection sidecar (`prep.report.inspect`) is written after it, atomically too.

    The last run's sidecar goes first, so that whatever stops the write half-way never
    leaves a sidecar beside a glTF it does not describe."""
    from prep.gltf.write import write_scene
    from prep.report.inspect import remove_sidecar, write_sidecar

    t_w = time.perf_counter()
    remove_sidecar(output)
    layout: list = []
    sizes = write_scene(scene, output, fmt=fmt, layout=layout)
    if report_3d:  # with the deviations of the file as written (quantization included)
        write_sidecar(scene, layout, report.written(output, sizes, 0.0, layout), output)
    return report.written(output, sizes, time.perf_counter() - t_w, layout)


def material_index(presets, materials: tuple) -> tuple[np.ndarray, tuple]:
    """((n_faces,) int32: each face's index into the scene's materials, the materials with
    this part's new presets appended), materials in order of first use."""
    out = list(materials)
    index = []
    for p in presets:
        if p not in out:
            out.append(p)
        index.append(out.index(p))
    return np.asarray(index, dtype=np.int32), tuple(out)


def lod_levels(part, ratios) -> tuple[tuple, tuple]:
    """The part's coarser levels (`prep.mesh.lod.build_lods`) at the triangle fractions
    `ratios`: (level Parts over the part's own vertices, their `LodLevel` records); both
    empty without ratios or triangles."""
    from prep.report.records import LodLevel

    if not ratios or not part.n_triangles:
        return (), ()
    from prep.mesh.lod import build_lods

    levels = build_lods(part, ratios)
    return tuple(level for level, _ in levels), tuple(LodLevel.of(info) for _, info in levels)


# 1000 km: no CAD part is larger, and float64 millimetres keep 1e-7 mm resolution up to
# about this size; beyond it a coordinate is corrupt (seen: a vertex at 1e300).
MAX_PART_SIZE_MM = 1e9


def sew_prototype(proto, part_settings, file_tolerance_mm: float) -> SewnPrototype:
    """Sew one prototype's faces (when its settings ask for it); the result holds the
    prototype to mesh and the sewing stage's `SewResult`."""
    from prep.kernel.sew import default_sewing_tolerance, prototype_with_shape, sew
    from prep.kernel.tessellate import shape_diagonal

    diag = shape_diagonal(proto.shape)
    if not math.isfinite(diag) or diag > MAX_PART_SIZE_MM:
        from prep.errors import TessellationError

        raise TessellationError(f"part '{proto.name}' is {diag:.3g} mm across, over {MAX_PART_SIZE_MM:g} mm: "
                                "a coordinate is out of range (a corrupt point or a wrong unit?)")
    tol = part_settings.healing.sewing_tolerance_mm
    if tol is None:
        tol = default_sewing_tolerance(diag, file_tolerance_mm)
    if not (part_settings.healing.sew and proto.faces):
        return SewnPrototype(proto=proto, sewn=None, tolerance_mm=float(tol), diagonal_mm=diag)
    result = sew(proto.shape, tolerance_mm=tol, max_faces=part_settings.healing.sew_max_faces,
                 max_seconds=part_settings.healing.sew_max_seconds)
    return SewnPrototype(proto=prototype_with_shape(proto, result), sewn=result, tolerance_mm=float(tol),
                         diagonal_mm=diag)


def resolved_key(model, names, part_settings) -> str:
    """sha256 of the settings in effect for each of a file's parts: its override applied
    (`Settings.for_part`) and the presets its faces get, rather than every override and
    rule of the run; so a change to the rim's override does not rebuild a file without a
    rim. Run-wide settings are part of it through each part's settings key."""
    per_part = []
    for proto, nm, ps in zip(model.prototypes, names, part_settings):
        presets = face_presets(proto, tuple(nm), ps)
        used = sorted({json.dumps(asdict(p), sort_keys=True, default=str) for p in presets})
        own = ps.with_options(material_rules=(), presets=(), material=None).key()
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


def mesh_and_heal(sewn: SewnPrototype, part_settings, presets: list,
                  estimate: int | None = None) -> MeshedPrototype:
    """Mesh, measure and heal one (sewn) prototype, then make its surface data; `presets`
    per face decide its UVs and tangents (`mesh_part`, `heal_part`, `surface_data`);
    `estimate`: its triangle estimate, when the caller checked the budget already."""
    part, mesh = mesh_part(sewn, part_settings, estimate)
    part, healing = heal_part(part, sewn, part_settings, mesh)
    part, uv = surface_data(part, sewn.proto, part_settings, presets)
    return MeshedPrototype(name=sewn.proto.name, part=part, presets=tuple(presets), mesh=mesh,
                           healing=healing, uv=uv)


def mesh_part(sewn: SewnPrototype, part_settings, estimate: int | None = None):
    """Tessellate and measure one (sewn) prototype: (Part, `prep.kernel.tessellate.MeshReport`).
    The report's seconds_mesh is the stage's wall time but its measuring."""
    from prep.kernel.tessellate import mesh_prototype

    t0 = time.perf_counter()
    diag = sewn.diagonal_mm  # sewing moves edges by at most the tolerance
    part, report = mesh_prototype(sewn.proto, part_settings.mesh_settings(diag), diagonal_mm=diag, estimate=estimate)
    # mesh_prototype's own clocks hold OCCT's meshing and the measuring, not the copying of
    # the triangulations into arrays or the part's assembly (measured: 0.8 s of the rim's
    # 1.4 s at 0.5 mm).
    return part, dataclasses.replace(report, seconds_mesh=time.perf_counter() - t0 - report.seconds_measure
                                     - report.seconds_optimize - report.seconds_ideal)


def heal_part(part, sewn: SewnPrototype, part_settings, mesh):
    """Heal one prototype's mesh (`prep.mesh.heal.heal_mesh`; with weld off, only count its
    open edges) and measure again the triangles healing changed: (Part, HealingRecord).
    `mesh` is the tessellation stage's MeshReport (its chord tolerance bounds the holes
    healing may fill)."""
    from prep.kernel.sew import REASON_NO_FREE_EDGES, free_edge_points
    from prep.kernel.tessellate import remeasure_changed
    from prep.mesh.edges import edge_stats
    from prep.mesh.heal import WeldReport, heal_mesh
    from prep.report.records import HealingRecord

    t0 = time.perf_counter()
    proto, sr, tol = sewn.proto, sewn.sewn, sewn.tolerance_mm
    if not part_settings.healing.weld:
        stats = edge_stats(part.positions, part.triangles, max(sewn.diagonal_mm * 1e-9, 1e-9))
        unhealed = WeldReport(open_edges_before=stats.open_edges, open_length_before_mm=stats.open_length_mm,
                              open_edges_after=stats.open_edges, open_length_after_mm=stats.open_length_mm,
                              non_manifold_before=stats.non_manifold_edges,
                              non_manifold_after=stats.non_manifold_edges)
        return part, HealingRecord.of(sewing_tolerance_mm=tol, sew=sr, weld=unhealed, welded=False)
    # The sewn B-rep's free edges are its true boundary, which healing leaves open. An
    # unsewn B-rep (sewing off, failed or over a bound) calls every patch edge free,
    # so it cannot tell cracks from boundary: then every open edge is a candidate.
    trusted = sr is not None and sr.skipped_reason in (None, REASON_NO_FREE_EDGES)
    points = free_edge_points(sr.shape, tol / 2) if trusted else None
    unhealed = part
    # Thin holes and cracks up to the chord tolerance wide are closed too: the chord
    # error already lets the mesh stand that far off the surface, and the changed
    # triangles are measured again below.
    part, w = heal_mesh(part, tolerance_mm=tol, crease_deg=part_settings.healing.crease_deg,
                        boundary_points=points, fill_width_mm=mesh.tolerance_mm)
    t_m = time.perf_counter()
    # The weld stage from its start: sampling the B-rep's boundary for it counts too.
    w = dataclasses.replace(w, seconds=t_m - t0)
    healed_dev, changed, triangle_deviation = remeasure_changed(proto.faces, unhealed, part)
    part = dataclasses.replace(part, triangle_deviation=triangle_deviation)
    return part, HealingRecord.of(sewing_tolerance_mm=tol, sew=sr, weld=w, welded=True, triangles_changed=changed,
                                  changed_max_deviation_mm=healed_dev,
                                  remeasure_seconds=time.perf_counter() - t_m)


# xatlas measured here at about 0.37 ms per triangle on a 78 k-triangle rim (28.5 s) and
# growing faster than linearly; a part predicted past its time bound goes straight to
# surface UVs instead of spending the bound first.
XATLAS_SECONDS_PER_TRIANGLE = 0.4e-3


def surface_data(part, proto, part_settings, presets: list):
    """Texture coordinates and tangent frames, only where the part's materials sample a
    texture or need a frame (`prep.materials.presets`). Returns (part, UVRecord).

    One part has one set of vertex data: where its faces have several presets, the one
    on the most faces among those needing most decides (a paint part with a rubber seal
    gets the paint's atlas; the seal's primitive then writes neither attribute)."""
    from prep.kernel.surface import FaceSurfaces
    from prep.materials.presets import needs
    from prep.report.records import UVRecord

    t0 = time.perf_counter()
    surfaces = FaceSurfaces(proto.faces)
    counts: dict = {}
    for p in presets:
        counts[p] = counts.get(p, 0) + 1
    # Needing more (texcoord + tangent > tangent > nothing) wins, then the face count.
    top = max(counts, key=lambda p: (p.needs.texcoord + p.needs.tangent, counts[p]), default=None)
    need = needs(top, part_settings.uv.tangent_source, part_settings.uv.uv_mode)
    before = len(part.positions)
    u = early = errors = None
    if need.texcoord:
        from prep.mesh.uv import UVSettings, texcoords

        mode = need.uv_mode or "atlas"
        if mode == "atlas" and part.n_triangles * XATLAS_SECONDS_PER_TRIANGLE > part_settings.uv.uv_max_seconds:
            mode = "surface"
            early = (f"xatlas skipped: {part.n_triangles} triangles predicted over "
                     f"uv_max_seconds ({part_settings.uv.uv_max_seconds:g} s)")
        settings = UVSettings(mode=mode, mm_per_repeat=part_settings.uv.mm_per_repeat,
                              atlas_resolution=part_settings.uv.atlas_resolution,
                              atlas_padding=part_settings.uv.atlas_padding,
                              max_cost=part_settings.uv.atlas_max_cost,
                              max_chart_area=part_settings.uv.atlas_max_chart_area_mm2 or 0.0,
                              max_seconds=part_settings.uv.uv_max_seconds)
        part, u = texcoords(part, surfaces, settings)
    if need.tangent:
        from prep.mesh.tangents import frame_errors, with_tangents

        part = with_tangents(part, need.tangent_source, surfaces)
        errors = frame_errors(part.normals, part.tangent)
    return part, UVRecord.of(preset_names=sorted({p.name for p in presets}), texcoord=need.texcoord,
                             vertices_before=before, vertices_after=len(part.positions), uv=u,
                             early_fallback=early, tangent_source=need.tangent_source if need.tangent else None,
                             frame_errors=errors, seconds=time.perf_counter() - t0)



def limit_note(settings) -> str:
    limit = settings.jobs.memory_limit_mb
    return f" (memory_limit_mb is {limit:g})" if limit else ""
