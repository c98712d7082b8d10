"""Write a `Scene` as glTF 2.0 for real-time viewers: one .glb, or .gltf + .bin.

In:  a `prep.mesh.part.Scene`: millimetres, 4x4 column-vector node matrices, linear RGBA colours,
     per-face material presets (`prep.materials.presets`).
Out: the file(s), written atomically and byte-for-byte reproducibly, and a dict of byte
     counts {"POSITION", "NORMAL", "TEXCOORD_0", "TANGENT", "indices", "images", "json",
     "total"} (accessor and image data without alignment padding, compressed where coded;
     the padded JSON chunk; the file size, both files for .gltf), plus "_DEVIATION" where
     that is written; on request, each full-resolution mesh's `MeshLayout` (for files
     written beside it, and the report's position grid).
Units: metres in the file, as glTF requires. Vertex positions are relative to each part's
own origin (its bounding-box centre rounded to whole millimetres), float32 metres or grid
integers, and that offset (and the grid's step) is folded into the transform of every node
that places the part.

Layout of the file:
  * nodes: the `scene.nodes` tree in depth-first preorder from `scene.roots`, with the node
    names. A node reached twice (a sub-assembly shared by two parents) is written twice,
    because glTF nodes have at most one parent. A node that has both a part and children
    gets an extra child node, named after the part, that carries the mesh, so the part
    origin offset does not leak into the children.
  * transforms as translation / rotation (unit quaternion, x y z w) / scale. Every 4x4 that
    glTF can store at all is such a product (glTF requires `matrix` to be decomposable to
    TRS), so `matrix` is never written; sheared, projective or singular transforms raise
    `PrepError`.
  * Z-up scenes (`scene.up_axis`, CAD's convention) are turned -90 degrees about X at the
    roots, since glTF's up is +Y.
  * GPU instancing (`scene.gpu_instancing_min` > 0): a part placed by at least that many
    leaf nodes (a part and no children; every path to a shared sub-assembly counts) is
    written as one extra root node named after the part (two where some placements mirror
    it, see below), carrying its mesh and EXT_mesh_gpu_instancing: per instance, in
    preorder, float32 TRANSLATION (m) and ROTATION (unit quaternion x y z w), and SCALE
    only where some scale is not 1. Each instance is its leaf's whole chain from the root
    (Z-up turn and part origin included) relative to the node, whose translation is the
    instances' bounding-box centre rounded to whole mm, so float32 keeps their spread, not
    their distance from the origin. Mirrored placements (det < 0) get a second such node
    whose own scale (1, -1, 1) holds the mirror, so that no instance mirrors: a GPU cannot
    flip the winding per instance, and viewers (three.js) flip it by the node's
    determinant only. The leaves are not written (an assembly left without children
    stays, empty); their names go, in instance order, into the node's
    `extras.prep.instance_names`. The extension is also in extensionsRequired: there is no
    fallback, a viewer without it would draw one copy. A part where some placement's world
    transform is not T R S (a non-uniform scale under a rotation) is written as plain nodes.
  * one mesh per referenced `Part` (name = part name, extras = its provenance), shared by
    every node placing it; one primitive per distinct (colour, material preset) in the part,
    in order of first appearance; one material per distinct pair across the file, named by
    the preset and the sRGB hex ("metallic_paint #8a0b0b"; a plain material by the hex
    alone, #rrggbbaa when translucent).
  * per primitive: POSITION and NORMAL of just the vertices it uses, TEXCOORD_0 and TANGENT
    only where the part carries them and the primitive's material uses them
    (`Preset.needs`), indices uint16 when they fit, else uint32; each in its own 4-byte
    aligned buffer view of the one buffer (elements padded to 4 bytes, glTF's rule). With
    `scene.deviation_attribute`, also _DEVIATION (float32 SCALAR, mm: per vertex the largest
    `Part.triangle_deviation` of the primitive's triangles there, -1 where none was
    measured); the levels leave it out.
  * quantization (`scene.quantize`, KHR_mesh_quantization, required where used): a part's
    positions on the integer grid (normalized SHORT or BYTE) that its deviation budget allows, the
    budget being `extras["prep"]` tolerance_mm minus max_deviation_mm (`prep.gltf.quantize`);
    every node placing the mesh (levels and instances too) carries the grid step times
    32767 (127) as its scale. Where no integer type fits, float32, on a power-of-two
    grid when compressing.
    The mesh extras' max_deviation_mm then includes what the grid moved the vertices
    (`position_quantization_mm`). Normals and tangents as normalized BYTE, texture
    coordinates as normalized UNSIGNED_SHORT (SHORT where some are negative) over the
    file's power of two R (`quantize.texcoord_range`), by which every texture tiling is
    multiplied (`mm_per_repeat` * R). Without it, float32 metres and floats throughout.
  * compression (`scene.compress` "meshopt", EXT_meshopt_compression): vertex and index
    views coded by meshoptimizer (`_compress`); their plain data in a fallback buffer that
    holds none (the extension then required), or, with `scene.compress_fallback`, in the
    file too. Levels of detail share the full mesh's vertices: their own compacted rows
    would cost more than the wider indices they save (bench/lod_sharing.py: 3 to 4x).
  * vertex order for the GPU (meshoptimizer, through almeshopt): each primitive's triangles
    in vertex-cache order (`optimize_vertex_cache`; about 0.66-0.72 vertex-cache misses per
    triangle, 16-entry FIFO, on the samples' smooth parts, from 1.1-1.9 in the mesher's
    order), each triangle's corners as the part has them, then its vertices numbered in
    the order those triangles first use them (`optimize_vertex_fetch_remap`). A level of
    detail keeps the full primitive's vertices and numbering; its own triangles are put
    in vertex-cache order alone.
  * materials: the core pbrMetallicRoughness fallback always; KHR_materials_clearcoat,
    _anisotropy, _ior, _transmission, _sheen, _emissive_strength (with emissiveFactor, `_emission`)
    and KHR_texture_transform where a preset uses them
    (the cloth presets' normalTexture: `_cloth`);
    PREP_materials_shading (prep/schema/) for prep's renderer. All in extensionsUsed, none
    in extensionsRequired (only EXT_mesh_gpu_instancing, KHR_mesh_quantization and, without
    fallback data, EXT_meshopt_compression are required). Textures are PNG in buffer views,
    each image written once.
  * `asset.extras` = `scene.extras` updated by the `extras` argument (provenance and
    settings belong to the asset, not to a scene a viewer may rename); omitted when empty.

The writer is hand-rolled on numpy + json + struct rather than trimesh's exporter, which
controls neither instancing, per-part origins, uint16 indices nor byte-identical output.
The document and the binary buffer are built in memory first (`_build`), so adding a
.gltf + .bin writer later only means another `_write_*` on top of the same pair.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from prep import __version__
from prep.atomic import write_atomically, write_set_atomically
from prep.errors import PrepError
from prep.gltf import codes, quantize
from prep.gltf.codes import MM_TO_M
from prep.mesh.part import Part, Scene

NEUTRAL_GREY = (0.8, 0.8, 0.8, 1.0)
UINT16_MAX_VERTICES = 65535  # index 65535 itself is the primitive-restart value, forbidden

# CAD files often carry direction cosines with 6-15 digits; such rotations are snapped to
# the nearest exact one. Anything further from orthonormal is a genuine shear.
_ORTHONORMAL_TOL = 1e-5


def write_glb(scene: Scene, path: str | os.PathLike, *, extras: dict | None = None,
              layout: list | None = None) -> dict:
    """Write `scene` to `path` as GLB; return byte counts (see the module docstring).

    `extras` (JSON-serialisable) is merged over `scene.extras` into `asset.extras`.
    `layout`, where given, gets one `MeshLayout` per full-resolution mesh written.
    Raises `PrepError` for output that can't be written and transforms glTF can't hold.
    The file either appears complete or not at all; an existing file is replaced only on
    success.
    """
    doc, chunks, counts = _build(scene, extras, layout)
    json_bytes = _json_bytes(doc)
    json_bytes += b" " * (-len(json_bytes) % 4)  # the spec pads the JSON chunk with spaces
    bin_length = sum(len(c) for c in chunks)
    total = 12 + 8 + len(json_bytes) + (8 + bin_length if bin_length else 0)
    if total > codes.GLB_MAX_BYTES:
        raise PrepError(f"the GLB would be {total / 2**30:.1f} GiB, over the 4 GiB GLB limit; "
                        "coarsen the tessellation or split the assembly", path=os.fspath(path))
    parts = [struct.pack("<III", codes.GLB_MAGIC, codes.GLB_VERSION, total),
             struct.pack("<II", len(json_bytes), codes.CHUNK_JSON), json_bytes]
    if bin_length:
        parts.append(struct.pack("<II", bin_length, codes.CHUNK_BIN))
        parts.extend(chunks)
    write_atomically(Path(path), parts, what="glTF")
    return dict(counts, json=len(json_bytes), total=total)


# --------------------------------------------------------------------------- document


_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}
_COMPONENTS = {np.dtype("<f4"): codes.FLOAT, np.dtype("<u2"): codes.UNSIGNED_SHORT,
               np.dtype("<u4"): codes.UNSIGNED_INT, np.dtype("<i1"): codes.BYTE,
               np.dtype("<i2"): codes.SHORT, np.dtype("<u1"): codes.UNSIGNED_BYTE}
# Attributes whose integer types need KHR_mesh_quantization (but TEXCOORD_0 as normalized
# UNSIGNED_BYTE / UNSIGNED_SHORT is core glTF).
_ATTRIBUTE_KINDS = ("POSITION", "NORMAL", "TANGENT", "TEXCOORD_0")
EXT_MESH_GPU_INSTANCING = codes.EXT_MESH_GPU_INSTANCING
DEVIATION = "_DEVIATION"  # application-specific attributes start with "_" (glTF 2.0, 3.7.2.1)
DEVIATION_UNMEASURED = -1.0  # _DEVIATION of a vertex none of whose triangles was measured


@dataclass(frozen=True, eq=False)
class MeshLayout:
    """Where one part's triangles went in the file: what a file beside the glTF (the
    inspection sidecar, `prep.report.inspect`) needs to address them.

    Attributes:
        mesh: the glTF mesh index of the part's full-resolution mesh.
        part: the part's index in `Scene.parts`.
        name: the mesh's name as written ("" where it has none).
        origin_mm: (3,) float64, mm, part frame: the offset subtracted from the positions
            before they are written in metres (POSITION = (p - origin_mm) * 0.001).
        triangles: (T,) int64 indices into `Part.triangles` in the written order: primitive
            0's triangles first, each primitive's in its index order (the vertex-cache
            order, not the part's), degenerate ones left out.
        position_step_mm: the grid the positions were rounded to, mm (`prep.gltf.quantize.Grid`),
            None where they are float32 metres as computed.
        position_unit_m: metres per POSITION unit as a reader dequantizes it: 1 for float32
            metres, the grid step in metres times 32767 (127) for normalized SHORT (BYTE)
            (the scale of the nodes placing the mesh).
        position_error_mm: the largest distance a vertex moved by being written (the
            quantization grid, or float32 rounding), mm; the part's deviation as written is
            at most its measured deviation plus this (`prep.gltf.quantize`).
    """

    def position_frame(self, p_mm: np.ndarray) -> np.ndarray:
        """(n, 3) float32: points `p_mm` (mm, part frame) in the frame the POSITION values
        are in (before any node transform), as the writer computes them."""
        p_mm = np.asarray(p_mm, dtype=np.float64)
        if self.position_unit_m == 1.0:
            return ((p_mm - self.origin_mm) * MM_TO_M).astype("<f4")
        return ((p_mm - self.origin_mm) / (self.position_unit_m / MM_TO_M)).astype("<f4")

    mesh: int
    part: int
    name: str
    origin_mm: np.ndarray
    triangles: np.ndarray
    position_step_mm: float | None = None
    position_unit_m: float = 1.0
    position_error_mm: float = 0.0


class _Builder:
    """Accumulates the glTF arrays and the binary buffer; every object it makes is used."""

    def __init__(self) -> None:
        self.accessors: list[dict] = []
        self.buffer_views: list[dict] = []
        self.materials: list[dict] = []
        self.meshes: list[dict] = []
        self.nodes: list[dict] = []
        self.chunks: list[bytes] = []
        self.length = 0
        self.counts = {"POSITION": 0, "NORMAL": 0, "TEXCOORD_0": 0, "TANGENT": 0, "indices": 0,
                       "images": 0}
        self.layout: list[MeshLayout] = []
        self.deviation = False  # write _DEVIATION (Scene.deviation_attribute)
        self.images: list[dict] = []
        self.textures: list[dict] = []
        self.samplers: list[dict] = []
        self.extensions: set[str] = set()
        self.mm_per_repeat = 100.0
        self._texture_index: dict[tuple, int] = {}
        self._image_index: dict[bytes, int] = {}
        self._png_cache: dict[tuple, bytes] = {}
        self._sampler_index: dict[tuple, int] = {}
        self._material_index: dict[tuple, int] = {}
        self._material_names: set[str] = set()
        self._mesh_of_part: dict[int, tuple[int | None, np.ndarray, float]] = {}
        self._lods_of_part: dict[int, tuple[list[int], list[float]]] = {}
        # Delivery (Scene.quantize / compress): integer attributes, meshopt-coded views.
        self.quantize = False
        self.compress = "none"
        self.compress_fallback = False
        self.uv_range = 1.0  # texture coordinates are written as uv / uv_range (quantize)
        # Per buffer view, what the meshopt codec needs: (byteStride, count, mode, vertices)
        # for vertex and index views, None for those it leaves alone (images, instances).
        self.view_codec: list[tuple[int, int, str, int] | None] = []
        self.view_data: list[tuple[bytes, str | None]] = []  # each view's bytes and kind
        self.view_filtered: list[tuple[str, bytes] | None] = []

    def add_view(self, data: np.ndarray | bytes, target: int | None, kind: str | None, *,
                 stride: int = 0, codec: tuple[int, int, str, int] | None = None,
                 filtered: tuple[str, bytes] | None = None) -> int:
        """A view of `data`; `codec` as `view_codec` holds it; `filtered`: (filter, the bytes
        the meshopt codec is to code instead, which that filter decodes to `data`)."""
        raw = data if isinstance(data, bytes) else data.tobytes()
        view = {"buffer": 0, "byteLength": len(raw)}
        if target is not None:  # image views have none: the spec forbids a target there
            view["target"] = target
        if stride:
            view["byteStride"] = stride
        self.view_codec.append(codec)
        self.view_data.append((raw, kind))
        self.view_filtered.append(filtered)
        if self.length:
            view["byteOffset"] = self.length
        self.buffer_views.append(view)
        self.chunks.append(raw)
        pad = -len(raw) % 4  # keeps every view, hence every accessor, 4-byte aligned
        if pad:
            self.chunks.append(bytes(pad))
        self.length += len(raw) + pad
        # _DEVIATION's count appears only where it is written: default outputs report as before.
        # kind None (instance transforms) is not counted: the report's ByteCounts has no
        # field for it, and would refuse a key it does not know.
        if kind is not None:
            self.counts[kind] = self.counts.get(kind, 0) + len(raw)
        return len(self.buffer_views) - 1

    def add_accessor(self, data: np.ndarray, target: int | None, kind: str | None, *,
                     vertices: int = 0, filtered: tuple[str, np.ndarray] | None = None, **fields) -> int:
        """An accessor over a new view of `data` ((n,) indices or (n, k) attributes);
        `vertices`: for indices, how many vertices they address (the index codec's bound).
        Vertex attributes whose element is not a multiple of 4 bytes (VEC3 of BYTE or
        SHORT) are padded to the next one, since glTF aligns every element to 4 bytes."""
        component = _COMPONENTS[data.dtype]
        width = data.shape[1] if data.ndim == 2 else 1
        stride = 0
        codec = None
        if target == codes.ARRAY_BUFFER:
            item = data.dtype.itemsize * width
            stride = item + (-item % 4)
            if stride != item:
                padded = np.zeros((len(data), stride), dtype=np.uint8)
                padded[:, :item] = np.ascontiguousarray(data).view(np.uint8).reshape(len(data), item)
                data = padded
            else:
                stride = 0  # tightly packed: glTF leaves byteStride out
            codec = (stride or item, len(data), "ATTRIBUTES", 0)
        elif target == codes.ELEMENT_ARRAY_BUFFER:
            codec = (data.dtype.itemsize, len(data), "TRIANGLES", vertices)
        if filtered is not None:
            assert stride == 0 and filtered[1].nbytes == data.nbytes, "a filter's words replace the data"
            filtered = (filtered[0], np.ascontiguousarray(filtered[1]).tobytes())
        accessor = {"bufferView": self.add_view(data, target, kind, stride=stride, codec=codec,
                                                filtered=filtered),
                    "componentType": component, "count": len(data), "type": _TYPES[width], **fields}
        core = component == codes.FLOAT or (
            kind == "TEXCOORD_0" and fields.get("normalized")
            and component in (codes.UNSIGNED_BYTE, codes.UNSIGNED_SHORT))
        if kind in _ATTRIBUTE_KINDS and not core:
            self.extensions.add(codes.KHR_MESH_QUANTIZATION)
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def material(self, rgba: tuple[float, float, float, float], preset=None,
                 double_sided: bool = False) -> int:
        """The glTF material for a CAD colour under a preset (None: plain, in the colour),
        double-sided for open surfaces."""
        from prep.materials.presets import PRESETS

        preset = preset or PRESETS["plain"]
        rgb = tuple(rgba[:3]) if preset.color is None else tuple(float(c) for c in preset.color)
        look = (preset, rgb + (rgba[3],), double_sided)
        index = self._material_index.get(look)
        if index is None:
            hexname = _hex_name(look[1])
            name = base = hexname if preset.name == "plain" else f"{preset.name} {hexname}"
            if double_sided:
                name = base = f"{base} two-sided"
            k = 1
            while name in self._material_names:  # colours closer than 1/255 share a hex
                k += 1
                name = f"{base}-{k}"
            self._material_names.add(name)
            self.materials.append(_material(self, preset, look[1], name))
            if double_sided:
                self.materials[-1]["doubleSided"] = True
            index = self._material_index[look] = len(self.materials) - 1
        return index

    def texture(self, png: bytes, sampler: tuple[int, int, int, int]) -> int:
        """Index of a texture of these PNG bytes with this sampler (magFilter, minFilter,
        wrapS, wrapT); equal ones are written once."""
        digest = hashlib.sha256(png).digest()
        key = (digest, sampler)
        index = self._texture_index.get(key)
        if index is None:
            image = self._image_index.get(digest)
            if image is None:
                self.images.append({"bufferView": self.add_view(png, None, "images"),
                                    "mimeType": "image/png"})
                image = self._image_index[digest] = len(self.images) - 1
            if sampler not in self._sampler_index:
                self._sampler_index[sampler] = len(self.samplers)
                self.samplers.append(dict(zip(("magFilter", "minFilter", "wrapS", "wrapT"), sampler)))
            self.textures.append({"sampler": self._sampler_index[sampler], "source": image})
            index = self._texture_index[key] = len(self.textures) - 1
        return index

    def mesh(self, scene: Scene, part_index: int) -> tuple[int | None, np.ndarray, float]:
        """(mesh index or None when the part has no triangles left, part origin in mm,
        metres per POSITION unit: the uniform scale every node placing the mesh carries)."""
        if part_index not in self._mesh_of_part:
            assert 0 <= part_index < len(scene.parts), f"node references part {part_index}"
            extras = scene.part_extras[part_index] if scene.part_extras else None
            levels = scene.part_lods[part_index] if scene.part_lods else ()
            two = bool(scene.double_sided[part_index]) if scene.double_sided else False
            part = scene.parts[part_index]
            mesh, origin, lods, written, grid = _add_mesh(self, part, scene.materials, extras,
                                                          tuple(p for p, _ in levels), two)
            scale = grid.scale_m if grid is not None else 1.0
            self._mesh_of_part[part_index] = (mesh, origin, scale)
            if mesh is not None:
                self.layout.append(MeshLayout(
                    mesh=mesh, part=part_index, name=part.name, origin_mm=origin, triangles=written,
                    position_step_mm=grid.step_mm, position_unit_m=grid.scale_m,
                    position_error_mm=grid.error_mm))
            self._lods_of_part[part_index] = (lods, [c for _, c in levels])
        return self._mesh_of_part[part_index]

    def attach(self, scene: Scene, part_index: int, node: dict) -> None:
        """Give `node` (already holding the part's mesh and transform) its coarser levels:
        one node per level, outside the scene tree with the same transform, named in
        MSFT_lod; MSFT_screencoverage in the node's extras says when each is drawn."""
        lods, coverage = self._lods_of_part.get(part_index, ([], []))
        if not lods:
            return
        ids = []
        for mesh in lods:
            lod_node = {k: v for k, v in node.items() if k in ("translation", "rotation", "scale")}
            lod_node["mesh"] = mesh
            if EXT_MESH_GPU_INSTANCING in node.get("extensions", {}):  # a level replaces every instance
                lod_node["extensions"] = {EXT_MESH_GPU_INSTANCING: node["extensions"][EXT_MESH_GPU_INSTANCING]}
            if "name" in node:
                lod_node["name"] = f"{node['name']} LOD{len(ids) + 1}"
            self.nodes.append(lod_node)
            ids.append(len(self.nodes) - 1)
        node.setdefault("extensions", {})[codes.MSFT_LOD] = {"ids": ids}
        # One threshold per level: level i (0 the full mesh) is drawn while the node covers
        # at least threshold[i] of the window; the last level is kept below that (0).
        thresholds = [_num(c) for c in coverage] + [0.0]
        for i in range(1, len(thresholds)):  # readers expect them strictly decreasing
            thresholds[i] = min(thresholds[i], thresholds[i - 1] * 0.999)
        node.setdefault("extras", {})["MSFT_screencoverage"] = thresholds
        self.extensions.add(codes.MSFT_LOD)


def _build(scene: Scene, extras: dict | None, layout: list | None = None) -> tuple[dict, list[bytes], dict]:
    """The glTF JSON document (buffer without uri), the binary chunks, the byte counts;
    `layout`, where given, extended by each full-resolution mesh's `MeshLayout`."""
    b = _Builder()
    b.mm_per_repeat = float(scene.mm_per_repeat)
    b.deviation = bool(scene.deviation_attribute)
    b.quantize = bool(scene.quantize)
    assert scene.compress in ("none", "meshopt"), scene.compress
    b.compress, b.compress_fallback = scene.compress, bool(scene.compress_fallback)
    if b.quantize:
        reach = max((float(np.abs(p.texcoord).max()) for p in scene.parts
                     if p.texcoord is not None and len(p.texcoord) and np.isfinite(p.texcoord).all()),
                    default=0.0)
        b.uv_range = quantize.texcoord_range(reach)
        # Texture coordinates are written as uv / uv_range: every tiling grows by as much.
        b.mm_per_repeat *= b.uv_range
    assert scene.up_axis in ("y", "z"), scene.up_axis
    up = _Z_UP_TO_Y_UP if scene.up_axis == "z" else None
    if scene.gpu_instancing_min > 0:
        collapse = {p: placed for p, placed in _leaf_placements(scene, up).items()
                    if len(placed) >= scene.gpu_instancing_min
                    and all(_is_trs(world) for _, world in placed)}
        roots = [_add_node_tree(b, scene, r, up, collapse) for r in scene.roots]
        roots = [r for r in roots if r is not None]
        for p, placed in collapse.items():
            for mirrored in (False, True):
                group = [x for x in placed if (np.linalg.det(x[1][:3, :3]) < 0) == mirrored]
                node = _add_instancing_node(b, scene, p, group, mirrored) if group else None
                if node is not None:
                    roots.append(node)
    else:
        roots = [_add_node_tree(b, scene, r, up) for r in scene.roots]

    asset: dict = {"generator": f"prep {__version__}", "version": "2.0"}
    merged = {**scene.extras, **(extras or {})}
    if merged:
        try:
            json.dumps(merged, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise PrepError(f"extras for the glTF asset are not JSON-serialisable: {e}") from None
        asset["extras"] = merged

    doc: dict = {"asset": asset, "scene": 0, "scenes": [{"nodes": roots} if roots else {}]}
    for key, values in (("nodes", b.nodes), ("meshes", b.meshes), ("materials", b.materials),
                        ("textures", b.textures), ("images", b.images), ("samplers", b.samplers),
                        ("accessors", b.accessors), ("bufferViews", b.buffer_views)):
        if values:
            doc[key] = values
    buffers = [{"byteLength": b.length}] if b.length else []
    if b.compress == "meshopt" and any(c is not None for c in b.view_codec):
        buffers = _compress(b)
    if b.extensions:
        # The materials' extensions are used, not required: each keeps a complete core
        # fallback.
        doc["extensionsUsed"] = sorted(b.extensions)
    # No fallback for these: a viewer that ignored instancing would draw one copy at the
    # node, one that ignored quantization would read integers as floats, and compressed
    # views without fallback data hold nothing it could read.
    required = [e for e in (EXT_MESH_GPU_INSTANCING, codes.KHR_MESH_QUANTIZATION) if e in b.extensions]
    if codes.EXT_MESHOPT_COMPRESSION in b.extensions and not b.compress_fallback:
        required.append(codes.EXT_MESHOPT_COMPRESSION)
    if required:
        doc["extensionsRequired"] = sorted(required)
    if buffers:
        doc["buffers"] = buffers
    if layout is not None:
        layout.extend(b.layout)
    return doc, b.chunks, b.counts


def _compress(b: _Builder) -> list[dict]:
    """Code every vertex and index view with meshoptimizer's codecs (EXT_meshopt_compression):
    lay the buffer out again and return the file's buffers. Buffer 0 (the GLB's binary chunk)
    holds the coded streams and the views the codec leaves alone (images, instance
    transforms); the coded views' own ranges point into the fallback: with
    `b.compress_fallback` the plain data, also in buffer 0, for viewers without the
    extension; without it, buffer 1, which holds no data (the extension's `fallback`).

    Vertex streams use the codec's version 0, the one the extension specifies. Positions on
    a float grid go through the EXPONENTIAL filter (`prep.gltf.quantize.exponent_words`);
    normals and tangents, already 8-bit integers, through none."""
    import almeshopt

    chunks: list[bytes] = []
    length = 0

    def put(raw: bytes) -> int:
        nonlocal length
        at = length
        chunks.append(raw)
        pad = -len(raw) % 4
        if pad:
            chunks.append(bytes(pad))
        length += len(raw) + pad
        return at

    counts = {k: 0 for k in b.counts}
    fallback_length = 0
    for view, codec, (raw, kind), filtered in zip(b.buffer_views, b.view_codec, b.view_data, b.view_filtered):
        if codec is None:
            at = put(raw)
            view.pop("byteOffset", None)
            if at:
                view["byteOffset"] = at
            if kind is not None:
                counts[kind] = counts.get(kind, 0) + len(raw)
            continue
        stride, count, mode, vertices = codec
        if mode == "ATTRIBUTES":
            words = raw if filtered is None else filtered[1]
            coded = almeshopt.encode_vertex_buffer(
                np.frombuffer(words, dtype=np.uint8).reshape(count, stride), version=0)
        else:
            idx = np.frombuffer(raw, dtype="<u2" if stride == 2 else "<u4").astype(np.uint32)
            coded = almeshopt.encode_index_buffer(idx, max(vertices, 1))
        ext = {"buffer": 0, "byteLength": len(coded), "byteStride": stride, "count": count, "mode": mode}
        if filtered is not None:
            ext["filter"] = filtered[0]
        at = put(coded)
        if at:
            ext["byteOffset"] = at
        view.setdefault("extensions", {})[codes.EXT_MESHOPT_COMPRESSION] = ext
        view.pop("byteOffset", None)
        if b.compress_fallback:
            at = put(raw)
            if at:
                view["byteOffset"] = at
        else:
            view["buffer"] = 1
            if fallback_length:
                view["byteOffset"] = fallback_length
            fallback_length += len(raw) + (-len(raw) % 4)
        if kind is not None:
            counts[kind] = counts.get(kind, 0) + len(coded) + (len(raw) if b.compress_fallback else 0)
    b.chunks, b.length, b.counts = chunks, length, counts
    b.extensions.add(codes.EXT_MESHOPT_COMPRESSION)
    buffers = [{"byteLength": length}]
    if fallback_length:
        buffers.append({"byteLength": fallback_length,
                        "extensions": {codes.EXT_MESHOPT_COMPRESSION: {"fallback": True}}})
    return buffers


def _json_bytes(doc: dict) -> bytes:
    text = json.dumps(doc, ensure_ascii=False, sort_keys=True, separators=(",", ":"),
                      allow_nan=False)
    # Lone surrogates (names decoded with surrogateescape) are not valid UTF-8.
    return text.encode("utf-8", errors="replace")


# CAD is Z-up, glTF Y-up: (x, y, z) -> (x, z, -y), a rotation of -90 degrees about X.
# Its entries are exactly 0 and +-1, so folding it into a root's matrix rounds nothing.
_Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


def _add_node_tree(b: _Builder, scene: Scene, root: int, up: np.ndarray | None = None,
                   collapse: dict | None = None) -> int | None:
    """Emit the subtree under scene node `root` in preorder; return its glTF index. `up`
    (4x4), where given, is applied to the root before its own matrix. Leaves placing a part
    in `collapse` (`_leaf_placements`' keys) are left out where the part has a mesh: its
    instancing node draws them; None where `root` itself was such a leaf."""
    # Iterative, so deep assemblies can't hit Python's recursion limit.
    out_root = None
    stack: list[tuple[int, int | None, tuple[int, ...]]] = [(root, None, ())]
    while stack:
        i, parent, ancestors = stack.pop()
        assert 0 <= i < len(scene.nodes), f"node index {i} out of range"
        assert i not in ancestors, f"node {i} is its own ancestor"
        node = scene.nodes[i]
        matrix = np.asarray(node.matrix, dtype=np.float64)
        assert matrix.shape == (4, 4), matrix.shape
        if parent is None and up is not None:
            matrix = up @ matrix
        what = f"node {i} ({node.name!r})" if node.name else f"node {i}"
        out: dict = {}
        if node.name:
            out["name"] = node.name
        mesh, origin, unit = (None, None, 1.0) if node.part is None else b.mesh(scene, node.part)
        if collapse and mesh is not None and not node.children and node.part in collapse:
            continue
        if mesh is not None and not node.children:
            out["mesh"] = mesh
            matrix = _placing(matrix, origin, unit)
        out.update(_trs(matrix, what))
        index = len(b.nodes)
        b.nodes.append(out)
        if mesh is not None and not node.children:
            b.attach(scene, node.part, out)
        if mesh is not None and node.children:
            carrier: dict = {"mesh": mesh}
            if scene.parts[node.part].name:
                carrier["name"] = scene.parts[node.part].name
            carrier.update(_trs(_placing(np.eye(4), origin, unit), what))
            out["children"] = [len(b.nodes)]
            b.nodes.append(carrier)
            b.attach(scene, node.part, carrier)
        if parent is None:
            out_root = index
        else:
            b.nodes[parent].setdefault("children", []).append(index)
        for child in reversed(node.children):
            stack.append((child, index, ancestors + (i,)))
    return out_root


def _placing(matrix: np.ndarray, origin_mm: np.ndarray, unit_m: float) -> np.ndarray:
    """The transform of a node that places a mesh whose POSITION values are `unit_m`
    metres each, relative to the part origin: matrix @ T(origin) @ S(unit_m); the scale is
    what dequantizes integer positions (KHR_mesh_quantization), 1 for float32 metres."""
    out = _times_translation(matrix, origin_mm)
    if unit_m != 1.0:
        out[:3, :3] = out[:3, :3] * unit_m
    return out


def _times_translation(matrix: np.ndarray, offset_mm: np.ndarray) -> np.ndarray:
    """matrix @ T(offset), written out so the result doesn't depend on the BLAS build."""
    out = matrix.copy()
    out[:, 3] = (matrix[:, 0] * offset_mm[0] + matrix[:, 1] * offset_mm[1]
                 + matrix[:, 2] * offset_mm[2] + matrix[:, 3])
    return out


def _times(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b of 4x4s, written out for the same reason as `_times_translation`."""
    return a[:, 0:1] * b[0:1, :] + a[:, 1:2] * b[1:2, :] + a[:, 2:3] * b[2:3, :] + a[:, 3:4] * b[3:4, :]


def _leaf_placements(scene: Scene, up: np.ndarray | None) -> dict[int, list[tuple[str, np.ndarray]]]:
    """Per part, in order of first placement: (name, world matrix mm) of every leaf (a node
    with a part and no children) placing it, in the writer's preorder, each path to a
    shared sub-assembly once; `up` as in `_add_node_tree`. The part origin is not in it."""
    out: dict[int, list[tuple[str, np.ndarray]]] = {}
    for root in scene.roots:
        stack: list[tuple[int, np.ndarray | None, tuple[int, ...]]] = [(root, None, ())]
        while stack:
            i, parent, ancestors = stack.pop()
            assert 0 <= i < len(scene.nodes), f"node index {i} out of range"
            assert i not in ancestors, f"node {i} is its own ancestor"
            node = scene.nodes[i]
            matrix = np.asarray(node.matrix, dtype=np.float64)
            assert matrix.shape == (4, 4), matrix.shape
            if parent is None:
                world = up @ matrix if up is not None else matrix  # as _add_node_tree turns it
            else:
                world = _times(parent, matrix)
            if node.part is not None and not node.children:
                out.setdefault(node.part, []).append((node.name, world))
            for child in reversed(node.children):
                stack.append((child, world, ancestors + (i,)))
    return out


def _is_trs(matrix_mm: np.ndarray) -> bool:
    """Whether `_trs` can write this matrix (a chain of T R S nodes can compose to a shear,
    which one instance's T R S cannot hold)."""
    try:
        _trs(matrix_mm, "")
    except PrepError:
        return False
    return True


def _add_instancing_node(b: _Builder, scene: Scene, part: int,
                         placed: list[tuple[str, np.ndarray]], mirrored: bool) -> int | None:
    """Append the root node that draws `part` at every (name, world mm) in `placed` through
    EXT_mesh_gpu_instancing (see the module docstring); its index, or None where the part
    has no mesh. `mirrored`: every world in `placed` mirrors (det < 0); the node then
    carries scale (1, -1, 1) and each instance the rest, a rotation."""
    mesh, origin, unit = b.mesh(scene, part)
    if mesh is None:
        return None
    worlds = [_placing(world, origin, unit) for _, world in placed]
    t_mm = np.array([w[:3, 3] for w in worlds])
    # As the part origin: float32 then holds the instances' offsets from a nearby point.
    centre = np.round((t_mm.min(axis=0) + t_mm.max(axis=0)) / 2) + 0.0
    t, q, s = [], [], []
    for w in worlds:
        rel = w.copy()
        rel[:3, 3] = w[:3, 3] - centre
        if mirrored:
            rel[1] = -rel[1]  # diag(1, -1, 1) @ rel: exact, and undone by the node's scale
        trs = _trs(rel, "")  # every world passed _is_trs
        t.append(trs.get("translation", (0.0, 0.0, 0.0)))
        q.append(trs.get("rotation", (0.0, 0.0, 0.0, 1.0)))
        s.append(trs.get("scale", (1.0, 1.0, 1.0)))
    attributes = {"TRANSLATION": b.add_accessor(np.array(t, dtype="<f4"), None, None),
                  "ROTATION": b.add_accessor(np.array(q, dtype="<f4"), None, None)}
    scale = np.array(s, dtype="<f4")
    if (scale != 1).any():
        attributes["SCALE"] = b.add_accessor(scale, None, None)
    node: dict = {"mesh": mesh, "extensions": {EXT_MESH_GPU_INSTANCING: {"attributes": attributes}},
                  "extras": {"prep": {"instance_names": [name for name, _ in placed]}}}
    if scene.parts[part].name:
        node["name"] = scene.parts[part].name
    frame = _times_translation(np.eye(4), centre)
    if mirrored:
        frame[1, 1] = -1.0
    node.update(_trs(frame, "the instancing node"))
    b.nodes.append(node)
    index = len(b.nodes) - 1  # before attach, which appends the levels' nodes after it
    b.attach(scene, part, node)
    b.extensions.add(EXT_MESH_GPU_INSTANCING)
    return index


def _trs(matrix_mm: np.ndarray, what: str) -> dict:
    """glTF translation (m) / rotation / scale of a 4x4 mm matrix; defaults are left out."""
    m = matrix_mm
    if not np.isfinite(m).all():
        raise PrepError(f"{what} has a non-finite transform")
    if not (m[3, :3] == 0).all() or m[3, 3] != 1:
        raise PrepError(f"{what} has a projective transform (last row {m[3].tolist()}), "
                        "which glTF cannot store")
    a = m[:3, :3]
    scale = np.sqrt((a * a).sum(axis=0))  # column norms: a = R @ diag(scale)
    if not (scale > 1e-12).all():
        raise PrepError(f"{what} has a singular transform (scale {scale.tolist()})")
    r = a / scale
    det = (r[0, 0] * (r[1, 1] * r[2, 2] - r[1, 2] * r[2, 1])
           - r[0, 1] * (r[1, 0] * r[2, 2] - r[1, 2] * r[2, 0])
           + r[0, 2] * (r[1, 0] * r[2, 1] - r[1, 1] * r[2, 0]))
    if det < 0:
        # A mirror: move it into the scale of the axis whose flip keeps the rotation closest
        # to identity, so diag(1, -1, 1) becomes scale (1, -1, 1) rather than a half turn.
        k = int(np.argmin(np.diag(r)))
        r[:, k] = -r[:, k]
        scale[k] = -scale[k]
    off = np.abs(r.T @ r - np.eye(3)).max()
    if off > _ORTHONORMAL_TOL:
        raise PrepError(f"{what} has a sheared transform (off orthonormal by {off:.2g}), "
                        "which glTF cannot store")
    out: dict = {}
    t = m[:3, 3] * MM_TO_M
    if (t != 0).any():
        out["translation"] = [float(v) + 0.0 for v in t]  # + 0.0 turns -0.0 into 0.0
    q = _quaternion_xyzw(r)
    if np.abs(q - (0.0, 0.0, 0.0, 1.0)).max() > 1e-15:
        out["rotation"] = [float(v) + 0.0 for v in q]
    scale = np.where(np.abs(np.abs(scale) - 1) < 1e-12, np.sign(scale), scale)
    if (scale != 1).any():
        out["scale"] = [float(v) for v in scale]
    return out


def _quaternion_xyzw(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w, w >= 0) of a (nearly) orthonormal, det +1 matrix.

    Shepperd's method: divide by the largest of the four candidates for stability. Being
    elementwise arithmetic, the result is the same bits on every platform.
    """
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    q = np.array(q, dtype=np.float64)
    q /= math.sqrt(float((q * q).sum()))  # also snaps a slightly non-orthonormal r
    return -q if q[3] < 0 else q


# --------------------------------------------------------------------------- meshes


def _add_mesh(b: _Builder, part: Part, materials: tuple = (), extras: dict | None = None,
              lods: tuple = (), double_sided: bool = False
              ) -> tuple[int | None, np.ndarray, list[int], np.ndarray, "quantize.Grid | None"]:
    """Add the mesh of `part` and one mesh per level in `lods` (Parts over the same
    vertices, `prep.mesh.lod`); return (mesh index or None, origin mm, the levels' mesh
    indices, the written triangles as `MeshLayout.triangles` holds them, the positions'
    `prep.gltf.quantize.Grid` or None without a mesh). A level's primitives reuse the full
    mesh's vertex accessors: it adds only an index buffer. Triangles and vertices go in
    the GPU's order (the module docstring's "vertex order"). With `b.quantize`, attributes
    are integers (the module docstring's "quantization") and `extras["prep"]`'s deviation
    is raised by what the positions' grid moved the vertices."""
    tris = np.asarray(part.triangles, dtype=np.int64)
    tri_face = np.asarray(part.triangle_face)
    n_vertices = len(part.positions)
    if len(tris):
        assert tris.min() >= 0 and tris.max() < n_vertices, f"part {part.name!r}: bad index"
        assert tri_face.min() >= 0 and tri_face.max() < part.n_faces, \
            f"part {part.name!r}: bad triangle_face"
    # Degenerate index triples render nothing and make the validator note them.
    keep = _nondegenerate(tris)
    tris, tri_face = tris[keep], tri_face[keep]
    if not len(tris):
        return None, np.zeros(3), [], np.zeros(0, dtype=np.int64), None  # a mesh needs >= 1 primitive

    positions = np.asarray(part.positions, dtype=np.float64)
    # Boolean masks instead of np.unique: O(n) rather than a sort, which dominated on
    # million-triangle parts.
    in_use = np.zeros(n_vertices, dtype=bool)
    in_use[tris.reshape(-1)] = True
    used_all = positions[in_use]
    if not np.isfinite(used_all).all():
        raise PrepError(f"part {part.name!r} has non-finite vertex positions")
    lo, hi = used_all.min(axis=0), used_all.max(axis=0)
    # Rounded so that the origin, hence the float32 data, doesn't wobble with the last bits.
    origin = np.round((lo + hi) / 2) + 0.0
    grid = _position_grid(b, used_all, origin, extras)
    if grid.step_mm is not None and extras and isinstance(extras.get("prep"), dict):
        # The deviation of the file as written (see prep.gltf.quantize for why a sum bounds it).
        prep_extras = dict(extras["prep"])
        prep_extras["position_quantization_mm"] = grid.error_mm
        if isinstance(prep_extras.get("max_deviation_mm"), (int, float)):
            prep_extras["max_deviation_mm"] = float(prep_extras["max_deviation_mm"]) + grid.error_mm
        extras = dict(extras, prep=prep_extras)
    grid_row = np.full(n_vertices, -1, dtype=np.int64)  # part vertex -> row of grid.values
    grid_row[in_use] = np.arange(int(in_use.sum()))

    keys, face_group = primitive_keys(part)
    group = face_group[tri_face]
    present, first = np.unique(group, return_index=True)
    appearance = present[np.argsort(first, kind="stable")]  # primitives in order of first use
    rank = np.zeros(len(keys), dtype=np.uint16 if len(keys) <= 65535 else np.int64)
    rank[appearance] = np.arange(len(appearance))
    by_rank = rank[group]
    order = np.argsort(by_rank, kind="stable")  # radix sort on uint16; keeps triangle order
    bounds = np.searchsorted(by_rank[order], np.arange(len(appearance) + 1))
    remap = np.empty(n_vertices, dtype=np.int64)
    primitives = []
    # group -> (primitive, its part vertices sorted, their primitive-local numbers)
    by_group: dict[int, tuple[dict, np.ndarray, np.ndarray]] = {}
    written = np.flatnonzero(keep)[order]  # part triangle of each written one, in file order
    for r, g in enumerate(appearance):
        rows = slice(bounds[r], bounds[r + 1])
        sub = tris[order[rows]]
        in_use[:] = False
        in_use[sub.reshape(-1)] = True
        used = np.flatnonzero(in_use)
        remap[used] = np.arange(len(used))
        local = remap[sub]
        cache = _vertex_cache_order(local, len(used))
        written[rows] = written[rows][cache]  # MeshLayout and _DEVIATION follow the new order
        local = local[cache]
        fetch = _first_use_numbers(local, len(used))
        local = fetch[local]
        vertices = np.empty_like(used)  # part vertex of each primitive vertex, first use first
        vertices[fetch] = used
        p_mm = positions[vertices]
        pos = grid.values[grid_row[vertices]]
        nrm = _unit_normals(np.asarray(part.normals)[vertices], p_mm, local)
        idx = local.astype("<u2" if len(used) <= UINT16_MAX_VERTICES else "<u4").reshape(-1)
        rgba = tuple(_f32_float(v) for v in keys[g][:4])
        preset = None if keys[g][4] < 0 else materials[int(keys[g][4])]
        # What the primitive's material samples decides which attributes it gets; a part
        # without materials writes what it carries.
        want = preset.needs if preset is not None else None
        if pos.dtype.kind == "i":  # normalized; min / max in the stored integers (the spec's)
            pos_fields = {"normalized": True, "min": [int(v) for v in pos.min(axis=0)],
                          "max": [int(v) for v in pos.max(axis=0)]}
        else:
            pos_fields = {"min": [float(v) for v in pos.min(axis=0)], "max": [float(v) for v in pos.max(axis=0)]}
        attributes = {
            "POSITION": b.add_accessor(pos, codes.ARRAY_BUFFER, "POSITION", **pos_fields,
                                       filtered=None if grid.exponent_words is None else
                                       ("EXPONENTIAL", grid.exponent_words[grid_row[vertices]])),
            "NORMAL": (b.add_accessor(quantize.unit_snorm8(nrm), codes.ARRAY_BUFFER, "NORMAL", normalized=True)
                       if b.quantize else b.add_accessor(nrm, codes.ARRAY_BUFFER, "NORMAL")),
        }
        if part.texcoord is not None and (want is None or want.texcoord):
            uv = np.asarray(part.texcoord, dtype=np.float64)[vertices]
            if not np.isfinite(uv).all():
                raise PrepError(f"part {part.name!r} has non-finite texture coordinates")
            if b.quantize:
                attributes["TEXCOORD_0"] = b.add_accessor(quantize.texcoords(uv, b.uv_range), codes.ARRAY_BUFFER,
                                                          "TEXCOORD_0", normalized=True)
            else:
                attributes["TEXCOORD_0"] = b.add_accessor(uv.astype("<f4"), codes.ARRAY_BUFFER, "TEXCOORD_0")
        if part.tangent is not None and (want is None or want.tangent):
            tan = _tangents(np.asarray(part.tangent)[vertices], nrm)
            if b.quantize:  # xyz unit, w exactly +-1: both hold in normalized BYTE
                attributes["TANGENT"] = b.add_accessor(
                    np.column_stack([quantize.unit_snorm8(tan[:, :3]), quantize.snorm8(tan[:, 3:])]),
                    codes.ARRAY_BUFFER, "TANGENT", normalized=True)
            else:
                attributes["TANGENT"] = b.add_accessor(tan, codes.ARRAY_BUFFER, "TANGENT")
        if b.deviation and part.triangle_deviation is not None:
            dev = np.asarray(part.triangle_deviation)[written[rows]]
            attributes[DEVIATION] = b.add_accessor(_vertex_deviation(dev, local, len(used)),
                                                   codes.ARRAY_BUFFER, DEVIATION)
        primitives.append({
            "attributes": attributes,
            "indices": b.add_accessor(idx, codes.ELEMENT_ARRAY_BUFFER, "indices", vertices=len(used)),
            "material": b.material(rgba, preset, double_sided),
        })
        by_group[int(g)] = (primitives[-1], used, fetch)
    mesh: dict = {"primitives": primitives}
    if part.name:
        mesh["name"] = part.name
    if extras:
        mesh["extras"] = extras
    b.meshes.append(mesh)
    lod_meshes = []
    for k, level in enumerate(lods, start=1):
        lod_tris = np.asarray(level.triangles, dtype=np.int64)
        ok = _nondegenerate(lod_tris)
        lod_tris = lod_tris[ok]
        lod_group = face_group[np.asarray(level.triangle_face)[ok]]
        lod_prims = []
        for g in appearance:  # the full mesh's primitive order
            sub = lod_tris[lod_group == g]
            if not len(sub):
                continue
            prim, used, fetch = by_group[int(g)]
            at = np.searchsorted(used, sub)  # a level only uses its group's vertices
            assert (used[at] == sub).all(), "a level uses a vertex its group does not"
            local = fetch[at]
            # The vertices stay in the full mesh's order (they are shared); only the level's
            # own triangles are ordered for the cache.
            local = local[_vertex_cache_order(local, len(used))]
            idx = local.astype("<u2" if len(used) <= UINT16_MAX_VERTICES else "<u4").reshape(-1)
            # _DEVIATION tells of the full mesh's triangles, not of the level's: left out.
            shared = {k: v for k, v in prim["attributes"].items() if k != DEVIATION}
            lod_prims.append({"attributes": shared, "material": prim["material"],
                              "indices": b.add_accessor(idx, codes.ELEMENT_ARRAY_BUFFER, "indices",
                                                        vertices=len(used))})
        lod_mesh: dict = {"primitives": lod_prims}
        if part.name:
            lod_mesh["name"] = f"{part.name} LOD{k}"
        b.meshes.append(lod_mesh)
        lod_meshes.append(len(b.meshes) - 1)
    return len(b.meshes) - 1 - len(lod_meshes), origin, lod_meshes, written, grid


def _position_grid(b: _Builder, used: np.ndarray, origin: np.ndarray,
                   extras: dict | None) -> "quantize.Grid":
    """How the part's used vertices (`used` (n, 3) mm, part order) are written: on the
    integer grid that its deviation budget (`extras["prep"]`: tolerance_mm -
    max_deviation_mm) allows where `b.quantize`, else float32 metres."""
    prep_extras = (extras or {}).get("prep") if isinstance(extras, dict) else None
    budget = 0.0
    if b.quantize and isinstance(prep_extras, dict):
        tol, dev = prep_extras.get("tolerance_mm"), prep_extras.get("max_deviation_mm")
        if isinstance(tol, (int, float)) and isinstance(dev, (int, float)) and math.isfinite(tol):
            budget = float(tol) - float(dev)
    if budget > 0:
        # Compressed, the coarsest step the budget allows codes in the fewest bytes;
        # uncompressed, the bytes are the type's whatever the step, so the finest is free.
        return quantize.position_grid(used, origin, budget, coarse=b.compress != "none")
    return quantize.float_positions(used, origin)


def primitive_keys(part: Part) -> tuple[np.ndarray, np.ndarray]:
    """What splits a part into primitives: (keys (k, 5) float32, the distinct (RGBA, material
    index or -1) of its faces, sorted; face_group (n_faces,) int64 index into keys).
    Resolved per B-rep face (few) rather than per triangle; `prep.mesh.lod` groups by it too."""
    face_mat = (np.full(part.n_faces, -1.0, dtype=np.float32) if part.face_material is None
                else np.asarray(part.face_material, dtype=np.float32))
    keys, face_group = np.unique(np.column_stack([_face_colors(part), face_mat]), axis=0,
                                 return_inverse=True)
    return keys, face_group.reshape(-1)


def _vertex_deviation(triangle_mm: np.ndarray, local: np.ndarray, n: int) -> np.ndarray:
    """(n,) float32 mm, _DEVIATION: per vertex of a primitive the largest deviation of its
    triangles there (`local` (k, 3) its triangles, `triangle_mm` (k,) theirs, NaN where not
    measured); DEVIATION_UNMEASURED where none of a vertex's triangles was measured. No NaN:
    glTF accessors must hold finite floats (the validator's ACCESSOR_INVALID_FLOAT)."""
    d = np.where(np.isnan(triangle_mm), -np.inf, np.asarray(triangle_mm, dtype=np.float64))
    out = np.full(n, -np.inf)
    for c in range(3):
        np.maximum.at(out, local[:, c], d)
    out[out == -np.inf] = DEVIATION_UNMEASURED
    return out.astype("<f4")


def _nondegenerate(tris: np.ndarray) -> np.ndarray:
    """(m,) bool: triangles with three distinct indices (the others render nothing, and the
    validator notes them)."""
    return (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])


def _vertex_cache_order(local: np.ndarray, n: int) -> np.ndarray:
    """(k,) int64 permutation of `local`'s (k, 3) triangles (indices < `n`) into the order
    meshoptimizer's vertex-cache optimiser gives (`optimize_vertex_cache`, tuned for a
    16-entry cache); each triangle keeps its corners, so its winding, as they were."""
    import almeshopt

    if not len(local):
        return np.zeros(0, dtype=np.int64)
    out = almeshopt.optimize_vertex_cache(np.ascontiguousarray(local.reshape(-1), dtype=np.uint32), n)
    out = out.reshape(-1, 3).astype(np.int64)
    # The optimiser returns triangles, not their permutation, which MeshLayout and
    # _DEVIATION need: pair equal triples through one stable sort of each side, so that
    # copies of one triangle keep their relative order and the result is reproducible.
    perm = np.empty(len(local), dtype=np.int64)
    perm[_triple_order(out, n)] = _triple_order(local, n)
    # meshoptimizer copies each triangle's corners as they are; were that to change, the
    # writer must not pass off a rotated triangle as the part's.
    assert (local[perm] == out).all(), "the vertex-cache optimiser changed the triangles"
    return perm


def _triple_order(tris: np.ndarray, n: int) -> np.ndarray:
    """Stable argsort of (k, 3) int64 triples (values < `n`) by (first, second, third)."""
    if n < 2**21:  # n**3 < 2**63: one int64 key, about twice as fast as lexsort
        return np.argsort((tris[:, 0] * n + tris[:, 1]) * n + tris[:, 2], kind="stable")
    return np.lexsort((tris[:, 2], tris[:, 1], tris[:, 0]))


def _first_use_numbers(local: np.ndarray, n: int) -> np.ndarray:
    """(n,) int64: the new number of each of the `n` vertices, in the order `local`'s (k, 3)
    triangles first use them (meshoptimizer's vertex-fetch remap); each must be used."""
    import almeshopt

    fetch, unique = almeshopt.optimize_vertex_fetch_remap(
        np.ascontiguousarray(local.reshape(-1), dtype=np.uint32), n)
    assert unique == n, f"{n - unique} of a primitive's vertices are unused"
    return fetch.astype(np.int64)


def _face_colors(part: Part) -> np.ndarray:
    """(n_faces, 4) float32 RGBA per face: its own colour, else the part's, else grey."""
    fallback = np.array(NEUTRAL_GREY, dtype=np.float32)
    if part.color is not None:
        c = np.asarray(part.color, dtype=np.float32).reshape(4)
        if np.isfinite(c).all():
            fallback = c
    colors = np.array(part.face_colors, dtype=np.float32)
    colors[~np.isfinite(colors).all(axis=1)] = fallback
    # glTF bounds the factor to [0, 1]; + 0 makes -0.0 and 0.0 one colour.
    return np.clip(colors, 0, 1) + np.float32(0)


def _unit_normals(normals: np.ndarray, p_mm: np.ndarray, local: np.ndarray) -> np.ndarray:
    """float32 unit normals; zero / non-finite ones become the geometric normal."""
    n = np.asarray(normals, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        length = np.sqrt((n * n).sum(axis=1))
    bad = ~(np.isfinite(length) & (length > 1e-12))
    if bad.any():
        # Area-weighted sum of the normals of this primitive's triangles at each vertex.
        a, b, c = p_mm[local[:, 0]], p_mm[local[:, 1]], p_mm[local[:, 2]]
        face_normal = np.cross(b - a, c - a)
        corners = local.reshape(-1)
        acc = np.stack([np.bincount(corners, np.repeat(face_normal[:, c], 3), len(n))
                        for c in range(3)], axis=1)
        n = n.copy()
        n[bad] = acc[bad]
        length = np.sqrt((n * n).sum(axis=1))
        still = bad & ~(length > 1e-300)  # only zero-area triangles around it: any unit will do
        n[still] = (0.0, 0.0, 1.0)
        length[still] = 1.0
    return (n / length[:, None]).astype("<f4")


def _tangents(tangent: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """float32 glTF tangents against the normals as written: xyz made orthogonal to `nrm`
    and unit again (float32 rounding, and normals _unit_normals replaced), w exactly +1 or
    -1. Where nothing is left after projection, any unit vector perpendicular to the
    normal (the validator requires unit length and orthogonality)."""
    t = np.asarray(tangent, dtype=np.float64)
    n = np.asarray(nrm, dtype=np.float64)
    xyz = t[:, :3] - np.einsum("ij,ij->i", t[:, :3], n)[:, None] * n
    length = np.linalg.norm(xyz, axis=1)
    bad = ~(np.isfinite(length) & (length > 1e-6))
    if bad.any():
        other = np.where(np.abs(n[bad, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        xyz[bad] = np.cross(n[bad], other)
        length[bad] = np.linalg.norm(xyz[bad], axis=1)
    w = np.where(np.nan_to_num(t[:, 3], nan=1.0) < 0, -1.0, 1.0)
    return np.column_stack([xyz / length[:, None], w]).astype("<f4")


def _f32_float(v: np.float32) -> float:
    """The shortest decimal that reads back as this float32, as a Python float."""
    return float(str(np.float32(v)))


def _hex_name(rgba: tuple[float, float, float, float]) -> str:
    from prep.materials.presets import srgb_encode

    def srgb8(c: float) -> int:
        return int(round(255 * srgb_encode(c)))

    name = "#" + "".join(f"{srgb8(c):02x}" for c in rgba[:3])
    return name + f"{int(round(255 * rgba[3])):02x}" if rgba[3] < 1 else name


# Samplers as (magFilter, minFilter, wrapS, wrapT). Lookups indexed by dot products must not
# wrap around at 0 and 1; surface detail tiles.
_LOOKUP = (codes.LINEAR, codes.LINEAR, codes.CLAMP_TO_EDGE, codes.CLAMP_TO_EDGE)
_TILED = (codes.LINEAR, codes.LINEAR_MIPMAP_LINEAR, codes.REPEAT, codes.REPEAT)
# Flakes are single texels: magnified they stay crisp sparkles, not blurred blobs.
_FLAKES = (codes.NEAREST, codes.LINEAR_MIPMAP_LINEAR, codes.REPEAT, codes.REPEAT)
_FLAKE_TEXELS = 128
_PEEL_TEXELS = 128
# The cloth model's normal maps per pattern (texels per side): 8 pebbles or 8 threads a tile.
_CLOTH_TEXELS = {"leather": 256, "weave": 128}
_LUT_TEXELS = 64


def _num(v: float) -> float:
    """Six significant digits: derived factors need no more, and the JSON stays readable."""
    return float(f"{float(v):.6g}") + 0.0


def _rgb(values) -> list[float]:
    return [_num(v) for v in values]


def _png(b: _Builder, kind: str, *args) -> bytes:
    """The PNG of one of prep's procedural textures (`prep.materials.textures`), made once per file."""
    from prep.materials import textures

    key = (kind,) + args
    if key not in b._png_cache:
        if kind == "ndf":
            size, sigma_t, sigma_b, angle = args
            texel, _ = textures.ndf_gaussian(size, sigma_t, sigma_b, angle)
            png = textures.encode_png(texel, bits=16)
        elif kind == "ndf_file":
            with open(args[0], "rb") as fh:
                png = fh.read()
        elif kind == "lut":
            png = textures.encode_png(textures.linear_to_srgb8(textures.paint_lut(args[0], _LUT_TEXELS)))
        elif kind == "cloth":
            pattern, = args
            made = (textures.leather_grain_normals(_CLOTH_TEXELS[pattern]) if pattern == "leather"
                    else textures.weave_normals(_CLOTH_TEXELS[pattern]))
            png = textures.encode_png(textures.normals_to_rgb8(made))
        elif kind == "flakes":
            coverage, spread = args
            png = textures.encode_png(textures.normals_to_rgb8(
                textures.flake_normals(_FLAKE_TEXELS, coverage, spread)))
        else:
            png = textures.encode_png(textures.normals_to_rgb8(
                textures.orange_peel_normals(_PEEL_TEXELS, args[0])))
        b._png_cache[key] = png
    return b._png_cache[key]


def _ndf_scale(preset, png: bytes) -> float:
    """D = scale * texel with D integrating to 1 over the unit disk of (H.T, H.B).

    From the PNG's own texels, generated or painted alike: the 16-bit values written, not
    the floats they were quantised from, are what a renderer multiplies."""
    from prep.materials.textures import decode_png

    texel = decode_png(png)
    if texel.ndim == 3:
        texel = texel[..., :3].mean(axis=-1)
    n_rows, n_cols = texel.shape
    y, x = np.meshgrid((np.arange(n_rows) + 0.5) * 2 / n_rows - 1,
                       (np.arange(n_cols) + 0.5) * 2 / n_cols - 1, indexing="ij")
    integral = float((texel * (x * x + y * y < 1)).sum() * (2 / n_rows) * (2 / n_cols))
    if not integral > 0:
        raise PrepError(f"the NDF texture {preset.ndf_texture} is black inside the unit disk",
                        path=preset.ndf_texture)
    return 1.0 / integral


def _material(b: _Builder, preset, rgba: tuple[float, float, float, float], name: str) -> dict:
    """The glTF material of `preset` in colour `rgba` (linear): the core PBR fallback, the
    KHR extensions the preset uses, and `PREP_materials_shading` for prep's renderer
    (prep/schema/PREP_materials_shading.md)."""
    from prep.materials.presets import anisotropy_of

    pbr: dict = {"baseColorFactor": _rgb(rgba), "metallicFactor": _num(preset.metallic),
                 "roughnessFactor": _num(preset.roughness)}
    ext: dict = {}
    material: dict = {"name": name, "pbrMetallicRoughness": pbr}
    if preset.model == "ndf":
        roughness, strength, rotation = anisotropy_of(preset)
        pbr["roughnessFactor"] = _num(roughness)
        ext[codes.KHR_MATERIALS_ANISOTROPY] = {"anisotropyStrength": _num(strength),
                                               "anisotropyRotation": _num(rotation)}
        if preset.ndf_texture is None:
            png = _png(b, "ndf", preset.ndf_size, preset.ndf_sigma_t, preset.ndf_sigma_b,
                       preset.ndf_angle_deg)
        else:
            png = _png(b, "ndf_file", preset.ndf_texture)
        color = np.asarray(rgba[:3])
        ndf = {"texture": {"index": b.texture(png, _LOOKUP)}, "scale": _num(_ndf_scale(preset, png)),
               "f0": _rgb(preset.f0 if preset.f0 is not None else color),
               "ambient": _rgb(color * preset.ambient), "diffuse": _rgb(color * preset.diffuse),
               "specular": _rgb([preset.specular] * 3)}
        if preset.ndf_texture is None:
            ndf.update(sigmaT=_num(preset.ndf_sigma_t), sigmaB=_num(preset.ndf_sigma_b))
        ext[codes.PREP_MATERIALS_SHADING] = {"model": "ndf", "ndf": ndf}
    elif preset.model == "paint":
        peel_tiling = b.mm_per_repeat / preset.orange_peel_mm
        flake_tiling = b.mm_per_repeat / (preset.flake_size_mm * _FLAKE_TEXELS)
        peel = b.texture(_png(b, "peel", preset.orange_peel_deg), _TILED)
        flakes = b.texture(_png(b, "flakes", preset.flake_coverage, preset.flake_spread_deg), _FLAKES)
        lut = b.texture(_png(b, "lut", tuple(rgba[:3])), _LOOKUP)
        ext[codes.KHR_MATERIALS_CLEARCOAT] = {
            "clearcoatFactor": _num(preset.clearcoat),
            "clearcoatRoughnessFactor": _num(preset.clearcoat_roughness),
            "clearcoatNormalTexture": {"index": peel, "texCoord": 0, "extensions": {
                codes.KHR_TEXTURE_TRANSFORM: {"scale": [_num(peel_tiling)] * 2}}},
        }
        b.extensions.add(codes.KHR_TEXTURE_TRANSFORM)
        ior = preset.ior if preset.ior is not None else codes.IOR_DEFAULT
        ext[codes.PREP_MATERIALS_SHADING] = {"model": "paint", "paint": {
            "baseColorLUT": {"index": lut},
            "specularColor": _rgb([1.0] * 3), "specularExponent": _num(preset.specular_exponent),
            "flakeNormalTexture": {"index": flakes, "texCoord": 0},
            "flakeTiling": _num(flake_tiling), "flakeSize_mm": _num(preset.flake_size_mm),
            "flakeCoverage": _num(preset.flake_coverage), "flakeColor": _rgb([0.8] * 3),
            "flakeExponent": _num(preset.flake_exponent),
            "flakeFadeStart_m": _num(preset.flake_fade_start_m),
            "flakeFadeEnd_m": _num(preset.flake_fade_end_m),
            "clearcoatF0": _num(((ior - 1) / (ior + 1)) ** 2),
            "orangePeelTexture": {"index": peel, "texCoord": 0},
            "orangePeelTiling": _num(peel_tiling),
            "environmentScale": _num(preset.environment_scale),
        }}
    elif preset.model == "cloth":
        _cloth(b, preset, rgba, material, pbr, ext)
    elif preset.clearcoat > 0:
        ext[codes.KHR_MATERIALS_CLEARCOAT] = {
            "clearcoatFactor": _num(preset.clearcoat),
            "clearcoatRoughnessFactor": _num(preset.clearcoat_roughness)}
    if preset.transmission > 0:
        ext[codes.KHR_MATERIALS_TRANSMISSION] = {"transmissionFactor": _num(preset.transmission)}
    if preset.ior is not None and preset.ior != codes.IOR_DEFAULT:  # glTF's value without it
        ext[codes.KHR_MATERIALS_IOR] = {"ior": _num(preset.ior)}
    _emission(preset, material, ext)
    if rgba[3] < 1:
        material["alphaMode"] = "BLEND"
    if ext:
        material["extensions"] = ext
        b.extensions.update(ext)
    return material


def _cloth(b: _Builder, preset, rgba, material: dict, pbr: dict, ext: dict) -> None:
    """Leather and fabric (model "cloth"): all glTF's own, a dielectric (metallicFactor 0)
    with the generated grain / weave as normalTexture, tiled by KHR_texture_transform's scale
    at the scene's texel density (one tile per `cloth_tile_mm` of surface: `mm_per_repeat`
    mm per TEXCOORD_0 unit, times the quantized texcoords' range), KHR_materials_sheen where
    the sheen colour is not black, and a PREP_materials_shading block that names the model
    for prep's renderer (which reads the rest from the core and KHR data)."""
    pbr["metallicFactor"] = 0.0
    tiling = b.mm_per_repeat / preset.cloth_tile_mm
    normal = b.texture(_png(b, "cloth", preset.cloth_pattern), _TILED)
    material["normalTexture"] = {"index": normal, "texCoord": 0, "scale": _num(preset.cloth_normal_scale),
                                 "extensions": {codes.KHR_TEXTURE_TRANSFORM: {"scale": [_num(tiling)] * 2}}}
    b.extensions.add(codes.KHR_TEXTURE_TRANSFORM)
    sheen = tuple(rgba[:3]) if preset.sheen_color is None else tuple(preset.sheen_color)
    if max(sheen) > 0:
        ext[codes.KHR_MATERIALS_SHEEN] = {"sheenColorFactor": _rgb(sheen),
                                          "sheenRoughnessFactor": _num(preset.sheen_roughness)}
    ext[codes.PREP_MATERIALS_SHADING] = {"model": "cloth", "cloth": {"tileSize_mm": _num(preset.cloth_tile_mm)}}


def _emission(preset, material: dict, ext: dict) -> None:
    """An emissive preset's emission (`Preset.emissive` times `emissive_strength`), as glTF
    wants it: emissiveFactor in [0, 1] (the emitted colour scaled so that its largest channel
    is at most 1) and the rest of the intensity as KHR_materials_emissive_strength's
    emissiveStrength, written only where it is not 1. Nothing for a preset without emission."""
    if preset.emissive is None:
        return
    total = np.clip(np.asarray(preset.emissive, dtype=np.float64), 0.0, None) * max(float(preset.emissive_strength), 0.0)
    peak = float(total.max())
    if not peak > 0.0:
        return
    strength = max(peak, 1.0)
    material["emissiveFactor"] = _rgb(total / strength)
    if strength != 1.0:
        ext[codes.KHR_MATERIALS_EMISSIVE_STRENGTH] = {"emissiveStrength": _num(strength)}


# --------------------------------------------------------------------------- files


def write_gltf(scene: Scene, path: str | os.PathLike, *, extras: dict | None = None,
               layout: list | None = None) -> dict:
    """Write `scene` as `path` (.gltf JSON) plus `path` with suffix .bin beside it; return
    byte counts as `write_glb` does ("total" is both files together; `layout` as there).

    The two replace the old pair together or not at all (`write_set_atomically`): both
    are written to temp files first, so a failed write (a full disk) leaves the last
    run's .gltf with its own .bin; the .bin is renamed first, the .gltf last.
    """
    from urllib.parse import quote

    path = Path(path)
    doc, chunks, counts = _build(scene, extras, layout)
    bin_path = path.with_suffix(".bin")
    files = []
    if chunks:
        doc["buffers"][0]["uri"] = quote(bin_path.name)  # a URI: spaces and % escaped
        files.append((bin_path, chunks))
    json_bytes = _json_bytes(doc)
    files.append((path, [json_bytes]))
    write_set_atomically(files, what="glTF")
    return dict(counts, json=len(json_bytes), total=len(json_bytes) + sum(len(c) for c in chunks))


def write_scene(scene: Scene, path: str | os.PathLike, *, fmt: str = "glb",
                extras: dict | None = None, layout: list | None = None) -> dict:
    """`write_glb` or `write_gltf` by `fmt` ("glb" or "gltf")."""
    assert fmt in ("glb", "gltf"), fmt
    return (write_glb if fmt == "glb" else write_gltf)(scene, path, extras=extras, layout=layout)
