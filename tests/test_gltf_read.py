"""prep.gltf.read and prep.gltf.codes: prep's own output read back, file names that need
percent-encoding, data: URIs, and broken documents, each of which must give one line naming
the file and the JSON path of the problem (the renderer draws nothing before that).

In:  small Scenes written by prep.gltf.write into tmp_path, hand-made one-triangle .gltf
     documents (buffers as base64 data: URIs) with one defect each, and hand-made GLBs with
     KHR_mesh_quantization attributes and EXT_meshopt_compression views (almeshopt encodes;
     the filters' inputs are encoded here from the spec's definitions).
Out: assertions on decoded arrays (metres, as written; quantized ones to the spec's float
     values), on the exact error lines, on the Khronos validator's verdict for the hand-made
     GLBs, and on the agreement of prep.gltf.codes with
     prep/schema/PREP_materials_shading.schema.json and with what the writer writes.
"""

from __future__ import annotations

import base64
import json
import math
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # lets `pytest tests/test_gltf_read.py` run from anywhere
    sys.path.insert(0, str(REPO))

from prep.errors import PrepError  # noqa: E402
from prep.gltf import codes  # noqa: E402
from prep.gltf.read import mesh_instances, read_gltf  # noqa: E402
from prep.gltf.write import write_glb, write_gltf  # noqa: E402
from prep.materials.presets import PRESETS  # noqa: E402
from prep.mesh.part import Node, Part, Scene  # noqa: E402
from conftest import assert_valid  # noqa: E402


def tetra_scene(offset_mm=(1000.0, 20.0, -5.0)) -> Scene:
    """A 10 mm tetrahedron 1 m from the origin, one B-rep face per triangle, the faces in
    brushed aluminium (NDF), metallic paint and plain: three primitives, both PREP models."""
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 10.0 + offset_mm
    tris = np.array([(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)])
    n = (p - p.mean(axis=0)) / np.linalg.norm(p - p.mean(axis=0), axis=1, keepdims=True)
    t = np.column_stack([np.cross(n, [0.0, 0.0, 1.0]) + [1e-3, 0, 0], np.ones(4)])
    t[:, :3] /= np.linalg.norm(t[:, :3], axis=1, keepdims=True)
    part = Part(name="tetra", positions=p, normals=n.astype(np.float32), surface_uv=np.zeros((4, 2)),
                vertex_face=np.array([0, 0, 0, 1], np.int32), triangles=tris,
                triangle_face=np.arange(4, dtype=np.int32), face_colors=np.full((4, 4), np.nan, np.float32),
                color=np.array([0.5, 0.1, 0.1, 1.0], np.float32), texcoord=(p[:, :2] / 10).astype(np.float32),
                tangent=t.astype(np.float32), face_material=np.array([0, 1, 2, 2], np.int32))
    materials = (PRESETS["brushed_aluminium"], PRESETS["metallic_paint"], PRESETS["plain"])
    return Scene(source="tetra.step", nodes=(Node("tetra", np.eye(4), part=0),), roots=(0,), parts=(part,),
                 materials=materials)


def world_positions(g) -> list[np.ndarray]:
    """Per primitive instance, its POSITION in world space, m."""
    out = []
    for _, mesh, world in mesh_instances(g):
        for prim in g.document["meshes"][mesh]["primitives"]:
            pos = g.accessors[prim["attributes"]["POSITION"]].astype(np.float64)
            out.append(pos @ world[:3, :3].T + world[:3, 3])
    return out


