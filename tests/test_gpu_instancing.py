"""EXT_mesh_gpu_instancing in prep's glTF writer, reader and renderer.

In:  one small Z-up Scene built here: a box part (its own origin off the part frame's
     zero, a colour per face, double-sided) placed by five leaf nodes under rotated and
     translated assembly nodes, one scaled along x, one mirrored, and a tetrahedron placed
     once; written with `gpu_instancing_min` 3 (the box instanced: four instances, and the
     mirrored one in a node of its own) and 0 (plain nodes, as before).
Out: real .glb / .gltf files in tmp_path, checked by the Khronos validator, read back by
     `prep.gltf.read` and drawn by `prep.render` (Mesa llvmpipe through EGL here).
Units: scenes in mm; files, world matrices and distances in metres; pixels 0..255.

Instance transforms are float32 by the extension's spec (TRANSLATION and SCALE FLOAT
only), so the instanced world matrices match the plain file's to float32 rounding (here
translations within 5e-9 m, rotation entries within 7.4e-8, the box's vertices within
8e-9 m), not to float64's 1e-9 m.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from conftest import assert_valid
from test_viewer import viewer  # noqa: F401 (the fixture: three.js in headless Chromium)

from prep.errors import PrepError
from prep.gltf.read import mesh_instances, read_gltf
from prep.gltf.write import write_glb, write_gltf
from prep.mesh.part import Node, Part, Scene

EXT = "EXT_mesh_gpu_instancing"
BOX_NAMES = ["Box:1", "Box:2", "Box:3", "Box:4", "Box:5 mirrored"]
# float32 offsets of up to 0.3 m from the instancing node round by up to 1.8e-8 m; a
# float32 quaternion is off by up to 1.2e-7 per matrix entry, 6e-9 m 50 mm from the
# part origin: the sum, with a margin.
VERTEX_TOL_M = 5e-8


def rot(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(4)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def move(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def box_part(half=(40.0, 15.0, 10.0), centre=(37.0, 4.0, 2.5)) -> Part:
    """A box with 4 vertices and one colour per face (so its orientation shows in a
    picture), outward counter-clockwise triangles, away from the part frame's origin."""
    half, centre = np.asarray(half), np.asarray(centre)
    positions, normals, triangles = [], [], []
    for f in range(6):
        axis, sign = f // 2, 1.0 if f % 2 else -1.0
        u, v = (axis + 1) % 3, (axis + 2) % 3
        if sign < 0:
            u, v = v, u  # keeps u x v along the outward normal
        n = np.zeros(3)
        n[axis] = sign
        for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            p = n.copy()
            p[u], p[v] = du, dv
            positions.append(centre + p * half)
            normals.append(n)
        o = 4 * f
        triangles += [(o, o + 1, o + 2), (o, o + 2, o + 3)]
    colours = np.array([[0.8, 0.1, 0.1, 1], [0.1, 0.7, 0.1, 1], [0.1, 0.2, 0.9, 1],
                        [0.9, 0.8, 0.1, 1], [0.1, 0.8, 0.8, 1], [0.8, 0.2, 0.8, 1]], np.float32)
    tri = np.array(triangles, np.int64)
    return Part(name="Box", positions=np.array(positions), normals=np.array(normals, np.float32),
                surface_uv=np.zeros((24, 2)), vertex_face=np.repeat(np.arange(6, dtype=np.int32), 4),
                triangles=tri, triangle_face=np.repeat(np.arange(6, dtype=np.int32), 2),
                face_colors=colours)


def tetra_part() -> Part:
    p = np.array([[0, 0, 0], [30, 0, 0], [0, 30, 0], [0, 0, 30]], np.float64) + (-10, 60, 0)
    tri = np.array([(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)], np.int64)
    n = p - p.mean(axis=0)
    return Part(name="Tetra", positions=p, normals=(n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32),
                surface_uv=np.zeros((4, 2)), vertex_face=np.zeros(4, np.int32), triangles=tri,
                triangle_face=np.zeros(4, np.int32), face_colors=np.full((1, 4), np.nan, np.float32),
                color=np.array([0.6, 0.6, 0.6, 1.0], np.float32))


