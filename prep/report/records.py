"""The typed records of a run's report: one frozen dataclass per object in report.json.

In:  the stage reports (`prep.kernel.tessellate.MeshReport`, `prep.kernel.sew.SewResult`,
     `prep.mesh.heal.WeldReport`, `prep.mesh.uv.UVReport`, `prep.mesh.lod.LodInfo`), each
     turned into its record in one builder here, and the figures the pipeline and the batch
     add (byte counts, stage times, validation, previews).
Out: records whose `to_dict()` is exactly what report.json holds (same keys, values, key
     order and nulls) and whose `from_dict()` reads such a dict back (the cache stores
     entries as JSON); `report_schema()`, the JSON Schema of report.json generated from the
     records' fields and type hints, shipped as prep/schema/report.schema.json.
Units: mm for lengths and deviations, seconds for times, bytes for sizes; every field's
     docstring line gives its own.

After changing a record, regenerate the shipped schema (a test compares the two):

    .venv/bin/python -m prep.report.records --write
"""

from __future__ import annotations

import dataclasses
import json
import numbers
import re
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union

SCHEMA_PATH = Path(__file__).resolve().parent.parent / "schema" / "report.schema.json"
REGENERATE = ".venv/bin/python -m prep.report.records --write"

Guarantee = Literal["met", "model_tolerance", "budget_triangles", "budget_time", "rounds", "stalled", "off"]
# Which guarantee a file reports when its prototypes differ: the first of these any has.
GUARANTEE_ORDER = ("budget_triangles", "budget_time", "rounds", "stalled", "model_tolerance", "off", "met")

# Field metadata: WRITTEN False keeps a field out of the dict and the schema; OMIT_NONE
# leaves the key out while the value is None (a key only some entries have).
WRITTEN, OMIT_NONE = "written", "omit_none"


class Record:
    """Dict conversion for the frozen dataclasses below, driven by their fields."""

    __slots__ = ()

    def to_dict(self) -> dict:
        """report.json's object for this record; nested records become dicts, tuples lists."""
        out = {}
        for f in _written(type(self)):
            value = getattr(self, f.name)
            if value is None and f.metadata.get(OMIT_NONE):
                continue
            out[f.name] = _plain(value)
        return out

    @classmethod
    def from_dict(cls, data: dict):
        """The record a `to_dict()` dict (or report.json's object) holds. Raises ValueError
        for a key the record does not have or a required key missing."""
        if not isinstance(data, dict):
            raise ValueError(f"{cls.__name__}: expected an object, got {type(data).__name__}")
        hints = _hints(cls)
        fields = _written(cls)
        unknown = sorted(set(data) - {f.name for f in fields})
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown keys {unknown}")
        values = {}
        for f in fields:
            if f.name in data:
                values[f.name] = _read(hints[f.name], data[f.name], f"{cls.__name__}.{f.name}")
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ValueError(f"{cls.__name__}: missing key {f.name!r}")
        return cls(**values, **cls._unwritten(data))

    @classmethod
    def _unwritten(cls, data: dict) -> dict:
        """Values of the fields not written to the dict, as far as `data` tells them."""
        return {}


# --------------------------------------------------------------------------- mesh records

@dataclass(frozen=True, kw_only=True)
class FrameErrors(Record):
    """How far the written tangent frames are from glTF's definition
    (`prep.mesh.tangents.frame_errors`); a maximum is null where some value is not finite.

    Attributes:
        count: vertices with a tangent.
        finite: every tangent value is finite.
        max_length_error: max | |T| - 1 | over the tangents (unitless), or null.
        max_normal_dot: max |T . N|, N normalised (unitless; 0 for orthogonal frames), or null.
        max_w_error: max | |w| - 1 | of the bitangent signs (unitless), or null.
    """

    count: int
    finite: bool
    max_length_error: float | None
    max_normal_dot: float | None
    max_w_error: float | None


@dataclass(frozen=True, kw_only=True)
class UVRecord(Record):
    """Texture coordinates and tangents of one prototype (the mesh entry's "uv").

    Attributes:
        material: the presets of its faces, comma-separated, or null for none.
        texcoord: whether TEXCOORD_0 was written (its materials sample a texture).
        tangent_source: where TANGENT came from ("atlas", "surface_u", "surface_v",
            "axis"), or null when none was written.
        mode_used: how the texcoords were made, "atlas" (xatlas) or "surface" (the faces'
            own (u, v)); null without texcoords.
        fallback: an atlas was asked for and surface texcoords were made instead.
        fallback_reason: why it fell back, or null.
        xatlas_seconds: time xatlas took, s (0 when it did not run or finish).
        charts: atlas charts, or in the surface mode faces mapped; null without texcoords.
        stretch_median: median edge stretch, (3D length) / (texcoord length x mm per
            repeat): 1 at the intended texel density; null without texcoords.
        stretch_p99: p99 over edges of max(stretch, 1 / stretch): 1 without distortion;
            null without texcoords.
        mirrored_triangles: triangles whose texcoords are mirrored; null without texcoords.
        vertices_before: vertices before this stage.
        vertices_after: vertices written (chart boundaries, seams and mirrored tangent
            frames split vertices).
        frame_errors: the tangent frames' errors, or null without tangents.
        seconds: wall time of the stage, s.
    """

    material: str | None
    texcoord: bool
    tangent_source: str | None = None
    mode_used: str | None = None
    fallback: bool = False
    fallback_reason: str | None = None
    xatlas_seconds: float = 0.0
    charts: int | None = None
    stretch_median: float | None = None
    stretch_p99: float | None = None
    mirrored_triangles: int | None = None
    vertices_before: int
    vertices_after: int
    frame_errors: FrameErrors | None = None
    seconds: float = 0.0

    @classmethod
    def of(cls, *, preset_names: list[str], texcoord: bool, vertices_before: int, vertices_after: int,
           uv=None, early_fallback: str | None = None, tangent_source: str | None = None,
           frame_errors: dict | None = None, seconds: float = 0.0) -> UVRecord:
        """The record from the uv stage's `prep.mesh.uv.UVReport` (`uv`, None where no
        texcoords were made), the reason the atlas was skipped before it ran
        (`early_fallback`), and the tangent stage's source and `frame_errors` dict."""
        made = {}
        if uv is not None:
            made = {"mode_used": uv.mode_used, "fallback": bool(uv.fallback or early_fallback),
                    "fallback_reason": early_fallback or uv.fallback_reason,
                    "xatlas_seconds": uv.xatlas_seconds or 0.0, "charts": uv.charts,
                    "stretch_median": uv.stretch_median, "stretch_p99": uv.stretch_p99,
                    "mirrored_triangles": uv.mirrored_triangles}
        return cls(material=", ".join(preset_names) if preset_names else None, texcoord=texcoord,
                   tangent_source=tangent_source, vertices_before=vertices_before,
                   vertices_after=vertices_after,
                   frame_errors=None if frame_errors is None else FrameErrors(**frame_errors),
                   seconds=seconds, **made)