def test_prep_output_reads_back_in_place(tmp_path):
    """Every vertex read back, placed by its node, is a vertex of the part (mm -> m): the
    part origin folded into the node translation comes back out, 1 m from the origin."""
    scene = tetra_scene()
    write_glb(scene, tmp_path / "t.glb")
    g = read_gltf(tmp_path / "t.glb")
    prims = world_positions(g)
    assert len(prims) == 3  # ndf, paint, plain
    want = scene.parts[0].positions * codes.MM_TO_M
    for pos in prims:
        gap = np.linalg.norm(pos[:, None, :] - want[None, :, :], axis=2).min(axis=1)
        assert gap.max() < 1e-7  # float32 positions relative to a whole-mm origin
    n_tris = sum(len(g.accessors[p["indices"]]) // 3 for m in g.document["meshes"] for p in m["primitives"])
    assert n_tris == 4
    assert all(not a.flags.writeable for a in g.accessors.values())


def test_gltf_name_with_space_and_umlaut(tmp_path):
    """The writer percent-encodes the .bin URI; the reader decodes it to the real name."""
    scene = tetra_scene()
    path = tmp_path / "Felge vorn ü.gltf"
    write_gltf(scene, path)
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert doc["buffers"][0]["uri"] == "Felge%20vorn%20%C3%BC.bin"
    assert (tmp_path / "Felge vorn ü.bin").is_file()
    write_glb(scene, tmp_path / "same.glb")
    a, b = read_gltf(path), read_gltf(tmp_path / "same.glb")
    assert sorted(a.accessors) == sorted(b.accessors)
    assert all(np.array_equal(a.accessors[i], b.accessors[i]) for i in a.accessors)


def test_data_uri_buffer(tmp_path):
    """The same file with its buffer inlined as base64 decodes to the same arrays."""
    write_gltf(tetra_scene(), tmp_path / "t.gltf")
    doc = json.loads((tmp_path / "t.gltf").read_text(encoding="utf-8"))
    data = (tmp_path / "t.bin").read_bytes()
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
    (tmp_path / "inline.gltf").write_text(json.dumps(doc), encoding="utf-8")
    a, b = read_gltf(tmp_path / "t.gltf"), read_gltf(tmp_path / "inline.gltf")
    assert all(np.array_equal(a.accessors[i], b.accessors[i]) for i in a.accessors)


# --------------------------------------------------------------------------- broken files


def triangle_doc(positions=((0, 0, 0), (1, 0, 0), (0, 1, 0))) -> dict:
    """A valid one-triangle glTF: accessors 0 POSITION, 1 NORMAL, 2 indices (uint16), one
    node (0) placing mesh 0, a second node (1) as its child, one PREP paint material."""
    pos = np.asarray(positions, "<f4")
    nrm = np.tile(np.array([0, 0, 1], "<f4"), (len(pos), 1))
    idx = np.array([0, 1, 2, 0], "<u2")  # padded to 4 bytes; the accessor counts 3
    blob = pos.tobytes() + nrm.tobytes() + idx.tobytes()
    return {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "children": [1], "translation": [0, 0, 1]}, {}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"extensions": {"PREP_materials_shading": {"model": "paint", "paint": {"flakeTiling": 2}}}}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3"},
            {"bufferView": 1, "componentType": 5126, "count": len(pos), "type": "VEC3"},
            {"bufferView": 2, "componentType": 5123, "count": 3, "type": "SCALAR"},
        ],
        "bufferViews": [{"buffer": 0, "byteLength": pos.nbytes},
                        {"buffer": 0, "byteOffset": pos.nbytes, "byteLength": nrm.nbytes},
                        {"buffer": 0, "byteOffset": 2 * pos.nbytes, "byteLength": 6}],
        "buffers": [{"byteLength": len(blob),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
    }


def _set(doc, path, value):
    """doc at the dotted/indexed `path` ("meshes.0.primitives.0.material") set to value;
    value DELETE removes the key."""
    *parents, last = path.split(".")
    obj = doc
    for k in parents:
        obj = obj[int(k)] if isinstance(obj, list) else obj[k]
    key = int(last) if isinstance(obj, list) else last
    if value is DELETE:
        del obj[key]
    else:
        obj[key] = value


DELETE = object()
PRIM = "meshes[0].primitives[0]"
BROKEN = [
    # The issue's own example: an attribute naming an accessor that is not there.
    ("meshes.0.primitives.0.attributes.POSITION", 7, f"{PRIM}.attributes.POSITION: accessor 7 does not exist"),
    ("accessors.0.componentType", DELETE, "accessors[0].componentType: required field is missing"),
    ("accessors.0.count", "3", "accessors[0].count: expected an integer >= 0, got the string '3'"),
    ("accessors.0.componentType", 5124, "accessors[0].componentType: 5124 is not a glTF component type"),
    # 1000 vertices in a view of 36 bytes: a truncated or mis-sized file.
    ("accessors.0.count", 1000, "accessors[0]: 1000 x VEC3 from byteOffset 0 need 12000 bytes, bufferView 0 has 36"),
    ("bufferViews.1.byteLength", 4000, "bufferViews[1]: bytes 36..4036 run past the end of buffer 0 (80 bytes"),
    ("accessors.0.componentType", 5123,
     f"{PRIM}.attributes.POSITION: accessor 0 is UNSIGNED_SHORT; POSITION must be FLOAT"),
    ("accessors.1.type", "VEC2", f"{PRIM}.attributes.NORMAL: accessor 1 is VEC2; NORMAL must be VEC3"),
    ("accessors.1.count", 2, f"{PRIM}.attributes.NORMAL: accessor 1 has 2 elements, POSITION (accessor 0) has 3"),
    ("accessors.2.componentType", 5120,
     f"{PRIM}.indices: accessor 2 is SCALAR BYTE; indices must be SCALAR UNSIGNED_BYTE / UNSIGNED_SHORT"),
    ("meshes.0.primitives.0.material", 4, f"{PRIM}.material: material 4 does not exist"),
    ("meshes.0.primitives", [], "meshes[0].primitives: expected a non-empty array, got an array"),
    ("nodes.1.children", [0], "nodes[1].children[0]: node 0 is an ancestor of node 1 (the node tree has a cycle)"),
    ("nodes.0.translation", [0, 1], "nodes[0].translation: expected an array of 3 finite numbers, got an array"),
    ("nodes.0.translation", [0, float("nan"), 0], "nodes[0].translation: expected an array of 3 finite numbers"),
    ("nodes.0.mesh", True, "nodes[0].mesh: expected an integer >= 0, got true"),
    ("scene", 3, "scene: scene 3 does not exist"),
    ("materials.0.extensions.PREP_materials_shading.paint.flakeTiling", "x",
     "materials[0].extensions.PREP_materials_shading.paint.flakeTiling: expected a finite number, got the string 'x'"),
    ("materials.0.extensions.PREP_materials_shading.paint.flakeColor", [1, 1],
     "materials[0].extensions.PREP_materials_shading.paint.flakeColor: expected an array of 3 finite numbers"),
    ("materials.0.extensions.PREP_materials_shading.paint.baseColorLUT", {"index": 0},
     "materials[0].extensions.PREP_materials_shading.paint.baseColorLUT.index: texture 0 does not exist"),
    ("buffers.0.uri", "missing%20file.bin", "buffers[0].uri: cannot read"),
    ("buffers.0.byteLength", 81, "buffers[0]: holds 80 bytes, byteLength says 81 (truncated file?)"),
]


@pytest.mark.parametrize("where, value, message", BROKEN, ids=[f"{w}={v!r}"[:60] for w, v, _ in BROKEN])
def test_broken_document_one_line_with_json_path(tmp_path, where, value, message):
    doc = triangle_doc()
    read_gltf(_write(tmp_path / "ok.gltf", doc))  # the unbroken document reads
    _set(doc, where, value)
    _fails_in_one_line(_write(tmp_path / "x.gltf", doc), message)


def _fails_in_one_line(path: Path, message: str) -> None:
    """Reading `path` raises a one-line PrepError "PATH: message...". """
    with pytest.raises(PrepError) as e:
        read_gltf(path)
    text = str(e.value)
    assert "\n" not in text
    assert text.startswith(f"{path}: {message}"), text


def test_nan_position_names_the_vertex(tmp_path):
    path = _write(tmp_path / "nan.gltf", triangle_doc(((0, 0, 0), (np.nan, 0, 0), (0, 1, 0))))
    with pytest.raises(PrepError, match=r"attributes\.POSITION: accessor 0 holds NaN or infinite values "
                                        r"\(vertex 1\)"):
        read_gltf(path)


def test_index_past_the_vertices(tmp_path):
    doc = triangle_doc()
    blob = bytearray(base64.b64decode(doc["buffers"][0]["uri"].split(",", 1)[1]))
    blob[72:74] = np.array([5], "<u2").tobytes()  # the first index
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()
    with pytest.raises(PrepError, match=r"primitives\[0\]\.indices: accessor 2: index 5 out of range \(3 vertices\)"):
        read_gltf(_write(tmp_path / "i.gltf", doc))


def _write(path: Path, doc: dict) -> Path:
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


# --------------------------------------------------------------------------- one codec


def test_codes_agree_with_the_schema():
    """Every PREP_materials_shading key of prep.gltf.codes is in the JSON schema with the same
    JSON type, and the schema has no key codes lacks."""
    schema = json.loads((REPO / "prep" / "schema" / "PREP_materials_shading.schema.json").read_text(encoding="utf-8"))
    assert set(schema["properties"]["model"]["enum"]) == set(codes.SHADING_MODELS)
    refs = {"texture": "#/$defs/textureRef", "normalTexture": "#/$defs/normalTextureRef"}
    for model, keys in codes.SHADING_MODELS.items():
        props = schema["properties"][model]["properties"]
        assert set(props) == set(keys), model
        for key, spec in keys.items():
            p = props[key]
            if spec.kind in refs:
                assert p == {"$ref": refs[spec.kind]}, key
            elif spec.kind == "rgb":
                assert p["type"] == "array" and p["minItems"] == p["maxItems"] == 3, key
            else:
                assert p["type"] == "number", key
            if spec.minimum is not None:
                assert (p.get("minimum"), p.get("maximum")) == (spec.minimum, spec.maximum), key


def test_writer_writes_what_the_reader_reads(tmp_path):
    """prep's own PREP blocks hold only keys codes knows (read_gltf checked their types), and
    the renderer's Material takes each value from the file, not from a default of its own."""
    from prep.render.scene import load_gltf

    write_glb(tetra_scene(), tmp_path / "t.glb")
    g = read_gltf(tmp_path / "t.glb")
    blocks = {}
    for m in g.document["materials"]:
        ext = m.get("extensions", {}).get(codes.PREP_MATERIALS_SHADING)
        if ext:
            blocks[ext["model"]] = ext[ext["model"]]
            assert set(ext[ext["model"]]) <= set(codes.SHADING_MODELS[ext["model"]])
    assert set(blocks) == {"ndf", "paint"}
    mats = {m.model: m for m in load_gltf(tmp_path / "t.glb").materials}
    paint, ndf = blocks["paint"], blocks["ndf"]
    assert mats["paint"].flake_tiling == paint["flakeTiling"] != codes.shading_default("paint", "flakeTiling")
    assert mats["paint"].flake_exponent == paint["flakeExponent"]
    assert mats["paint"].specular_color == tuple(paint["specularColor"])
    assert mats["ndf"].ndf_scale == ndf["scale"] and mats["ndf"].f0 == tuple(ndf["f0"])


def test_left_out_keys_take_the_codes_defaults(tmp_path):
    """A paint block with one key: every other Material field is the codes default, which is
    also the Material dataclass's own default (one definition)."""
    from prep.render.scene import Material, load_gltf

    m = load_gltf(_write(tmp_path / "p.gltf", triangle_doc())).materials[0]
    fresh = Material(model="paint")
    assert m.model == "paint" and m.flake_tiling == 2.0
    for field, key in (("specular_exponent", "specularExponent"), ("flake_exponent", "flakeExponent"),
                       ("flake_fade_start", "flakeFadeStart_m"), ("flake_fade_end", "flakeFadeEnd_m"),
                       ("clearcoat_f0", "clearcoatF0"), ("peel_tiling", "orangePeelTiling"),
                       ("env_scale", "environmentScale"), ("specular_color", "specularColor"),
                       ("flake_color", "flakeColor")):
        want = codes.shading_default("paint", key)
        assert getattr(m, field) == getattr(fresh, field) == (tuple(want) if isinstance(want, tuple) else want)
    for field, key in (("ndf_scale", "scale"), ("f0", "f0"), ("specular", "specular")):
        assert getattr(Material(), field) == codes.shading_default("ndf", key)


# --------------------------------------------------------------------------- quantized, compressed
# Hand-made GLBs: the views' rows as stored (count, byteStride), packed by `pack_glb` plain,
# or meshopt-compressed with a fallback buffer without data, or compressed beside the
# uncompressed data. almeshopt encodes (vertex codec version 0, as the extension specifies).

MESHOPT = codes.EXT_MESHOPT_COMPRESSION
QUANT = codes.KHR_MESH_QUANTIZATION
F32 = np.float32

# The quantized triangle: SHORT positions (not normalized; the node's scale makes metres),
# BYTE normals and SHORT tangents (normalized, -128 and -32768 at -1), UNSIGNED_SHORT
# (normalized, core glTF) and SHORT (not normalized, KHR_mesh_quantization) texcoords.
Q_POS = np.array([[-32768, 0, 5], [32767, 0, 5], [0, 1000, -7]], "<i2")
Q_NRM = np.array([[0, 0, 127], [127, 0, 0], [0, -128, 0]], "<i1")
Q_TAN = np.array([[32767, 0, 0, 32767], [0, 32767, 0, -32768], [0, 0, -32768, 32767]], "<i2")
Q_UV0 = np.array([[0, 0], [65535, 32768], [1, 65534]], "<u2")
Q_UV1 = np.array([[-3, 7], [32767, -32768], [0, 1]], "<i2")
Q_IDX = np.array([0, 1, 2], "<u2")


def _pad4(b: bytes, fill: bytes = b"\0") -> bytes:
    return b + fill * (-len(b) % 4)


def glb_file(path: Path, doc: dict, binary: bytes) -> Path:
    """`doc` and `binary` written as a GLB: JSON chunk (space-padded), BIN chunk (zero-padded)."""
    js = _pad4(json.dumps(doc).encode("utf-8"), b" ")
    chunks = struct.pack("<II", len(js), codes.CHUNK_JSON) + js
    if binary:
        binary = _pad4(bytes(binary))
        chunks += struct.pack("<II", len(binary), codes.CHUNK_BIN) + binary
    path.write_bytes(struct.pack("<III", codes.GLB_MAGIC, codes.GLB_VERSION, 12 + len(chunks)) + chunks)
    return path


def view(rows, target, *, strided=False, encoded=None, filt=None) -> dict:
    """One buffer view for `pack_glb`: `rows` as stored (count, ...), `target` (or None), its byteStride in
    the view where `strided`; compressed, `encoded` (the filter's input, default `rows`) with
    `filt`."""
    return {"rows": np.ascontiguousarray(rows), "target": target, "strided": strided,
            "encoded": encoded, "filter": filt}


def _meshopt_stream(v: dict, count: int, stride: int) -> tuple[bytes, str]:
    """(compressed bytes, mode) of a `view`."""
    import almeshopt

    src = np.ascontiguousarray(v["rows"] if v["encoded"] is None else v["encoded"])
    if v["target"] == codes.ELEMENT_ARRAY_BUFFER:
        idx = src.astype(np.uint32).reshape(-1)
        return almeshopt.encode_index_buffer(idx, int(idx.max()) + 1), "TRIANGLES"
    return almeshopt.encode_vertex_buffer(src.view(np.uint8).reshape(count, stride), level=2, version=0), "ATTRIBUTES"


def pack_glb(doc: dict, views: list, layout: str = "plain") -> tuple[dict, bytes]:
    """(document, BIN chunk) of `doc` with `views` as its bufferViews. layout: "plain" (views
    in the BIN chunk); "fallback" (compressed streams in the BIN chunk, buffer 0; the views on
    buffer 1, a fallback without data; the extension required); "both" (the uncompressed
    views, then the streams, in the BIN chunk; the extension used, not required)."""
    doc = json.loads(json.dumps(doc))
    plain, packed, views_json = b"", b"", []
    for v in views:
        count, stride = len(v["rows"]), v["rows"].nbytes // len(v["rows"])
        vj = {"buffer": 0, "byteOffset": len(plain), "byteLength": v["rows"].nbytes}
        if v["target"] is not None:  # instance attributes are no vertex data: no target
            vj["target"] = v["target"]
        if v["strided"]:
            vj["byteStride"] = stride
        plain = _pad4(plain + v["rows"].tobytes())
        if layout != "plain":
            stream, mode = _meshopt_stream(v, count, stride)
            ext = {"buffer": 0, "byteOffset": len(packed), "byteLength": len(stream), "byteStride": stride,
                   "count": count, "mode": mode}
            if v["filter"]:
                ext["filter"] = v["filter"]
            vj["extensions"] = {MESHOPT: ext}
            packed = _pad4(packed + stream)
        views_json.append(vj)
    doc["bufferViews"] = views_json
    if layout == "plain":
        doc["buffers"] = [{"byteLength": len(plain)}]
        return doc, plain
    doc["extensionsUsed"] = doc.get("extensionsUsed", []) + [MESHOPT]
    if layout == "fallback":
        doc["extensionsRequired"] = doc.get("extensionsRequired", []) + [MESHOPT]
        for vj in views_json:
            vj["buffer"] = 1
        doc["buffers"] = [{"byteLength": len(packed)},
                          {"byteLength": len(plain), "extensions": {MESHOPT: {"fallback": True}}}]
        return doc, packed
    assert layout == "both", layout
    for vj in views_json:
        vj["extensions"][MESHOPT]["byteOffset"] += len(plain)
    doc["buffers"] = [{"byteLength": len(plain) + len(packed)}]
    return doc, plain + packed


def quantized_triangle(layout: str = "plain") -> tuple[dict, bytes]:
    """The quantized triangle (accessors 0..4 POSITION, NORMAL, TANGENT, TEXCOORD_0,
    TEXCOORD_1, 5 indices; bufferView k for accessor k), node 0 scaling by 1/1000 (mm -> m)."""
    pos = np.zeros((3, 4), "<i2")  # VEC3 SHORT: 6 bytes, each element 4-byte aligned -> stride 8
    pos[:, :3] = Q_POS
    nrm = np.zeros((3, 4), "<i1")  # VEC3 BYTE -> stride 4
    nrm[:, :3] = Q_NRM
    A, E = codes.ARRAY_BUFFER, codes.ELEMENT_ARRAY_BUFFER
    views = [view(pos, A, strided=True), view(nrm, A, strided=True), view(Q_TAN, A), view(Q_UV0, A),
             view(Q_UV1, A), view(Q_IDX, E)]
    doc = {
        "asset": {"version": "2.0"}, "extensionsUsed": [QUANT], "extensionsRequired": [QUANT],
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "scale": [0.001, 0.001, 0.001], "translation": [0, 0, 1]}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "TANGENT": 2, "TEXCOORD_0": 3,
                                                   "TEXCOORD_1": 4}, "indices": 5}]}],
        "accessors": [
            {"bufferView": 0, "componentType": codes.SHORT, "count": 3, "type": "VEC3",
             "min": Q_POS.min(axis=0).tolist(), "max": Q_POS.max(axis=0).tolist()},
            {"bufferView": 1, "componentType": codes.BYTE, "normalized": True, "count": 3, "type": "VEC3"},
            {"bufferView": 2, "componentType": codes.SHORT, "normalized": True, "count": 3, "type": "VEC4"},
            {"bufferView": 3, "componentType": codes.UNSIGNED_SHORT, "normalized": True, "count": 3, "type": "VEC2"},
            {"bufferView": 4, "componentType": codes.SHORT, "count": 3, "type": "VEC2"},
            {"bufferView": 5, "componentType": codes.UNSIGNED_SHORT, "count": 3, "type": "SCALAR"},
        ],
    }
    return pack_glb(doc, views, layout)


