"""prep.gltf.read and prep.gltf.codes: prep's own output read back, file names that need
percent-encoding, data: URIs, and broken documents, each of which must give one line naming
the file and the JSON path of the problem (the renderer draws nothing before that).

In:  small Scenes written by prep.gltf.write into tmp_path, and hand-made one-triangle
     .gltf documents (buffers as base64 data: URIs) with one defect each.
Out: assertions on decoded arrays (metres, as written), on the exact error lines, and on the
     agreement of prep.gltf.codes with prep/schema/PREP_materials_shading.schema.json and
     with what the writer writes.
"""

from __future__ import annotations

import base64
import json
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
    path = _write(tmp_path / "x.gltf", doc)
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