def make_scene(gpu_instancing_min: int) -> Scene:
    mirror = np.diag([1.0, -1.0, 1.0, 1.0])
    nodes = (
        Node("Assembly", move(100, -50, 20) @ rot(2, 15), children=(1, 5, 2, 8)),
        Node("Left", move(-150, 0, 0) @ rot(0, 30), children=(3, 4)),
        Node("Right", move(150, 0, 0) @ rot(1, -20), children=(6, 7)),
        Node(BOX_NAMES[0], move(0, 80, 0), part=0),
        Node(BOX_NAMES[1], rot(2, 90) @ move(0, -80, 0), part=0),
        Node(BOX_NAMES[2], rot(2, 200) @ move(0, 0, 150) @ np.diag([1.5, 1.0, 1.0, 1.0]), part=0),
        Node(BOX_NAMES[3], move(0, 80, 0) @ rot(0, 45), part=0),
        Node(BOX_NAMES[4], mirror @ move(0, 80, 0) @ rot(0, 45), part=0),
        Node("Tetra:1", move(0, 0, -120), part=1),
    )
    return Scene("instanced.step", nodes, (0,), (box_part(), tetra_part()), up_axis="z",
                 double_sided=(True, False), gpu_instancing_min=gpu_instancing_min)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("gpu_instancing")
    out = {"instanced": d / "instanced.glb", "plain": d / "plain.glb"}
    write_glb(make_scene(3), out["instanced"])
    write_glb(make_scene(0), out["plain"])
    return out


def placements(path) -> dict[str, tuple[int, np.ndarray]]:
    """Placement name -> (mesh, world matrix) from `mesh_instances`: the node's name, or
    for an instancing node its instance's name in extras.prep.instance_names."""
    g = read_gltf(path)
    nodes = g.document["nodes"]
    out, seen = {}, {}
    for ni, mesh, world in mesh_instances(g):
        node = nodes[ni]
        if EXT in node.get("extensions", {}):
            k = seen[ni] = seen.get(ni, -1) + 1
            name = node["extras"]["prep"]["instance_names"][k]
        else:
            name = node["name"]
        assert name not in out, name
        out[name] = (mesh, world)
    return out


# --------------------------------------------------------------------------- the file


def test_instanced_file_is_valid(validator, files):
    assert_valid(validator, [files["instanced"], files["plain"]])
    # The validator does not know the extension: it says so, and takes the instance
    # accessors for unused ones (prep.gltf.read checks them instead).
    report = validator([files["instanced"]])[str(files["instanced"])]
    codes = sorted({(m["code"], m["pointer"].split("/")[1]) for m in report["messages"]})
    assert codes == [("NODE_EMPTY", "nodes"), ("UNSUPPORTED_EXTENSION", "extensionsUsed"),
                     ("UNUSED_OBJECT", "accessors")], report["messages"]


def test_instanced_file_layout(files):
    doc = read_gltf(files["instanced"]).document
    assert doc["extensionsUsed"] == [EXT] and doc["extensionsRequired"] == [EXT]
    carriers = [i for i, n in enumerate(doc["nodes"]) if EXT in n.get("extensions", {})]
    assert doc["scenes"][0]["nodes"] == [0] + carriers  # roots of their own
    (node, mirror) = (doc["nodes"][i] for i in carriers)
    assert node["name"] == mirror["name"] == "Box"
    assert node["extras"]["prep"]["instance_names"] == BOX_NAMES[:4]
    assert mirror["extras"]["prep"]["instance_names"] == BOX_NAMES[4:]
    # The mirror is the node's, not an instance's: no GPU flips the winding per instance.
    assert "scale" not in node and mirror["scale"] == [1.0, -1.0, 1.0]
    for n, count, keys in ((node, 4, ["ROTATION", "SCALE", "TRANSLATION"]),  # SCALE: Box:3's 1.5
                           (mirror, 1, ["ROTATION", "TRANSLATION"])):
        attrs = n["extensions"][EXT]["attributes"]
        assert sorted(attrs) == keys
        for key in keys:
            acc = doc["accessors"][attrs[key]]
            typ = "VEC4" if key == "ROTATION" else "VEC3"
            assert (acc["type"], acc["componentType"], acc["count"]) == (typ, 5126, count)
            assert "min" not in acc and "target" not in doc["bufferViews"][acc["bufferView"]]
    g = read_gltf(files["instanced"])
    np.testing.assert_allclose(g.accessors[node["extensions"][EXT]["attributes"]["SCALE"]],
                               [[1, 1, 1], [1, 1, 1], [1.5, 1, 1], [1, 1, 1]])
    # The leaves are gone; the assemblies stay, Left and Right now empty.
    names = [n.get("name") for n in doc["nodes"]]
    assert names == ["Assembly", "Left", "Right", "Tetra:1", "Box", "Box"]
    assert "children" not in doc["nodes"][1] and "children" not in doc["nodes"][2]
    assert "extensionsRequired" not in read_gltf(files["plain"]).document