def test_quantized_mesh_decodes_to_the_spec_values(tmp_path):
    """KHR_mesh_quantization: every attribute comes back float32, normalized integers as
    max(c / 127, -1) (BYTE), c / 32767 (SHORT), c / 65535 (UNSIGNED_SHORT), plain ones as
    their value; the node's scale turns positions into metres; indices stay uint16."""
    path = glb_file(tmp_path / "q.glb", *quantized_triangle())
    g = read_gltf(path)
    a = g.accessors
    assert all(a[i].dtype == np.float32 for i in range(5))
    assert np.array_equal(a[0], Q_POS.astype(F32))
    assert np.array_equal(a[1], [[0, 0, 1], [1, 0, 0], [0, -1, 0]])  # -128 / 127 clamped to -1
    assert np.array_equal(a[2], [[1, 0, 0, 1], [0, 1, 0, -1], [0, 0, -1, 1]])
    assert np.array_equal(a[3], np.array(Q_UV0, F32) / F32(65535))
    assert a[3][1, 0] == 1.0 and a[3][1, 1] == F32(32768) / F32(65535)
    assert np.array_equal(a[4], [[-3, 7], [32767, -32768], [0, 1]])
    assert a[5].dtype == np.uint16 and a[5].reshape(-1).tolist() == [0, 1, 2]
    (world,) = world_positions(g)
    np.testing.assert_allclose(world, Q_POS * 0.001 + [0, 0, 1], rtol=0, atol=1e-12)