@dataclass(frozen=True, kw_only=True)
class HealingRecord(Record):
    """Sewing and mesh healing of one prototype (the mesh entry's "healing"). Open and
    non-manifold edges are counted by position, at the part's coincidence distance.

    Attributes:
        sewing_tolerance_mm: the sewing and crack-closing tolerance, mm.
        sewn: OCCT sewed the B-rep (not off, skipped or failed).
        sew_seconds: sewing time, s (0 when off).
        sew_skipped: why sewing was skipped ("sew off", a bound, a failure), or null.
        sew_bound_hit: sewing was skipped for its face-count or time bound.
        brep_free_edges_before: free B-rep edges before sewing, or null unsewn.
        brep_free_length_before_mm: their length, mm, or null unsewn.
        brep_free_edges: free B-rep edges after sewing (the true boundary plus gaps wider
            than the tolerance), or null unsewn.
        brep_free_length_mm: their length, mm, or null unsewn.
        weld_seconds: mesh healing time, s (0 with weld off).
        remeasure_seconds: time measuring the triangles healing changed, s.
        open_edges_before: open mesh edges before healing.
        open_length_before_mm: their length, mm.
        open_edges_after: open mesh edges written.
        open_length_after_mm: their length, mm.
        boundary_length_after_mm: of that length, the part along the B-rep's free edges
            (its true boundary), mm; null where the B-rep could not tell.
        crack_length_after_mm: open length off the B-rep's free edges (cracks left), mm,
            or null where the B-rep could not tell.
        non_manifold_before: edges used by three or more triangles, before healing.
        non_manifold_after: the same, written.
        tjunctions_fixed: vertices inserted into another face's open edge.
        degenerate_removed: triangles removed because two corners coincide.
        holes_filled: triangles added to close small holes.
        merged_points: crack merges: points farther apart than the coincidence distance
            that became one.
        refused_merges: candidate merges refused (two vertices of one face, or a flip).
        crease_splits: welded points keeping more than one normal (hard edges).
        flipped_triangles: triangles whose normal turned over (0: such merges are refused).
        max_moved_mm: the farthest healing moved the surface, mm.
        triangles_changed: triangles healing changed, measured again.
        changed_max_deviation_mm: their largest deviation from the exact surface, mm.
    """

    sewing_tolerance_mm: float
    sewn: bool
    sew_seconds: float
    sew_skipped: str | None
    sew_bound_hit: bool
    brep_free_edges_before: int | None
    brep_free_length_before_mm: float | None
    brep_free_edges: int | None
    brep_free_length_mm: float | None
    weld_seconds: float
    remeasure_seconds: float
    open_edges_before: int
    open_length_before_mm: float
    open_edges_after: int
    open_length_after_mm: float
    boundary_length_after_mm: float | None
    crack_length_after_mm: float | None
    non_manifold_before: int
    non_manifold_after: int
    tjunctions_fixed: int
    degenerate_removed: int
    holes_filled: int
    merged_points: int
    refused_merges: int
    crease_splits: int
    flipped_triangles: int
    max_moved_mm: float
    triangles_changed: int
    changed_max_deviation_mm: float
    # Whether mesh healing ran (weld on). Not written: report.json has always listed an
    # unwelded part's remeasure_seconds last, and to_dict keeps that order.
    welded: bool = field(default=True, metadata={WRITTEN: False})

    @classmethod
    def of(cls, *, sewing_tolerance_mm: float, sew, weld, welded: bool, triangles_changed: int = 0,
           changed_max_deviation_mm: float = 0.0, remeasure_seconds: float = 0.0) -> HealingRecord:
        """The record from the sewing stage's `prep.kernel.sew.SewResult` (`sew`, None
        with sewing off) and the healing stage's `prep.mesh.heal.WeldReport` (`weld`; with
        weld off, one holding the unhealed mesh's edge counts as both before and after)."""
        sr = sew
        return cls(
            sewing_tolerance_mm=sewing_tolerance_mm, sewn=sr is not None and sr.skipped_reason is None,
            sew_seconds=sr.seconds if sr else 0.0, sew_skipped=sr.skipped_reason if sr else "sew off",
            sew_bound_hit=bool(sr is not None and sr.bound_hit),
            brep_free_edges_before=sr.free_edges_in if sr else None,
            brep_free_length_before_mm=sr.free_boundary_length_in_mm if sr else None,
            brep_free_edges=sr.free_edges if sr else None,
            brep_free_length_mm=sr.free_boundary_length_mm if sr else None,
            weld_seconds=weld.seconds, remeasure_seconds=remeasure_seconds,
            open_edges_before=weld.open_edges_before, open_length_before_mm=weld.open_length_before_mm,
            open_edges_after=weld.open_edges_after, open_length_after_mm=weld.open_length_after_mm,
            boundary_length_after_mm=weld.boundary_length_after_mm,
            crack_length_after_mm=weld.crack_length_after_mm,
            non_manifold_before=weld.non_manifold_before, non_manifold_after=weld.non_manifold_after,
            tjunctions_fixed=weld.tjunctions_fixed, degenerate_removed=weld.degenerate_removed,
            holes_filled=weld.holes_filled, merged_points=weld.merged_points,
            refused_merges=weld.refused_merges, crease_splits=weld.crease_splits,
            flipped_triangles=weld.flipped_triangles, max_moved_mm=weld.max_moved_mm,
            triangles_changed=triangles_changed, changed_max_deviation_mm=changed_max_deviation_mm,
            welded=welded)

    def to_dict(self) -> dict:
        out = super().to_dict()
        if not self.welded:
            out["remeasure_seconds"] = out.pop("remeasure_seconds")
        return out

    @classmethod
    def _unwritten(cls, data: dict) -> dict:
        # Healing always takes some time; with weld off its time is written as 0.0.
        return {"welded": data.get("weld_seconds", 0.0) > 0.0}