def test_world_matrices_match_plain_nodes(files):
    g = read_gltf(files["plain"])
    inst, plain = placements(files["instanced"]), placements(files["plain"])
    assert sorted(inst) == sorted(plain) == sorted(BOX_NAMES + ["Tetra:1"])
    worst = {"translation m": 0.0, "rotation entry": 0.0, "vertex m": 0.0}
    for name, (mesh, world) in plain.items():
        assert inst[name][0] == mesh
        d = inst[name][1] - world
        p = np.concatenate([g.accessors[prim["attributes"]["POSITION"]]
                            for prim in g.document["meshes"][mesh]["primitives"]]).astype(np.float64)
        moved = np.linalg.norm(p @ d[:3, :3].T + d[:3, 3], axis=1).max()
        for key, v in (("translation m", np.abs(d[:3, 3]).max()), ("rotation entry", np.abs(d[:3, :3]).max()),
                       ("vertex m", moved)):
            worst[key] = max(worst[key], float(v))
    print("instanced vs plain, max:", {k: f"{v:.3g}" for k, v in worst.items()})
    assert worst["vertex m"] < VERTEX_TOL_M, worst
    assert np.linalg.det(inst["Box:5 mirrored"][1][:3, :3]) < 0
    assert np.linalg.det(inst["Box:3"][1][:3, :3]) == pytest.approx(1.5)
    assert inst["Tetra:1"][1].tolist() == plain["Tetra:1"][1].tolist()  # not instanced


def test_bytes_are_deterministic(files, tmp_path):
    again = tmp_path / "again.glb"
    write_glb(make_scene(3), again)
    assert again.read_bytes() == files["instanced"].read_bytes()


def test_threshold_above_every_count_writes_the_plain_bytes(files, tmp_path):
    path = tmp_path / "high.glb"
    write_glb(make_scene(6), path)  # the box has 5 placements: nothing is instanced
    assert path.read_bytes() == files["plain"].read_bytes()


def test_sheared_placements_stay_plain_nodes(tmp_path):
    # A non-uniform scale above a rotation composes to a shear, which one instance's
    # T R S cannot hold; glTF's node chain can.
    nodes = (Node("Stretched", np.diag([2.0, 1.0, 1.0, 1.0]), children=(1, 2, 3)),) + tuple(
        Node(f"Box:{k}", rot(2, 30 * k) @ move(0, 100 * k, 0), part=0) for k in range(1, 4))
    scenes = [Scene("shear.step", nodes, (0,), (box_part(),), gpu_instancing_min=m) for m in (2, 0)]
    paths = [tmp_path / "shear_2.glb", tmp_path / "shear_0.glb"]
    for scene, path in zip(scenes, paths):
        write_glb(scene, path)
    assert paths[0].read_bytes() == paths[1].read_bytes()


def test_lod_levels_are_instanced_too(validator, tmp_path):
    box = box_part()
    level = dataclasses.replace(box, triangles=box.triangles[::2], triangle_face=box.triangle_face[::2])
    scene = dataclasses.replace(make_scene(3), part_lods=(((level, 0.25),), ()))
    path = tmp_path / "lod.glb"
    write_glb(scene, path)
    assert_valid(validator, [path])
    doc = read_gltf(path).document
    carriers = [n for n in doc["nodes"] if EXT in n.get("extensions", {}) and "MSFT_lod" in n["extensions"]]
    assert len(carriers) == 2
    for node in carriers:
        lod = doc["nodes"][node["extensions"]["MSFT_lod"]["ids"][0]]
        assert lod["extensions"][EXT] == node["extensions"][EXT]  # each level at every instance
        assert {k: lod.get(k) for k in ("translation", "scale")} == {k: node.get(k) for k in ("translation", "scale")}
    # The scene's roots are the full-resolution instancing nodes, never their levels (the
    # writer once returned the last node appended, a level, as the root).
    roots = [doc["nodes"][i] for i in doc["scenes"][0]["nodes"]]
    assert sum(1 for n in roots if n in carriers) == 2
    assert not any("LOD" in n.get("name", "") for n in roots)