@pytest.mark.parametrize("layout", ["fallback", "both"])
def test_meshopt_compressed_mesh_decodes_to_the_same_arrays(tmp_path, layout):
    """Every view ATTRIBUTES- or TRIANGLES-compressed: the same arrays as uncompressed, with
    the uncompressed data in a fallback buffer that holds none, or beside the streams."""
    plain = read_gltf(glb_file(tmp_path / "plain.glb", *quantized_triangle()))
    doc, binary = quantized_triangle(layout)
    path = glb_file(tmp_path / f"{layout}.glb", doc, binary)
    g = read_gltf(path)
    assert sorted(g.accessors) == sorted(plain.accessors) == list(range(6))
    for i, want in plain.accessors.items():
        assert g.accessors[i].dtype == want.dtype and np.array_equal(g.accessors[i], want), i
    if layout == "fallback":
        assert g.buffers[1] == b""  # never read


def test_compressed_view_shared_by_two_accessors(tmp_path):
    """POSITION and NORMAL interleaved in one compressed view of byteStride 12: both read
    from the one decoded view at their byteOffset."""
    rows = np.zeros((3, 12), np.uint8)
    rows[:, 0:6] = Q_POS.view(np.uint8).reshape(3, 6)
    rows[:, 8:11] = Q_NRM.view(np.uint8).reshape(3, 3)
    doc = {
        "asset": {"version": "2.0"}, "extensionsUsed": [QUANT], "extensionsRequired": [QUANT],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1}}]}],
        "accessors": [
            {"bufferView": 0, "componentType": codes.SHORT, "count": 3, "type": "VEC3",
             "min": Q_POS.min(axis=0).tolist(), "max": Q_POS.max(axis=0).tolist()},
            {"bufferView": 0, "byteOffset": 8, "componentType": codes.BYTE, "normalized": True, "count": 3,
             "type": "VEC3"},
        ],
    }
    g = read_gltf(glb_file(tmp_path / "shared.glb", *pack_glb(doc, [view(rows, codes.ARRAY_BUFFER, strided=True)],
                                                               "fallback")))
    assert np.array_equal(g.accessors[0], Q_POS.astype(F32))
    assert np.array_equal(g.accessors[1], [[0, 0, 1], [1, 0, 0], [0, -1, 0]])


