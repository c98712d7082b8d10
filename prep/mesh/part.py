"""The data passed between stages: one frozen `Part` per meshed prototype, and a `Scene`.

In:  nothing (definitions only).
Out: `Part` (triangles grouped by B-rep face, per-vertex exact-surface data) and `Scene`
     (the CAD assembly tree whose leaves reference parts by index, so instances share one
     prototype mesh).
Units: millimetres and the part's own frame everywhere; glTF conversion to metres happens
only in `prep.gltf.write`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class Part:
    """A meshed prototype shape. Out of tessellation, vertices are not shared between B-rep
    faces, so every per-face quantity is exact; after welding (`prep.mesh.heal`) a vertex may
    serve several faces, and `vertex_face`/`surface_uv` are then those of one of them.

    Attributes:
        name: the prototype's name (UTF-8), from the CAD file or derived from the file name.
        positions: (n, 3) float64, mm, part frame.
        normals: (n, 3) float32, unit, from the exact surface, pointing out of the material
            (face orientation applied).
        surface_uv: (n, 2) float64, the (u, v) parameters of each vertex on its own face's
            surface (surface units: mm for planes, radians for angles, ...).
        vertex_face: (n,) int32, B-rep face index of each vertex, 0 <= i < n_faces.
        triangles: (m, 3) int64, indices into positions, counter-clockwise seen from outside.
        triangle_face: (m,) int32, B-rep face index of each triangle.
        face_colors: (n_faces, 4) float32, linear RGBA of each face; rows of NaN where a face
            has no colour of its own (it then takes `color`).
        color: (4,) float32 linear RGBA of the part, or None where the CAD file gives none.
        texcoord: (n, 2) float32 texture coordinates (`prep.mesh.uv`: one unit is the scene's mm
            per texture repeat), or None where no material of the part samples a texture.
        tangent: (n, 4) float32, glTF TANGENT: xyz unit and orthogonal to the normal, w = +1
            or -1 the bitangent's sign (`prep.mesh.tangents`), or None where none is needed.
        face_material: (n_faces,) int32 index of each face's material in `Scene.materials`,
            or None: then every face gets a plain material in its CAD colour.
        triangle_deviation: (m,) float32, mm, per triangle the largest measured distance
            from its face's exact surface over its centroid and edge-midpoint samples; NaN
            where its face has no exact surface; None where nothing was measured. A stage
            that changes the triangles must measure again or drop it.
    """

    name: str
    positions: np.ndarray
    normals: np.ndarray
    surface_uv: np.ndarray
    vertex_face: np.ndarray
    triangles: np.ndarray
    triangle_face: np.ndarray
    face_colors: np.ndarray
    color: np.ndarray | None = None
    texcoord: np.ndarray | None = None
    tangent: np.ndarray | None = None
    face_material: np.ndarray | None = None
    triangle_deviation: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.positions)
        assert self.positions.shape == (n, 3), self.positions.shape
        assert self.normals.shape == (n, 3)
        assert self.surface_uv.shape == (n, 2)
        assert self.vertex_face.shape == (n,)
        assert self.triangles.ndim == 2 and self.triangles.shape[1] == 3
        assert self.triangle_face.shape == (len(self.triangles),)
        assert self.face_colors.ndim == 2 and self.face_colors.shape[1] == 4
        assert self.texcoord is None or self.texcoord.shape == (n, 2), self.texcoord.shape
        assert self.tangent is None or self.tangent.shape == (n, 4), self.tangent.shape
        assert self.face_material is None or self.face_material.shape == (len(self.face_colors),)
        assert self.triangle_deviation is None or self.triangle_deviation.shape == (len(self.triangles),), \
            "triangle_deviation does not match the triangles (a stage changed them and kept it)"
        for arr in (self.positions, self.normals, self.surface_uv, self.vertex_face, self.triangles,
                    self.triangle_face, self.face_colors, self.texcoord, self.tangent, self.face_material,
                    self.triangle_deviation):
            if arr is not None:
                arr.flags.writeable = False  # frozen means the arrays too

    # The arrays with one row per vertex: what a re-indexing of the vertices must carry.
    PER_VERTEX = ("positions", "normals", "surface_uv", "vertex_face", "texcoord", "tangent")

    def gather_vertices(self, src: np.ndarray, **fields) -> Part:
        """This part with vertex i a copy of vertex src[i] ((n',) int indices): every
        per-vertex array gathered, except those given in `fields`, which replace theirs
        (`triangles` too, where the re-indexing changes them)."""
        out = {name: None if getattr(self, name) is None else np.ascontiguousarray(getattr(self, name)[src])
               for name in self.PER_VERTEX if name not in fields}
        return dataclasses.replace(self, **out, **fields)

    @property
    def n_faces(self) -> int:
        return len(self.face_colors)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)


@dataclass(frozen=True)
class Node:
    """One node of the assembly tree.

    Attributes:
        name: instance name (UTF-8); may be empty.
        matrix: (4, 4) float64, mm, this node's transform relative to its parent
            (column vectors: p_parent = matrix @ p_local).
        children: indices into `Scene.nodes`.
        part: index into `Scene.parts` for a leaf that places a prototype, else None.
    """

    name: str
    matrix: np.ndarray
    children: tuple[int, ...] = ()
    part: int | None = None


@dataclass(frozen=True)
class Scene:
    """A converted file: the node tree and the prototype parts it references.

    Attributes:
        source: path of the CAD file it came from.
        nodes: all nodes; `roots` indexes the top-level ones.
        roots: indices into `nodes`.
        parts: the meshed prototypes; several nodes may reference one part (instancing).
        unit: the length unit the file was written in ("mm", "inch", "m", ...); the data is
            already converted to mm.
        extras: provenance and settings to carry into the output (JSON-serialisable).
        materials: the `prep.materials.presets.Preset`s that `Part.face_material` indexes.
        part_extras: per part, a JSON-serialisable dict written as its mesh's extras
            (provenance: part id, tolerance asked, deviation measured), or () for none.
        mm_per_repeat: mm of surface per TEXCOORD_0 unit (`prep.mesh.uv`), which sets the
            tiling of the materials' textures.
        double_sided: per part, whether it is an open surface (sheet metal, a panel's
            skin) whose back a viewer may see: its materials get glTF's doubleSided, so
            viewers neither cull nor darken that side; () for all closed.
        part_lods: per part, its coarser levels as ((Part over the same vertices,
            screen coverage), ...) (`prep.mesh.lod`), or () for none.
        up_axis: which axis of the data is up: "z" (CAD's convention) makes the glTF writer
            turn the roots -90 degrees about X, since glTF's up is +Y; "y" writes as is.
        deviation_attribute: whether the glTF writer gives the full-resolution primitives a
            _DEVIATION vertex attribute (mm) from each part's `triangle_deviation`.
        gpu_instancing_min: a part placed by at least this many leaf nodes is written as
            one node with EXT_mesh_gpu_instancing (0: never); as two where some of the
            placements mirror it (`prep.gltf.write`).
        quantize: whether the writer gives the vertex attributes integer types
            (KHR_mesh_quantization): positions on a grid each part's deviation budget
            allows (`prep.gltf.quantize`), 8-bit normals and tangents, 16-bit texture
            coordinates.
        compress: "none" or "meshopt": the writer codes vertex and index data with
            EXT_meshopt_compression.
        compress_fallback: with compress, the plain data is written too, for viewers
            without the extension (larger than writing none).
    """

    source: str
    nodes: tuple[Node, ...]
    roots: tuple[int, ...]
    parts: tuple[Part, ...]
    unit: str = "mm"
    extras: dict = field(default_factory=dict)
    materials: tuple = ()
    part_extras: tuple = ()
    mm_per_repeat: float = 100.0
    up_axis: str = "y"
    part_lods: tuple = ()
    double_sided: tuple = ()
    deviation_attribute: bool = False
    gpu_instancing_min: int = 0
    quantize: bool = False
    compress: str = "none"
    compress_fallback: bool = False