# --------------------------------------------------------------------------- the reader's checks


@pytest.mark.parametrize("edit, words", [
    (lambda d, a: a.update(ROTATION=a["TRANSLATION"]), "ROTATION must be VEC4"),
    (lambda d, a: d["accessors"][a["SCALE"]].update(count=3), "has 3 elements, ROTATION"),
    (lambda d, a: a.update(TRANSLATION=99), "accessor 99 does not exist"),
    (lambda d, a: a.clear(), "at least one attribute"),
])
def test_bad_instancing_is_one_line_error(tmp_path, edit, words):
    path = tmp_path / "bad.gltf"
    write_gltf(make_scene(3), path)
    doc = json.loads(path.read_text(encoding="utf-8"))
    node = next(i for i, n in enumerate(doc["nodes"]) if EXT in n.get("extensions", {}))
    edit(doc, doc["nodes"][node]["extensions"][EXT]["attributes"])
    path.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(PrepError) as info:
        read_gltf(path)
    message = str(info.value)
    assert words in message and f"nodes[{node}].extensions.{EXT}.attributes" in message, message
    assert "\n" not in message


# --------------------------------------------------------------------------- the renderer


def test_renderer_draws_every_instance_front_faces_out(files):
    from prep.render.scene import load_gltf

    for path in files.values():
        scene = load_gltf(path)
        assert scene.n_parts == 6 * 5 + 1  # six primitives per box, five boxes, the tetrahedron
        for batch in scene.batches:
            p = batch.positions.astype(np.float64)
            tri = batch.indices.reshape(-1, 3)
            geometric = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
            shading = batch.normals[tri].astype(np.float64).sum(axis=1)
            # counter-clockwise front faces where the normals point, mirrored box included
            assert (np.einsum("ij,ij->i", geometric, shading) > 0).all(), path.name


def test_renderer_pictures_match(files):
    from prep.render.api import render_file

    a = render_file(files["instanced"], size=(320, 240)).astype(int)
    b = render_file(files["plain"], size=(320, 240)).astype(int)
    diff = np.abs(a - b)
    print(f"max pixel difference {diff.max()}, pixels differing {(diff.max(axis=2) > 0).sum()}")
    assert (b != b[0, 0]).any(axis=2).mean() > 0.02  # something is drawn
    assert diff.max() <= 2, diff.max()


# --------------------------------------------------------------------------- three.js


def test_threejs_draws_every_instance(files, viewer):
    from PIL import Image

    reports = {k: viewer(p, p.with_suffix(".png")) for k, p in files.items()}
    inst, plain = reports["instanced"], reports["plain"]
    for rep in reports.values():
        assert not rep["page_errors"] and not rep["failed_requests"], rep
    # GLTFLoader swaps the node's meshes for InstancedMeshes that keep only the node's
    # association, not the mesh's: one per primitive and instancing node.
    doc = read_gltf(files["instanced"]).document
    carriers = [i for i, n in enumerate(doc["nodes"]) if EXT in n.get("extensions", {})]
    box = [(o["node"], o["instances"]) for o in inst["objects"] if o["node"] in carriers]
    assert sorted(box) == [(carriers[0], 4)] * 6 + [(carriers[1], 1)] * 6, box
    assert sum(o["instances"] for o in plain["objects"] if o["mesh_name"] == "Box") == 30
    assert inst["render_info"]["triangles"] == plain["render_info"]["triangles"] == 5 * 12 + 4
    np.testing.assert_allclose(inst["bounds"]["min"], plain["bounds"]["min"], atol=1e-6)
    np.testing.assert_allclose(inst["bounds"]["max"], plain["bounds"]["max"], atol=1e-6)
    a, b = (np.asarray(Image.open(files[k].with_suffix(".png")).convert("RGB"), dtype=int)
            for k in ("instanced", "plain"))
    diff = np.abs(a - b)
    print(f"three.js: max pixel difference {diff.max()}, pixels differing {(diff.max(axis=2) > 0).sum()}, "
          f"foreground {inst['image']['foreground_fraction']:.3f} / {plain['image']['foreground_fraction']:.3f}")
    assert inst["image"]["foreground_fraction"] > 0.02
    assert diff.max() <= 2, diff.max()