# --- filters: the inputs encoded here by the spec's definitions, the outputs checked to
# the filter's precision.

F_NORMALS = np.array([[0, 0, 1], [0, 0, -1], [1, 2, 3], [-0.3, 0.5, -0.8]], float)
F_NORMALS /= np.linalg.norm(F_NORMALS, axis=1, keepdims=True)
F_QUATS = np.array([[0, 0, 0, 1], [0.1, -0.7, 0.2, 0.6], [-0.5, -0.5, 0.5, -0.5], [0.9, 0.1, -0.3, -0.2]])
F_QUATS /= np.linalg.norm(F_QUATS, axis=1, keepdims=True)
F_TRANSLATIONS = np.array([[1.5, -1000.25, 0], [3.0e-3, 12345.678, -7], [0, 0, 0], [-2.5e6, 0.1, 1e-20]])


def oct_encode(n: np.ndarray, bits: int) -> np.ndarray:
    """(count, 3) unit vectors -> (count, 3) ints x, y in octahedral mapping and 1.0, in `bits` bits."""
    n = n / np.abs(n).sum(axis=1, keepdims=True)
    x, y, z = n.T
    sx, sy = np.where(x >= 0, 1.0, -1.0), np.where(y >= 0, 1.0, -1.0)
    fx = np.where(z >= 0, x, (1 - np.abs(y)) * sx)  # the lower half folded over the upper
    fy = np.where(z >= 0, y, (1 - np.abs(x)) * sy)
    one = (1 << (bits - 1)) - 1
    return np.column_stack([np.round(fx * one), np.round(fy * one), np.full(len(n), one)]).astype(int)