@dataclass(frozen=True, kw_only=True)
class LodLevel(Record):
    """One coarser level of detail of a prototype (`prep.mesh.lod`).

    Attributes:
        ratio: the requested fraction of the full triangle count.
        triangles: triangles the level has (the border lock can keep more than asked).
        hausdorff_mm: symmetric Hausdorff distance to the full mesh, mm.
        screen_coverage: the largest fraction of the window height at which the level's
            error stays under one pixel of a 1080-line view (MSFT_screencoverage).
        seconds: simplification and measurement time, s.
    """

    ratio: float
    triangles: int
    hausdorff_mm: float
    screen_coverage: float
    seconds: float

    @classmethod
    def of(cls, info) -> LodLevel:
        """The record of a `prep.mesh.lod.LodInfo`."""
        return cls(**dataclasses.asdict(info))


@dataclass(frozen=True, kw_only=True)
class MeshRecord(Record):
    """One prototype's mesh (an entry of "meshes"): meshed once, drawn `instances` times.

    Attributes:
        name: the prototype's name.
        triangles: triangles written for it (once, however often it is placed), before the
            scene stage (the file's `scene` entry says what that stage kept).
        max_deviation_mm: largest measured distance of the written mesh from the exact
            B-rep surfaces, mm (the triangles healing changed measured again).
        mesh_max_deviation_mm: the same for the mesh before healing, mm.
        p99_deviation_mm: 99th percentile of the measured distances, mm.
        tolerance_mm: the chord tolerance asked for it, mm.
        model_tolerance_mm: the tolerance its B-rep's own edges allow, mm.
        guarantee: "met", "model_tolerance" (met to the B-rep's own looser tolerance),
            "budget_triangles", "budget_time", "rounds", "stalled" (refinement stopped
            with faces over) or "off" (measured only).
        faces: B-rep faces.
        faces_refined: faces meshed again tighter.
        faces_over: faces still over their tolerance.
        faces_unmeasured: faces with no sample measured.
        faces_occt_geometry: faces measured through OCCT point by point, their surface
            being of a kind the bulk geometry (prep.kernel.geometry) does not cover.
        faces_area_mismatch: faces whose mesh area is unlike the trimmed face's.
        estimated_triangles: the triangle count predicted before meshing.
        rounds: refinement rounds.
        open_edges: open mesh edges written.
        message: what the mesher has to say (refinement stopped, faces unmeshed), or "".
        healing: its sewing and healing.
        uv: its texture coordinates and tangents.
        materials: the presets its faces got, sorted.
        lods: its coarser levels, finest first.
        instances: how many times the assembly places it.
        worst_deviation_at_mm: [x, y, z], the centroid of its worst measured triangle, mm,
            in the part's frame (before the glTF's Y-up turn and metres); null where no
            triangle was measured.
        position_step_mm: the grid step of its quantized positions in the file, mm; null
            where they are float32 (no quantization, or no deviation budget left).
        position_error_mm: the largest distance writing moved a vertex, mm: the grid's
            rounding where quantized (then included in max_deviation_mm, which bounds the
            deviation of the file as written), float32's rounding otherwise (not included).
        triangles_removed: triangles the optimize stage removed from the tessellated mesh
            (0 with tessellation.optimize off).
        ideal_triangles: N_ideal, the fewest triangles an ideal mesher would need to hold
            the part's measured deviation (`prep.kernel.ideal`); null unless
            tessellation.ideal asks for it.
        n_over_ideal: triangles / ideal_triangles; null with it.
    """

    name: str
    triangles: int
    max_deviation_mm: float
    mesh_max_deviation_mm: float
    p99_deviation_mm: float
    tolerance_mm: float
    model_tolerance_mm: float
    guarantee: Guarantee
    faces: int
    faces_refined: int
    faces_over: int
    faces_unmeasured: int
    faces_area_mismatch: int
    estimated_triangles: int
    rounds: int
    open_edges: int
    message: str
    healing: HealingRecord
    uv: UVRecord
    materials: tuple[str, ...]
    lods: tuple[LodLevel, ...] = ()
    instances: int = 1
    worst_deviation_at_mm: tuple[float, ...] | None = None
    faces_occt_geometry: int = 0
    position_step_mm: float | None = None
    position_error_mm: float = 0.0
    triangles_removed: int = 0
    ideal_triangles: float | None = None
    n_over_ideal: float | None = None

    def as_written(self, step_mm: float | None, error_mm: float) -> MeshRecord:
        """This record once its mesh is written with positions on a grid of `step_mm` (None:
        float32) that moved no vertex by more than `error_mm`."""
        dev = self.max_deviation_mm + (error_mm if step_mm is not None else 0.0)
        return dataclasses.replace(self, position_step_mm=step_mm, position_error_mm=error_mm,
                                   max_deviation_mm=dev)

    @classmethod
    def of(cls, *, name: str, triangles: int, mesh, healing: HealingRecord, uv: UVRecord,
           materials: tuple[str, ...], lods: tuple[LodLevel, ...] = (), instances: int = 1,
           worst_deviation_at_mm: tuple[float, ...] | None = None) -> MeshRecord:
        """The record from the tessellation stage's `prep.kernel.tessellate.MeshReport`
        (`mesh`) and the healing and uv records of the same prototype; `worst_deviation_at_mm`
        from `prep.report.inspect.worst_centroid_mm`."""
        return cls(
            name=name, triangles=triangles,
            max_deviation_mm=max(mesh.max_deviation_mm, healing.changed_max_deviation_mm),
            mesh_max_deviation_mm=mesh.max_deviation_mm, p99_deviation_mm=mesh.p99_deviation_mm,
            tolerance_mm=mesh.tolerance_mm, model_tolerance_mm=mesh.model_tolerance_mm,
            guarantee=mesh.guarantee, faces=mesh.faces, faces_refined=mesh.faces_refined,
            faces_over=mesh.faces_over, faces_unmeasured=mesh.faces_unmeasured,
            faces_area_mismatch=mesh.faces_area_mismatch, estimated_triangles=mesh.estimated_triangles,
            rounds=mesh.rounds, open_edges=healing.open_edges_after, message=mesh.message,
            healing=healing, uv=uv, materials=tuple(materials), lods=tuple(lods), instances=instances,
            worst_deviation_at_mm=worst_deviation_at_mm,
            faces_occt_geometry=mesh.faces_occt_geometry, triangles_removed=mesh.triangles_removed,
            ideal_triangles=mesh.ideal_triangles,
            n_over_ideal=None if mesh.ideal_triangles is None else mesh.triangles / mesh.ideal_triangles)