def quat_encode(q: np.ndarray, bits: int) -> np.ndarray:
    """(count, 4) unit quaternions -> (count, 4) int16: the three components after the largest
    (cyclically), times sqrt 2 in `bits` bits, and 1.0 in `bits` bits with the largest's index
    in its low 2 bits; the largest made positive (q and -q are one rotation)."""
    big = np.argmax(np.abs(q), axis=1)
    q = q * np.where(q[np.arange(len(q)), big] < 0, -1.0, 1.0)[:, None]
    one = (1 << (bits - 1)) - 1
    out = np.zeros((len(q), 4), "<i2")
    for k in range(3):
        out[:, k] = np.round(q[np.arange(len(q)), (big + k + 1) % 4] * math.sqrt(2) * one)
    out[:, 3] = (one & ~3) | big
    return out


def exp_encode(values: np.ndarray, mantissa_bits: int) -> np.ndarray:
    """Floats -> int32 words: exponent e (8 bits, signed) over mantissa m (24 bits, signed),
    value = m * 2^e, m of `mantissa_bits` + 1 bits at most."""
    words = []
    for v in np.asarray(values, float).reshape(-1):
        e = math.frexp(v)[1] - mantissa_bits if v else 0
        m = round(v / 2.0 ** e)
        words.append(((e & 0xFF) << 24) | (m & 0xFFFFFF))
    return np.array(words, np.uint32).view("<i4").reshape(np.shape(values))


def filtered_doc() -> tuple[dict, bytes]:
    """Four vertices, two triangles, drawn 4 times by EXT_mesh_gpu_instancing: NORMAL
    OCTAHEDRAL 8-bit (byteStride 4), TANGENT OCTAHEDRAL 12-bit in 16 (8), ROTATION QUATERNION
    12-bit (8), TRANSLATION EXPONENTIAL (12); POSITION and indices unfiltered. Fallback
    layout only: a plain view would hold the filters' inputs, not their outputs."""
    A, E = codes.ARRAY_BUFFER, codes.ELEMENT_ARRAY_BUFFER
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "<f4")
    nrm = np.zeros((4, 4), "<i1")
    nrm[:, :3] = oct_encode(F_NORMALS, 8)
    tan = np.zeros((4, 4), "<i2")
    tan[:, :3] = oct_encode(F_NORMALS[::-1], 12)
    tan[:, 3] = [32767, -32767, 32767, -32767]  # the handedness, passed through
    views = [view(pos, A), view(np.zeros((4, 4), "<i1"), A, strided=True, encoded=nrm, filt="OCTAHEDRAL"),
             view(np.zeros((4, 4), "<i2"), A, encoded=tan, filt="OCTAHEDRAL"),
             view(np.array([0, 1, 2, 0, 2, 3], "<u2"), E),
             view(np.zeros((4, 3), "<f4"), None, encoded=exp_encode(F_TRANSLATIONS, 16), filt="EXPONENTIAL"),
             view(np.zeros((4, 4), "<i2"), None, encoded=quat_encode(F_QUATS, 12), filt="QUATERNION")]
    doc = {
        "asset": {"version": "2.0"}, "extensionsUsed": [QUANT, codes.EXT_MESH_GPU_INSTANCING],
        "extensionsRequired": [QUANT, codes.EXT_MESH_GPU_INSTANCING],
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "extensions": {codes.EXT_MESH_GPU_INSTANCING: {
            "attributes": {"TRANSLATION": 4, "ROTATION": 5}}}}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "TANGENT": 2}, "indices": 3}]}],
        "accessors": [
            {"bufferView": 0, "componentType": codes.FLOAT, "count": 4, "type": "VEC3", "min": [0, 0, 0],
             "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": codes.BYTE, "normalized": True, "count": 4, "type": "VEC3"},
            {"bufferView": 2, "componentType": codes.SHORT, "normalized": True, "count": 4, "type": "VEC4"},
            {"bufferView": 3, "componentType": codes.UNSIGNED_SHORT, "count": 6, "type": "SCALAR"},
            {"bufferView": 4, "componentType": codes.FLOAT, "count": 4, "type": "VEC3"},
            {"bufferView": 5, "componentType": codes.SHORT, "normalized": True, "count": 4, "type": "VEC4"},
        ],
    }
    return pack_glb(doc, views, "fallback")


def test_meshopt_filters_decode_to_the_encoded_values(tmp_path):
    """OCTAHEDRAL: unit vectors within the 8-bit / 12-bit grid (output rounded to the
    component type), w kept; QUATERNION: the rotation (up to sign) within the 12-bit grid;
    EXPONENTIAL: within the 16-bit mantissa, exact where the value fits it."""
    path = glb_file(tmp_path / "filters.glb", *filtered_doc())
    g = read_gltf(path)
    a = g.accessors
    np.testing.assert_allclose(a[1], F_NORMALS, atol=2 / 127)
    assert np.array_equal(a[1][:2], [[0, 0, 1], [0, 0, -1]])  # the poles are exact
    np.testing.assert_allclose(a[2][:, :3], F_NORMALS[::-1], atol=2 / 2047)
    assert a[2][:, 3].tolist() == [1, -1, 1, -1]
    np.testing.assert_allclose(np.linalg.norm(a[2][:, :3], axis=1), 1, atol=2 / 32767)
    sign = np.where(np.take_along_axis(F_QUATS, np.argmax(np.abs(F_QUATS), axis=1)[:, None], 1) < 0, -1, 1)
    np.testing.assert_allclose(a[5], F_QUATS * sign, atol=1 / 2047)
    assert np.array_equal(a[5][0], [0, 0, 0, 1])
    np.testing.assert_allclose(a[4], F_TRANSLATIONS, rtol=2.0 ** -16, atol=0)
    assert a[4][0].tolist() == [1.5, -1000.25, 0] and a[4][1, 2] == -7
    assert len(mesh_instances(g)) == 4


def test_quantized_and_compressed_files_pass_the_validator(tmp_path, validator):
    """0 errors, 0 warnings. The validator does not decode EXT_meshopt_compression (an info,
    UNSUPPORTED_EXTENSION): it checks the uncompressed data where the file has it ("both")."""
    paths = [glb_file(tmp_path / "q.glb", *quantized_triangle()),
             glb_file(tmp_path / "fallback.glb", *quantized_triangle("fallback")),
             glb_file(tmp_path / "both.glb", *quantized_triangle("both")),
             glb_file(tmp_path / "filters.glb", *filtered_doc())]
    assert_valid(validator, paths)


# --- broken compressed files

def _fallback_triangle(tmp_path, where=None, value=None) -> Path:
    doc, binary = quantized_triangle("fallback")
    if where is not None:
        _set(doc, where, value)
    return glb_file(tmp_path / "x.glb", doc, binary)