# --------------------------------------------------------------------------- file records

@dataclass(frozen=True, kw_only=True)
class ByteCounts(Record):
    """Bytes written per kind of data (accessor and image data without alignment padding).

    Attributes:
        POSITION: vertex positions, bytes.
        NORMAL: vertex normals, bytes.
        TEXCOORD_0: texture coordinates, bytes.
        TANGENT: tangents, bytes.
        indices: triangle indices, bytes.
        images: embedded PNG textures, bytes.
        json: the (padded) JSON chunk or .gltf file, bytes.
        total: the file's size, bytes (.gltf and .bin together).
        _DEVIATION: the _DEVIATION vertex attribute, bytes (only where it is written).
    """

    POSITION: int
    NORMAL: int
    TEXCOORD_0: int
    TANGENT: int
    indices: int
    images: int
    json: int
    total: int
    _DEVIATION: int | None = field(default=None, metadata={OMIT_NONE: True})


@dataclass(frozen=True, kw_only=True)
class StageSeconds(Record):
    """Wall time per stage of one file, s, summed over its prototypes.

    Attributes:
        read: reading the CAD file, s.
        sew: sewing, s.
        mesh: tessellation, s.
        measure: measuring the deviation (and again after healing), s.
        weld: mesh healing, s.
        uv: texture coordinates and tangents, s.
        lod: levels of detail, s.
        scene: the scene stage (instancing, tiny parts, hidden removal; `prep.scene.stage`), s.
        write: writing the glTF, s; null until it is written (`prep.api.Conversion.save`).
        optimize: the optimize stage (fewer triangles per face, checked against the exact
            surface; `prep.kernel.optimize`), s; 0 with tessellation.optimize off.
        ideal: computing N_ideal for the report (`prep.kernel.ideal`), s; 0 with
            tessellation.ideal off.
    """

    read: float
    sew: float
    mesh: float
    measure: float
    weld: float
    uv: float
    lod: float
    scene: float = 0.0
    write: float | None = None
    optimize: float = 0.0
    ideal: float = 0.0


@dataclass(frozen=True, kw_only=True)
class ScenePart(Record):
    """What the scene stage did to one prototype (`prep.scene.stage`).

    Attributes:
        name: the prototype's name.
        part: its index among the file's prototypes (its mesh entry).
        instances_before: nodes placing it before the stage.
        instances_after: nodes placing it after (0: gone from the file, hidden, dropped as
            tiny, or placed through the mesh it is an instance of).
        triangles_before: its triangles before the stage.
        triangles_after: its triangles written (0 where nothing places it).
        faces_before: B-rep faces with triangles before the stage.
        faces_after: B-rep faces with triangles written.
        instance_of: the prototype whose mesh now stands for it (instance_shapes), or null.
        instance_distance_mm: the measured symmetric Hausdorff distance between that mesh,
            placed, and its own, mm, or null.
        screen_fraction: its size over the view height at the review distance, or null
            where tiny parts are off.
        tiny: "coarsest" or "drop" where it was a tiny part, else null.
    """

    name: str
    part: int
    instances_before: int
    instances_after: int
    triangles_before: int
    triangles_after: int
    faces_before: int
    faces_after: int
    instance_of: str | None = None
    instance_distance_mm: float | None = None
    screen_fraction: float | None = None
    tiny: Literal["coarsest", "drop"] | None = None