EXT0 = f"bufferViews.0.extensions.{MESHOPT}"
EXT5 = f"bufferViews.5.extensions.{MESHOPT}"
AT0 = f"bufferViews[0].extensions.{MESHOPT}"
AT5 = f"bufferViews[5].extensions.{MESHOPT}"
BROKEN_MESHOPT = [
    # A stream cut short: the decoder finds no tail where byteLength ends.
    (f"{EXT0}.byteLength", "minus 8", f"{AT0}: the ATTRIBUTES data ("),
    (f"{EXT5}.byteLength", "minus 4", f"{AT5}: the TRIANGLES data ("),
    (f"{EXT0}.count", 4, f"{AT0}: count 4 x byteStride 8 = 32 bytes, the bufferView's byteLength is 24"),
    (f"{EXT5}.mode", "INDICES", f'{AT5}: mode "INDICES" is not supported'),
    (f"{EXT0}.filter", "SPLAT", f"{AT0}.filter: 'SPLAT' is not a filter of {MESHOPT}"),
    (f"{EXT0}.mode", "VERTICES", f"{AT0}.mode: 'VERTICES' is not a mode of {MESHOPT}"),
    (f"bufferViews.1.extensions.{MESHOPT}.filter", "QUATERNION",
     f"bufferViews[1].extensions.{MESHOPT}: byteStride 4: the QUATERNION filter needs 8"),
    (f"{EXT5}.filter", "OCTAHEDRAL", f"{AT5}: filter OCTAHEDRAL applies to ATTRIBUTES only"),
    (f"{EXT0}.buffer", 7, f"{AT0}.buffer: buffer 7 does not exist"),
    (f"{EXT0}.buffer", 1, f"{AT0}.buffer: buffer 1 is a fallback buffer (no data)"),
    (f"{EXT0}.byteOffset", 4000, f"{AT0}: compressed bytes 4000..40"),
    (f"{EXT0}.byteStride", 0, f"{AT0}: byteStride 0, the bufferView's byteStride is 8"),
    (f"{EXT0}.count", "3", f"{AT0}.count: expected an integer >= 0, got the string '3'"),
    (f"{EXT0}.mode", DELETE, f"{AT0}.mode: required field is missing"),
    (f"bufferViews.0.extensions", {}, "bufferViews[0].buffer: buffer 1 is an EXT_meshopt_compression fallback"),
    ("extensionsUsed", [QUANT],
     f"buffers[1].extensions.{MESHOPT}: {MESHOPT} is used but not listed in extensionsUsed"),
]


@pytest.mark.parametrize("where, value, message", BROKEN_MESHOPT,
                         ids=[f"{w.split('.')[-1]}={v!r}"[:40] for w, v, _ in BROKEN_MESHOPT])
def test_broken_meshopt_one_line_with_json_path(tmp_path, where, value, message):
    if isinstance(value, str) and value.startswith("minus "):  # the stream's own byteLength, less N
        doc, _ = quantized_triangle("fallback")
        obj = doc
        for k in where.split(".")[:-1]:
            obj = obj[int(k)] if isinstance(obj, list) else obj[k]
        value = obj["byteLength"] - int(value.split()[1])
    read_gltf(_fallback_triangle(tmp_path))  # the unbroken file reads
    _fails_in_one_line(_fallback_triangle(tmp_path, where, value), message)


def test_meshopt_stream_of_another_codec_version(tmp_path):
    """A vertex stream of meshoptimizer's codec version 1 (header 0xa1), which the extension
    does not allow, is refused before decoding."""
    doc, binary = quantized_triangle("fallback")
    binary = bytearray(binary)
    start = doc["bufferViews"][0]["extensions"][MESHOPT]["byteOffset"]
    assert binary[start] == 0xA0
    binary[start] = 0xA1
    path = glb_file(tmp_path / "v1.glb", doc, bytes(binary))
    with pytest.raises(PrepError) as e:
        read_gltf(path)
    assert str(e.value) == f"{path}: {AT0}: the ATTRIBUTES stream starts with byte 0xa1, {MESHOPT} streams with 0xa0"


def test_integer_positions_need_khr_mesh_quantization(tmp_path):
    doc, binary = quantized_triangle()
    del doc["extensionsUsed"], doc["extensionsRequired"]
    path = glb_file(tmp_path / "q.glb", doc, binary)
    with pytest.raises(PrepError) as e:
        read_gltf(path)
    assert str(e.value) == (f"{path}: {PRIM}.attributes.POSITION: accessor 0 is SHORT; POSITION must be FLOAT "
                            f"(this type only with {QUANT} in extensionsUsed)")


def test_integer_texcoord_needs_khr_mesh_quantization(tmp_path):
    """Core glTF allows normalized UNSIGNED_BYTE / UNSIGNED_SHORT texcoords only."""
    doc, binary = quantized_triangle()
    doc["extensionsUsed"] = doc["extensionsRequired"] = []
    doc["accessors"][0] = {"componentType": codes.FLOAT, "count": 3, "type": "VEC3"}  # zeros
    for i, typ in ((1, "VEC3"), (2, "VEC4")):  # float normals and tangents, zeros
        doc["accessors"][i] = {"componentType": codes.FLOAT, "count": 3, "type": typ}
    path = glb_file(tmp_path / "uv.glb", doc, binary)
    with pytest.raises(PrepError) as e:
        read_gltf(path)
    assert str(e.value) == (f"{path}: {PRIM}.attributes.TEXCOORD_1: accessor 4 is SHORT; TEXCOORD_1 "
                            "must be FLOAT, or normalized UNSIGNED_BYTE / UNSIGNED_SHORT "
                            f"(this type only with {QUANT} in extensionsUsed)")