@dataclass(frozen=True, kw_only=True)
class SceneRecord(Record):
    """The scene stage of one output (`prep.scene.stage`): its settings and what it removed.

    Attributes:
        hidden_removal: "off", "parts", "faces" or "triangles".
        views: views rendered for hidden removal (the sphere's and the viewpoints'), 0 when off.
        resolution: pixels per side of each view.
        adjacency: rings of neighbours kept around what was seen.
        instance_shapes: whether congruent parts were made instances of one mesh.
        instanced_parts: prototypes now drawn through another's mesh.
        tiny_parts: prototypes treated as tiny (coarsest level or dropped).
        parts_removed: prototypes no node places any more, for any reason (instanced ones
            included).
        placements_removed: placements (nodes) removed, hidden or tiny.
        faces_removed: B-rep faces with triangles before and none after, over the
            prototypes still written.
        triangles_before: triangles of the placed prototypes before the stage, each once.
        triangles_after: triangles written, each prototype once.
        triangles_drawn_before: triangles drawn before, every placement counted.
        triangles_drawn_after: triangles drawn after, every placement counted.
        seconds: the stage's wall time, s.
        seconds_instancing: of which matching shapes, s.
        seconds_visibility: of which rendering the views and removing, s.
        parts: one entry per prototype.
    """

    hidden_removal: Literal["off", "parts", "faces", "triangles"]
    views: int
    resolution: int
    adjacency: int
    instance_shapes: bool
    instanced_parts: int
    tiny_parts: int
    parts_removed: int
    placements_removed: int
    faces_removed: int
    triangles_before: int
    triangles_after: int
    triangles_drawn_before: int
    triangles_drawn_after: int
    seconds: float
    seconds_instancing: float
    seconds_visibility: float
    parts: tuple[ScenePart, ...]

    @classmethod
    def of(cls, *, settings, views: int, parts: tuple[ScenePart, ...], seconds: float,
           seconds_instancing: float, seconds_visibility: float) -> SceneRecord:
        """The record from the scene settings (`Settings.scene`) and the per-part rows."""
        placed = [p for p in parts if p.instances_before > 0]
        return cls(
            hidden_removal=settings.hidden_removal, views=int(views), resolution=int(settings.resolution),
            adjacency=int(settings.adjacency), instance_shapes=bool(settings.instance_shapes),
            instanced_parts=sum(p.instance_of is not None for p in parts),
            tiny_parts=sum(p.tiny is not None for p in parts),
            parts_removed=sum(p.instances_after == 0 for p in placed),
            # Instancing moves placements from one prototype to another, keeping their count.
            placements_removed=int(sum(p.instances_before for p in parts) - sum(p.instances_after for p in parts)),
            faces_removed=int(sum(p.faces_before - p.faces_after for p in placed if p.instances_after > 0)),
            triangles_before=int(sum(p.triangles_before for p in placed)),
            triangles_after=int(sum(p.triangles_after for p in parts if p.instances_after > 0)),
            triangles_drawn_before=int(sum(p.triangles_before * p.instances_before for p in parts)),
            triangles_drawn_after=int(sum(p.triangles_after * p.instances_after for p in parts)),
            seconds=seconds, seconds_instancing=seconds_instancing, seconds_visibility=seconds_visibility,
            parts=tuple(parts))


@dataclass(frozen=True, kw_only=True)
class Validation(Record):
    """The Khronos glTF-Validator's verdict on one output.

    Attributes:
        errors: errors found.
        warnings: warnings found.
        infos: infos found.
        codes: the codes of the errors and warnings, sorted.
    """

    errors: int
    warnings: int
    infos: int
    codes: tuple[str, ...]


@dataclass(frozen=True, kw_only=True)
class ValidationSkipped(Record):
    """The validator did not run.

    Attributes:
        skipped: why (not installed, or it failed).
    """

    skipped: str


@dataclass(frozen=True, kw_only=True)
class FileReport(Record):
    """A converted file (an entry of "parts" with status "ok").

    Attributes:
        source: the CAD file's path, as given.
        output: the glTF's path; null until written (`prep.api.Conversion.save`).
        status: "ok".
        error: null.
        material: the preset that replaced the material rules (--material), or null.
        validation: the glTF-Validator's verdict (validate_gltf), or null.
        preview: the preview PNG's path (preview_images), or null.
        format: "step" or "iges".
        unit: the file's length unit ("mm", "inch", ...); the data is in mm.
        triangles: triangles written, each prototype once (after the scene stage).
        triangles_drawn: triangles drawn, every instance counted (after the scene stage).
        max_deviation_mm: the worst prototype's largest measured deviation from the exact
            B-rep, mm (on the written mesh).
        p99_deviation_mm: the worst prototype's 99th percentile deviation, mm.
        model_tolerance_mm: the file's own worst edge tolerance (widened where sewing
            joined wider gaps), mm: what the mesh can be held to.
        tolerance_mm: the smallest chord tolerance asked of its prototypes, mm.
        guarantee: the weakest of its prototypes' guarantees (see the mesh entry).
        open_edges: open mesh edges written.
        open_edge_length_mm: their length, mm.
        open_edges_before: open mesh edges before healing (after sewing).
        open_edge_length_before_mm: their length, mm.
        crack_length_mm: open length off the B-rep's free boundary (cracks left), mm, or
            null where no prototype's B-rep could tell.
        non_manifold_edges: edges used by three or more triangles, written.
        tjunctions_fixed: T-junctions healing closed.
        degenerate_removed: degenerate triangles healing removed.
        sew_bound_hit: why sewing was skipped for a bound (face count, time), one line per
            distinct reason, or null.
        xatlas_seconds: time xatlas took over all prototypes, s.
        uv_fallbacks: prototypes that fell back from an atlas to surface texcoords.
        materials: the presets the faces got, sorted.
        bytes: bytes written per kind of data; null until written.
        seconds_by_stage: wall time per stage.
        meshes: one entry per prototype.
        seconds: wall time of the whole file, s (until written: without writing).
        cached: this entry is the last run's (input, settings, prep and output unchanged).
        preview_error: why the preview failed (only present then).
        partial: what the file lost on its way into OCCT, converted anyway because
            allow_partial is on (only present then).
        scene: what the scene stage did (only present where it ran).
    """

    source: str
    output: str | None = None
    status: Literal["ok"] = "ok"
    error: None = None
    material: str | None = None
    validation: Validation | ValidationSkipped | None = None
    preview: str | None = None
    format: Literal["step", "iges"]
    unit: str
    triangles: int
    triangles_drawn: int
    max_deviation_mm: float
    p99_deviation_mm: float
    model_tolerance_mm: float
    tolerance_mm: float | None
    guarantee: Guarantee
    open_edges: int
    open_edge_length_mm: float
    open_edges_before: int
    open_edge_length_before_mm: float
    crack_length_mm: float | None
    non_manifold_edges: int
    tjunctions_fixed: int
    degenerate_removed: int
    sew_bound_hit: tuple[str, ...] | None
    xatlas_seconds: float
    uv_fallbacks: int
    materials: tuple[str, ...]
    bytes: ByteCounts | None = None
    seconds_by_stage: StageSeconds
    meshes: tuple[MeshRecord, ...]
    seconds: float
    cached: bool = False
    preview_error: str | None = field(default=None, metadata={OMIT_NONE: True})
    partial: PartialRecord | None = field(default=None, metadata={OMIT_NONE: True})
    scene: SceneRecord | None = field(default=None, metadata={OMIT_NONE: True})

    @classmethod
    def of(cls, *, source: str, material: str | None, format: str, unit: str,
           meshes: tuple[MeshRecord, ...], file_edge_tolerance_mm: float, materials: list[str],
           seconds_by_stage: StageSeconds, seconds: float, partial: dict | None = None) -> FileReport:
        """A file's record from its prototypes' records (not yet written); `partial` is the
        read's `prep.kernel.read.TransferCheck.as_dict()` where the file lost entities."""
        heal = [m.healing for m in meshes]

        def total(key):
            vals = [getattr(h, key) for h in heal if getattr(h, key) is not None]
            return sum(vals) if vals else None

        statuses = [m.guarantee for m in meshes]
        return cls(
            source=source, material=material, format=format, unit=unit,
            triangles=int(sum(m.triangles for m in meshes)),
            triangles_drawn=int(sum(m.triangles * int(m.instances) for m in meshes)),
            max_deviation_mm=max((m.max_deviation_mm for m in meshes), default=0.0),
            p99_deviation_mm=max((m.p99_deviation_mm for m in meshes), default=0.0),
            # Sewing widens the tolerance of the edges it joins to cover their gap: the
            # sewn model's own tolerance is then what the mesh can be held to.
            model_tolerance_mm=max([file_edge_tolerance_mm]
                                   + [m.model_tolerance_mm for m in meshes if m.model_tolerance_mm > m.tolerance_mm]),
            tolerance_mm=min((m.tolerance_mm for m in meshes), default=None),
            guarantee=next((s for s in GUARANTEE_ORDER if s in statuses), "met"),
            open_edges=int(total("open_edges_after")), open_edge_length_mm=float(total("open_length_after_mm")),
            open_edges_before=int(total("open_edges_before")),
            open_edge_length_before_mm=float(total("open_length_before_mm")),
            crack_length_mm=total("crack_length_after_mm"),
            non_manifold_edges=int(total("non_manifold_after")),
            tjunctions_fixed=int(total("tjunctions_fixed")), degenerate_removed=int(total("degenerate_removed")),
            sew_bound_hit=tuple(sorted({h.sew_skipped for h in heal if h.sew_bound_hit})) or None,
            xatlas_seconds=float(sum(m.uv.xatlas_seconds for m in meshes)),
            uv_fallbacks=int(sum(m.uv.fallback for m in meshes)),
            materials=tuple(materials), seconds_by_stage=seconds_by_stage, meshes=tuple(meshes),
            seconds=seconds, partial=PartialRecord.of(partial))

    def written(self, output: str, sizes: dict, seconds: float, layout: list = ()) -> FileReport:
        """This record once written to `output`: its byte counts (`prep.gltf.write`'s
        dict) and the write's `seconds`, added to the stage times and the total; `layout`
        (the writer's `MeshLayout`s, `part` indexing `meshes`) gives each mesh's position
        grid and the deviation it added."""
        meshes = list(self.meshes)
        for m in layout:
            if 0 <= m.part < len(meshes):
                meshes[m.part] = meshes[m.part].as_written(m.position_step_mm, m.position_error_mm)
        worst = max((m.max_deviation_mm for m in meshes), default=self.max_deviation_mm)
        return dataclasses.replace(self, output=output, bytes=ByteCounts(**sizes),
                                   meshes=tuple(meshes), max_deviation_mm=worst,
                                   seconds_by_stage=dataclasses.replace(self.seconds_by_stage, write=seconds),
                                   seconds=self.seconds + seconds)


@dataclass(frozen=True, kw_only=True)
class PartialRecord(Record):
    """What a file lost on its way into OCCT (`prep.kernel.read.TransferCheck`): a file
    that lost anything is "partial", and fails unless allow_partial is on.

    Attributes:
        entities: entities in the file as OCCT parsed it.
        lost: the sum of the losses below.
        unreadable: entities dropped for a syntax error.
        unknown_types: (IGES) entities of a standard type number OCCT does not know.
        unresolved_references: references to entities the file does not hold, or that
            geometry or topology makes to an entity of a type it cannot take.
        transfer_failures: entities the translator gave up on.
        faces_declared: face entities in the file, or null before the transfer.
        faces_transferred: distinct faces transferred, or null before the transfer.
        faces_lost: faces declared and not transferred.
        faces_without_geometry: transferred faces with neither a surface nor a triangulation.
        messages: OCCT's first messages about the losses, one line each.
    """

    entities: int
    lost: int
    unreadable: int
    unknown_types: int
    unresolved_references: int
    transfer_failures: int
    faces_declared: int | None
    faces_transferred: int | None
    faces_lost: int
    faces_without_geometry: int
    messages: tuple[str, ...]

    @classmethod
    def of(cls, check: dict | None) -> PartialRecord | None:
        """The record of a `TransferCheck.as_dict()`, or None for None."""
        return None if check is None else cls.from_dict(check)


@dataclass(frozen=True, kw_only=True)
class FailedFile(Record):
    """A file the conversion refused or failed on (status "failed"): bad data, a kernel
    failure, or a bug, said in one line. Nothing was written.

    Attributes:
        source: the CAD file's path, as given.
        output: null.
        status: "failed".
        error: one line naming the file and the cause.
        material: the preset that replaced the material rules (--material), or null.
        validation: null.
        preview: null.
        seconds: wall time until it failed, s.
        cached: false (a failed file is tried again next run).
        partial: what the file lost on its way into OCCT, where that is why it failed
            (allow_partial off; only present then).
    """

    source: str
    output: None = None
    status: Literal["failed"] = "failed"
    error: str
    material: str | None = None
    validation: None = None
    preview: None = None
    seconds: float
    cached: bool = False
    partial: PartialRecord | None = field(default=None, metadata={OMIT_NONE: True})


@dataclass(frozen=True, kw_only=True)
class WorkerFailure(Record):
    """A file whose worker process crashed (inside OCCT), was killed at the timeout, or
    whose Dask task failed (status "failed"): no conversion result came back.

    Attributes:
        source: the CAD file's path, as given.
        output: null.
        status: "failed".
        error: one line naming the file and what happened to the worker.
        seconds: the timeout that killed it, s, or null.
        cached: false.
    """

    source: str
    output: None = None
    status: Literal["failed"] = "failed"
    error: str
    seconds: float | None = None
    cached: bool = False


@dataclass(frozen=True, kw_only=True)
class SkippedPath(Record):
    """A path that an input directory's search met and could not take (status
    "skipped"): a folder that cannot be listed, a dangling link, an entry that is not a
    regular file (`prep.kernel.formats.find_cad_files`). Nothing was converted from it.

    Attributes:
        source: the path.
        output: null.
        status: "skipped".
        error: one line naming the path and why it was skipped.
        seconds: null.
        cached: false.
    """

    source: str
    output: None = None
    status: Literal["skipped"] = "skipped"
    error: str
    seconds: None = None
    cached: bool = False


PartEntry = Union[FileReport, FailedFile, WorkerFailure, SkippedPath]


def entry_from_dict(data: dict) -> FileReport | FailedFile | WorkerFailure | SkippedPath:
    """The record of one "parts" entry (from a worker, the cache or report.json)."""
    return _read(PartEntry, data, "parts entry")


@dataclass(frozen=True, kw_only=True)
class Totals(Record):
    """The run in numbers.

    Attributes:
        files: input files (and skipped paths).
        ok: files converted (or unchanged since the last run).
        failed: files that failed, and skipped paths.
        skipped: paths skipped (counted in failed too): nothing could be read there.
        cached: files unchanged since the last run, not converted again.
        triangles: triangles written over all files, each prototype once.
        xatlas_seconds: time xatlas took over all files, s.
        uv_fallbacks: prototypes that fell back to surface texcoords.
        seconds: wall time of the run, s.
    """

    files: int
    ok: int
    failed: int
    skipped: int
    cached: int
    triangles: int
    xatlas_seconds: float
    uv_fallbacks: int
    seconds: float

    @classmethod
    def of(cls, parts, seconds: float) -> Totals:
        return cls(files=len(parts), ok=sum(p.status == "ok" for p in parts),
                   failed=sum(p.status != "ok" for p in parts), skipped=sum(p.status == "skipped" for p in parts),
                   cached=sum(bool(p.cached) for p in parts),
                   triangles=int(sum(getattr(p, "triangles", 0) or 0 for p in parts)),
                   xatlas_seconds=float(sum(getattr(p, "xatlas_seconds", 0.0) or 0.0 for p in parts)),
                   uv_fallbacks=int(sum(getattr(p, "uv_fallbacks", 0) or 0 for p in parts)),
                   seconds=seconds)


@dataclass(frozen=True, kw_only=True)
class MergedScene(Record):
    """OUT/scene.glb (`scene.merge`): every converted file's parts in one scene, with the
    scene stage run over all of them at once (`prep.pipeline.merge_file`).

    Attributes:
        output: the merged glTF's path, or null where it failed.
        status: "ok" or "failed".
        error: why it failed (one line), or null.
        sources: the input files whose parts it holds, in input order.
        triangles: triangles written, each prototype once.
        triangles_drawn: triangles drawn, every placement counted.
        bytes: bytes written per kind of data; null where it failed.
        scene: what the scene stage did; null where it failed.
        seconds: wall time of the merge, the stage and the write, s.
        cached: the last run's scene.glb, kept: no input, setting or prep changed.
    """

    output: str | None = None
    status: Literal["ok", "failed"] = "ok"
    error: str | None = None
    sources: tuple[str, ...] = ()
    triangles: int = 0
    triangles_drawn: int = 0
    bytes: ByteCounts | None = None
    scene: SceneRecord | None = None
    seconds: float = 0.0
    cached: bool = False


@dataclass(frozen=True, kw_only=True)
class Report(Record):
    """report.json: a batch run.

    Attributes:
        prep_version: the prep that wrote it.
        settings: the settings in effect, flat by key as YAML and the command line name
            them (`prep.config.settings.Settings.as_dict`; units as the settings say).
        totals: the run in numbers.
        parts: one entry per input file, in input order, then one per skipped path.
        write_errors: files beside the outputs that could not be written (a cache record,
            report.html), one line each; only present when there are any (exit code 3).
        scene: the merged scene of all files (scene.merge); only present then.
    """

    prep_version: str
    settings: dict[str, Any]
    totals: Totals
    parts: tuple[PartEntry, ...]
    scene: MergedScene | None = field(default=None, metadata={OMIT_NONE: True})
    write_errors: tuple[str, ...] | None = field(default=None, metadata={OMIT_NONE: True})


# --------------------------------------------------------------------------- conversion

def _written(cls) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.metadata.get(WRITTEN, True)]


_HINTS: dict[type, dict] = {}


def _hints(cls) -> dict:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _is_record(tp) -> bool:
    return isinstance(tp, type) and issubclass(tp, Record) and dataclasses.is_dataclass(tp)


def _plain(value):
    if isinstance(value, Record):
        return value.to_dict()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _fits(cls, data) -> bool:
    """Whether `data` has the keys `cls.to_dict` writes and the values its Literal fields
    allow: how a union of records picks its member."""
    if not isinstance(data, dict):
        return False
    fields = _written(cls)
    names = {f.name for f in fields}
    always = {f.name for f in fields if not f.metadata.get(OMIT_NONE)}  # what to_dict always writes
    if not (always <= set(data) <= names):
        return False
    hints = _hints(cls)
    return all(data[n] in typing.get_args(hints[n]) for n in data
               if typing.get_origin(hints[n]) is Literal)


def _read(tp, value, where: str):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in args:
            if _is_record(arg):
                if _fits(arg, value):
                    return arg.from_dict(value)
            elif arg is not type(None):
                try:
                    return _read(arg, value, where)
                except ValueError:
                    continue
        raise ValueError(f"{where}: {_short(value)} is none of {tp}")
    if origin is Literal:
        if value not in args:
            raise ValueError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {_short(value)}")
        return tuple(_read(args[0], v, where) for v in value)
    if origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected an object, got {_short(value)}")
        return {k: _read(args[1], v, where) for k, v in value.items()}
    if _is_record(tp):
        return tp.from_dict(value)
    if tp is type(None):
        if value is not None:
            raise ValueError(f"{where}: expected null, got {_short(value)}")
        return None
    if tp in _ACCEPTS:
        # Values stay as they are (numpy scalars included): to_dict must give back the
        # very values a stage reported.
        if not _ACCEPTS[tp](value):
            raise ValueError(f"{where}: expected {tp.__name__}, got {_short(value)}")
        return value
    raise TypeError(f"{where}: records cannot hold {tp}")  # a record declared with an unsupported type


def _is_bool(v) -> bool:
    return isinstance(v, bool) or type(v).__name__ == "bool_"  # numpy's too


_ACCEPTS = {bool: _is_bool, str: lambda v: isinstance(v, str),
            int: lambda v: isinstance(v, numbers.Integral) and not _is_bool(v),
            float: lambda v: isinstance(v, numbers.Real) and not _is_bool(v)}


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


# --------------------------------------------------------------------------- the schema

_JSON_TYPES = {int: "integer", float: "number", str: "string", bool: "boolean", type(None): "null"}


def _field_docs(cls) -> dict[str, str]:
    """{field name: its line (and continuation lines) in the class docstring's
    "Attributes:" section}; "a, b: text" documents both."""
    lines = (cls.__doc__ or "").splitlines()
    try:
        start = next(i for i, ln in enumerate(lines) if ln.strip() == "Attributes:")
    except StopIteration:
        return {}
    docs: dict[str, str] = {}
    names: list[str] = []
    indent = None
    for ln in lines[start + 1:]:
        if not ln.strip():
            break
        depth = len(ln) - len(ln.lstrip())
        if indent is None:
            indent = depth
        m = re.match(r"\s*([A-Za-z_0-9]+(?:, [A-Za-z_0-9]+)*): (.*)", ln)
        if depth == indent and m:
            names = m.group(1).split(", ")
            for n in names:
                docs[n] = m.group(2).strip()
        elif depth > indent and names:
            for n in names:
                docs[n] += " " + ln.strip()
        else:
            break
    return docs


def _schema(tp, defs: dict) -> dict:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return {}
    if tp in _JSON_TYPES:
        return {"type": _JSON_TYPES[tp]}
    if origin is Literal:
        return {"enum": list(args)}
    if origin in (Union, types.UnionType):
        subs = [_schema(a, defs) for a in args]
        if all(set(s) == {"type"} for s in subs):
            return {"type": [s["type"] for s in subs]}
        return {"anyOf": subs}
    if origin in (tuple, list):
        assert origin is list or len(args) == 2 and args[1] is Ellipsis, tp  # variable-length only
        return {"type": "array", "items": _schema(args[0], defs)}
    if origin is dict:
        assert args[0] is str, tp
        return {"type": "object", "additionalProperties": _schema(args[1], defs)}
    if _is_record(tp):
        if tp.__name__ not in defs:
            defs[tp.__name__] = None  # placed first, so that defs list parents before children
            defs[tp.__name__] = _record_schema(tp, defs)
        return {"$ref": f"#/$defs/{tp.__name__}"}
    raise TypeError(f"no JSON Schema for {tp}")


def _record_schema(cls, defs: dict) -> dict:
    docs = _field_docs(cls)
    hints = _hints(cls)
    props, required = {}, []
    for f in _written(cls):
        if f.name not in docs:
            raise TypeError(f"{cls.__name__}.{f.name} has no line in the docstring's Attributes")
        props[f.name] = {"description": docs[f.name], **_schema(hints[f.name], defs)}
        if not f.metadata.get(OMIT_NONE):
            required.append(f.name)
    summary = " ".join((cls.__doc__ or "").split("\n\n")[0].split())
    return {"type": "object", "description": summary, "properties": props, "required": required,
            "additionalProperties": False}


def report_schema() -> dict:
    """The JSON Schema (draft 2020-12) of report.json, from the records above."""
    defs: dict = {}
    root = _schema(Report, defs)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "prep report.json",
            "description": ("What `prep batch` and `prep nightly` write as OUT/report.json; generated "
                            f"from prep/report/records.py (regenerate: {REGENERATE})."),
            **root, "$defs": defs}


def schema_text() -> str:
    """The schema as the shipped file holds it."""
    return json.dumps(report_schema(), indent=1, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args == ["--write"]:
        SCHEMA_PATH.write_text(schema_text(), encoding="utf-8")
        print(f"wrote {SCHEMA_PATH}")
        return 0
    if args:
        print("usage: python -m prep.report.records [--write]", file=sys.stderr)
        return 2
    sys.stdout.write(schema_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
