"""Tests for prep.gltf.write (GLB writer) and prep.gltf.validate (Khronos validator harness).

In:  small synthetic Scenes built by hand with numpy (mm, linear RGBA).
Out: real .glb files in tmp_path, checked by the real Khronos glTF-Validator (node) and by
     reading them back with conftest.read_glb (float64 node transforms).
Units: scenes in mm; glTF read back in metres and compared in mm.

The validator is installed into <repo>/.tools on first use when node is present; the
tests skip only when node itself is missing.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import node_matrix, read_glb

from prep import __version__
from prep.gltf import validate
from prep.errors import PrepError
from prep.gltf.write import write_glb
from prep.mesh.part import Node, Part, Scene

GREY = (0.8, 0.8, 0.8, 1.0)
RED = (1.0, 0.0, 0.0, 1.0)
GREEN = (0.0, 0.5, 0.0, 1.0)
BLUE = (0.1, 0.2, 0.9, 1.0)
GLASS = (0.6, 0.8, 1.0, 0.25)


# --------------------------------------------------------------------------- validator


def assert_clean(validator, path, allow=()):
    """0 errors, 0 warnings, and no info/hint other than the codes in `allow`."""
    report = validator([path])[str(path)]
    messages = [m for m in report["messages"] if m["code"] not in allow]
    assert report["numErrors"] == 0 and report["numWarnings"] == 0 and not messages, \
        json.dumps(report["messages"], indent=1)[:4000]
    return report


# --------------------------------------------------------------------------- scenes


def make_part(name, positions, triangles, *, triangle_face=None, face_colors=None,
              color=None, normals=None) -> Part:
    positions = np.asarray(positions, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if triangle_face is None:
        triangle_face = np.zeros(len(triangles), dtype=np.int32)
    triangle_face = np.asarray(triangle_face, dtype=np.int32)
    n_faces = int(triangle_face.max()) + 1 if len(triangle_face) else 1
    if face_colors is None:
        face_colors = np.full((n_faces, 4), np.nan, dtype=np.float32)
    if normals is None:
        normals = vertex_normals(positions, triangles)
    vertex_face = np.zeros(len(positions), dtype=np.int32)
    vertex_face[triangles.reshape(-1)] = np.repeat(triangle_face, 3)
    return Part(name=name, positions=positions,
                normals=np.asarray(normals, dtype=np.float32),
                surface_uv=np.zeros((len(positions), 2)), vertex_face=vertex_face,
                triangles=triangles, triangle_face=triangle_face,
                face_colors=np.asarray(face_colors, dtype=np.float32),
                color=None if color is None else np.asarray(color, dtype=np.float32))


def vertex_normals(positions, triangles):
    a, b, c = (positions[triangles[:, k]] for k in range(3))
    fn = np.cross(b - a, c - a)
    n = np.zeros_like(positions)
    for k in range(3):
        np.add.at(n, triangles[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def cube_part(name="Куб", size=20.0, centre=(0.0, 0.0, 0.0), face_colors=None, color=None):
    """A cube with its own 4 vertices per face (as the tessellator emits), 6 B-rep faces."""
    h = size / 2
    quads = []  # each: 4 corners counter-clockwise seen from outside
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u, v = [(axis + 1) % 3, (axis + 2) % 3][:: int(sign)]
            corners = []
            for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = [0.0, 0.0, 0.0]
                p[axis], p[u], p[v] = sign * h, du * h, dv * h
                corners.append(p)
            quads.append(corners)
    positions = np.array(quads).reshape(-1, 3) + np.asarray(centre)
    triangles, triangle_face = [], []
    for f in range(6):
        o = 4 * f
        triangles += [(o, o + 1, o + 2), (o, o + 2, o + 3)]
        triangle_face += [f, f]
    part = make_part(name, positions, triangles, triangle_face=triangle_face,
                     face_colors=face_colors, color=color)
    assert (np.einsum("ij,ij->i", part.normals, part.positions - centre) > 0).all()  # outward
    return part


def tetra_part(name="Tetra", scale=10.0, offset=(0.0, 0.0, 0.0), color=None):
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * scale + offset
    triangles = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    return make_part(name, positions, triangles, triangle_face=[0, 1, 2, 3], color=color)


def strip_part(name, n_vertices, color=None):
    """A zig-zag triangle strip using exactly n_vertices distinct vertices."""
    i = np.arange(n_vertices)
    positions = np.stack([i * 0.01, (i % 2) * 1.0, np.zeros(n_vertices)], axis=1)
    k = np.arange(n_vertices - 2)
    tris = np.stack([k, k + 1, k + 2], axis=1)
    tris[1::2] = tris[1::2][:, [1, 0, 2]]  # keep the winding consistent along the strip
    return make_part(name, positions, tris, color=color)


def translation(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def rotation_z(degrees):
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def single(part, matrix=None, name="instance") -> Scene:
    node = Node(name=name, matrix=np.eye(4) if matrix is None else matrix, part=0)
    return Scene(source="synthetic.step", nodes=(node,), roots=(0,), parts=(part,))


# --------------------------------------------------------------------------- reading back


def accessor(doc, binary, index):
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = {5126: "<f4", 5123: "<u2", 5125: "<u4"}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    assert start % 4 == 0
    arr = np.frombuffer(binary, dtype=dtype, count=acc["count"] * width, offset=start)
    return arr.reshape(-1, width) if width > 1 else arr


def glb_placements(doc):
    """[(world matrix in m, mesh index, node index)] in depth-first preorder."""
    out = []
    stack = [(r, np.eye(4)) for r in reversed(doc["scenes"][doc.get("scene", 0)].get("nodes", []))]
    while stack:
        i, parent = stack.pop()
        node = doc["nodes"][i]
        world = parent @ node_matrix(node)
        if "mesh" in node:
            out.append((world, node["mesh"], i))
        for c in reversed(node.get("children", [])):
            stack.append((c, world))
    return out


def scene_placements(scene):
    """[(world matrix in mm, part index)] in depth-first preorder."""
    out = []
    stack = [(r, np.eye(4)) for r in reversed(scene.roots)]
    while stack:
        i, parent = stack.pop()
        node = scene.nodes[i]
        world = parent @ node.matrix
        if node.part is not None:
            out.append((world, node.part))
        for c in reversed(node.children):
            stack.append((c, world))
    return out


def resolved_colors(part):
    colors = part.face_colors[part.triangle_face].astype(np.float64)
    fallback = GREY if part.color is None else part.color
    colors[~np.isfinite(colors).all(axis=1)] = fallback
    return colors


def check_geometry(path, scene, tol_mm=1e-4):
    """Every placed, non-degenerate triangle comes back in the right place and colour.

    Returns the largest corner error in mm.
    """
    doc, binary = read_glb(path)
    got, want = glb_placements(doc), scene_placements(scene)
    assert len(got) == len(want)
    worst = 0.0
    mesh_of_part = {}
    for (world_m, mesh_index, _), (world_mm, part_index) in zip(got, want):
        assert mesh_of_part.setdefault(part_index, mesh_index) == mesh_index
        part = scene.parts[part_index]
        t = part.triangles
        keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])
        colors = resolved_colors(part)
        mesh = doc["meshes"][mesh_index]
        assert mesh.get("name", "") == part.name
        n_tris = 0
        for prim in mesh["primitives"]:
            factor = doc["materials"][prim["material"]]["pbrMetallicRoughness"]["baseColorFactor"]
            mine = keep & (np.abs(colors - factor).max(axis=1) < 1e-6)
            expected = part.positions[t[mine]].reshape(-1, 3)
            expected = (world_mm[:3, :3] @ expected.T).T + world_mm[:3, 3]
            pos = accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
            idx = accessor(doc, binary, prim["indices"]).astype(np.int64)
            corners = pos[idx]
            corners_mm = ((world_m[:3, :3] @ corners.T).T + world_m[:3, 3]) * 1000.0
            assert corners_mm.shape == expected.shape
            err = _triangle_set_error(corners_mm.reshape(-1, 9), expected.reshape(-1, 9))
            worst = max(worst, err)
            n_tris += len(idx) // 3
        assert n_tris == int(keep.sum())
    assert worst < tol_mm, worst
    return worst


def _triangle_set_error(got: np.ndarray, want: np.ndarray) -> float:
    """The largest corner coordinate error (mm) between two sets of triangles, (T, 9) each
    (three corners in order), in whatever order each set lists them: every triangle of
    each is paired with the nearest of the other by the largest of its nine coordinate
    differences, so a triangle comes back only with its corners in their order (winding).
    The writer puts a primitive's triangles in vertex-cache order, not the part's."""
    from scipy.spatial import cKDTree

    if not len(want):
        return 0.0
    there = cKDTree(want).query(got, p=np.inf)[0].max()
    back = cKDTree(got).query(want, p=np.inf)[0].max()
    return float(max(there, back))


# --------------------------------------------------------------------------- tests: writer


def test_cube_face_colours_become_materials(validator, tmp_path):
    face_colors = np.full((6, 4), np.nan, dtype=np.float32)
    face_colors[0] = face_colors[1] = RED
    face_colors[2] = GREEN
    face_colors[4] = GLASS  # faces 3 and 5 take the part colour
    scene = single(cube_part(face_colors=face_colors, color=BLUE))
    path = tmp_path / "cube.glb"
    counts = write_glb(scene, path)

    assert_clean(validator, path)
    check_geometry(path, scene)
    doc, binary = read_glb(path)
    assert counts["total"] == path.stat().st_size
    assert counts["POSITION"] == counts["NORMAL"] == 24 * 12  # each face vertex used once
    assert counts["indices"] == 36 * 2
    assert doc["asset"]["version"] == "2.0"
    assert doc["asset"]["generator"] == f"prep {__version__}"
    assert "extensionsUsed" not in doc

    mats = doc["materials"]
    factors = [m["pbrMetallicRoughness"]["baseColorFactor"] for m in mats]
    assert len(mats) == 4 and len(doc["meshes"][0]["primitives"]) == 4
    np.testing.assert_allclose(factors, [RED, GREEN, BLUE, GLASS], atol=1e-7)  # first use
    for m, f in zip(mats, factors):
        pbr = m["pbrMetallicRoughness"]
        assert pbr["metallicFactor"] == 0 and pbr["roughnessFactor"] == 0.5
        assert m.get("alphaMode", "OPAQUE") == ("BLEND" if f[3] < 1 else "OPAQUE")
    assert [m["name"] for m in mats] == ["#ff0000", "#00bc00", "#597cf3", "#cbe7ff40"]
    assert doc["meshes"][0]["name"] == "Куб"
    for prim in doc["meshes"][0]["primitives"]:
        pos = doc["accessors"][prim["attributes"]["POSITION"]]
        data = accessor(doc, binary, prim["attributes"]["POSITION"])
        assert pos["min"] == data.min(axis=0).tolist() and pos["max"] == data.max(axis=0).tolist()
        assert doc["accessors"][prim["indices"]]["componentType"] == 5123  # uint16 fits
        normals = accessor(doc, binary, prim["attributes"]["NORMAL"])
        assert np.abs(np.linalg.norm(normals, axis=1) - 1).max() < 1e-6


def test_part_without_any_colour_is_neutral_grey(validator, tmp_path):
    path = tmp_path / "grey.glb"
    write_glb(single(tetra_part()), path)
    assert_clean(validator, path)
    doc, _ = read_glb(path)
    np.testing.assert_allclose(
        doc["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"], GREY, atol=1e-7)
    assert len(doc["materials"]) == 1 and "alphaMode" not in doc["materials"][0]


def test_instancing_four_rotated_nodes_share_one_mesh(validator, tmp_path):
    body = cube_part("Корпус", size=40.0, centre=(5.0, 0.0, 0.0), color=RED)
    nodes = [Node("Сборка «Узел-1»", translation(100.0, 200.0, 300.0), children=(1, 2, 3, 4))]
    for k in range(4):
        m = rotation_z(90.0 * k + 30.0) @ translation(500.0, 0.0, 0.0)
        nodes.append(Node(f"Корпус:{k + 1}", m, part=0))
    scene = Scene("asm.step", tuple(nodes), (0,), (body,))
    path = tmp_path / "asm.glb"
    write_glb(scene, path)

    assert_clean(validator, path)
    check_geometry(path, scene)
    doc, _ = read_glb(path)
    assert len(doc["meshes"]) == 1 and doc["meshes"][0]["name"] == "Корпус"
    leaves = [n for n in doc["nodes"] if "mesh" in n]
    assert [n["mesh"] for n in leaves] == [0, 0, 0, 0]
    assert [n["name"] for n in leaves] == ["Корпус:1", "Корпус:2", "Корпус:3", "Корпус:4"]
    assert doc["nodes"][0]["name"] == "Сборка «Узел-1»"
    assert doc["nodes"][0]["children"] == [1, 2, 3, 4]
    assert doc["scenes"][0]["nodes"] == [0]
    assert all("rotation" in n and "matrix" not in n for n in leaves)
    assert np.allclose(doc["nodes"][0]["translation"], [0.1, 0.2, 0.3])
    # UTF-8 stored as such, not as \u escapes
    assert "Корпус".encode() in path.read_bytes()


def test_part_4m_from_origin_keeps_micrometre_detail(validator, tmp_path):
    # A 0.01 mm grid of 0.001 mm-spaced points near x = 4000 mm: plain float32 metres would
    # be off by up to 0.24 µm there; relative to the part origin it must stay < 0.1 µm.
    n = 11
    gx, gy = np.meshgrid(np.arange(n) * 0.001, np.arange(n) * 0.001, indexing="ij")
    positions = np.stack([4000.0003 + gx.ravel(), -2500.0007 + gy.ravel(),
                          np.full(n * n, 1234.5678)], axis=1)
    quads = [(i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1)
             for i in range(n - 1) for j in range(n - 1)]
    tris = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    part = make_part("Деталь далеко", positions, tris, color=GREEN)
    naive = np.abs((positions * 1e-3).astype(np.float32).astype(np.float64) * 1e3 - positions)
    assert naive.max() > 1e-4  # the test would catch storing absolute float32 metres

    scene = single(part, translation(10.0, 20.0, 30.0))
    path = tmp_path / "far.glb"
    write_glb(scene, path)
    assert_clean(validator, path)
    worst = check_geometry(path, scene, tol_mm=1e-4)
    assert worst < 1e-5, worst
    doc, _ = read_glb(path)
    t = np.array(doc["nodes"][0]["translation"]) * 1000
    np.testing.assert_allclose(t, [4010.0, -2480.0, 1265.0])  # origin on the 1 mm grid


def test_index_width_uint16_up_to_65535_vertices_then_uint32(validator, tmp_path):
    small = strip_part("Лента 65535", 65535, color=RED)
    big = strip_part("Лента 65536", 65536, color=RED)
    nodes = (Node("a", np.eye(4), part=0), Node("b", translation(0, 10, 0), part=1))
    scene = Scene("strips.step", nodes, (0, 1), (small, big))
    path = tmp_path / "strips.glb"
    counts = write_glb(scene, path)

    assert_clean(validator, path)
    check_geometry(path, scene)
    doc, binary = read_glb(path)
    kinds = [doc["accessors"][m["primitives"][0]["indices"]]["componentType"]
             for m in doc["meshes"]]
    assert kinds == [5123, 5125]
    assert counts["indices"] == 65533 * 3 * 2 + 65534 * 3 * 4
    assert len(doc["materials"]) == 1  # one material for one colour across the file
    idx = accessor(doc, binary, doc["meshes"][0]["primitives"][0]["indices"])
    assert idx.max() == 65534


def test_degenerate_triangles_dropped_and_bad_normals_fixed(validator, tmp_path):
    positions = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0], [5, 5, 0],
                          [99, 99, 99]], float)  # the last vertex is used only by degenerates
    tris = [(0, 1, 2), (1, 3, 2), (0, 0, 1), (2, 5, 5), (4, 4, 4), (1, 3, 4)]
    normals = np.array([[0, 0, 0], [0, 0, 5], [np.nan, 0, 1], [np.inf, 0, 0],
                        [0, 0, 1e-30], [0, 0, 0]], float)
    part = make_part("Плоскость", positions, tris, normals=normals, color=BLUE)
    scene = single(part)
    path = tmp_path / "degenerate.glb"
    write_glb(scene, path)

    # no ACCESSOR_INDEX_TRIANGLE_DEGENERATE info either: they were dropped
    assert_clean(validator, path)
    check_geometry(path, scene)
    doc, binary = read_glb(path)
    prim = doc["meshes"][0]["primitives"][0]
    assert doc["accessors"][prim["indices"]]["count"] == 9
    assert doc["accessors"][prim["attributes"]["POSITION"]]["count"] == 5  # vertex 5 unused
    normals_out = accessor(doc, binary, prim["attributes"]["NORMAL"])
    np.testing.assert_allclose(normals_out, np.tile([0.0, 0.0, 1.0], (5, 1)), atol=1e-7)


def test_part_with_only_degenerate_triangles_writes_no_mesh(validator, tmp_path):
    part = make_part("Пусто", np.zeros((3, 3)), [(0, 0, 1), (1, 2, 2)], color=RED)
    other = tetra_part("Tetra", color=GREEN)
    nodes = (Node("root", np.eye(4), children=(1, 2)), Node("empty", np.eye(4), part=0),
             Node("tetra", np.eye(4), part=1))
    scene = Scene("x.step", nodes, (0,), (part, other))
    path = tmp_path / "empty.glb"
    write_glb(scene, path)
    assert_clean(validator, path, allow=("NODE_EMPTY",))
    doc, _ = read_glb(path)
    assert len(doc["meshes"]) == 1 and len(doc["materials"]) == 1  # red is unused
    assert "mesh" not in doc["nodes"][1] and doc["nodes"][1]["name"] == "empty"


def test_unreferenced_parts_are_not_written(validator, tmp_path):
    scene = Scene("x.step", (Node("only", np.eye(4), part=1),), (0,),
                  (cube_part("unused", color=RED), tetra_part("used", color=GREEN)))
    path = tmp_path / "unref.glb"
    write_glb(scene, path)
    assert_clean(validator, path)  # UNUSED_OBJECT would show up as an info
    doc, _ = read_glb(path)
    assert [m["name"] for m in doc["meshes"]] == ["used"] and len(doc["materials"]) == 1


def test_mirror_and_scale_transforms(validator, tmp_path):
    mirror = np.diag([1.0, -1.0, 1.0, 1.0]) @ translation(0, 50, 0)
    scaled = rotation_z(45) @ np.diag([2.0, 3.0, 0.5, 1.0])
    uniform = translation(0, 0, -70) @ np.diag([0.5, 0.5, 0.5, 1.0])
    nodes = (Node("mirror", mirror, part=0), Node("axis scale", scaled, part=0),
             Node("uniform", uniform, part=0))
    scene = Scene("m.step", nodes, (0, 1, 2), (tetra_part(color=RED),))
    path = tmp_path / "mirror.glb"
    write_glb(scene, path)
    assert_clean(validator, path)
    check_geometry(path, scene)
    doc, _ = read_glb(path)
    assert doc["nodes"][0]["scale"] == [1.0, -1.0, 1.0] and "rotation" not in doc["nodes"][0]
    assert np.allclose(doc["nodes"][1]["scale"], [2, 3, 0.5])
    assert doc["nodes"][2]["scale"] == [0.5, 0.5, 0.5]
    assert not any("matrix" in n for n in doc["nodes"])


@pytest.mark.parametrize("matrix, words", [
    (np.array([[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float), "sheared"),
    (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.1, 1]], float), "projective"),
    (np.diag([1.0, 0.0, 1.0, 1.0]), "singular"),
    (np.full((4, 4), np.nan), "non-finite"),
])
def test_untransferable_transforms_raise_one_line_prep_error(tmp_path, matrix, words):
    path = tmp_path / "bad.glb"
    with pytest.raises(PrepError) as info:
        write_glb(single(tetra_part(), matrix, name="Узел"), path)
    message = str(info.value)
    assert words in message and "Узел" in message and "\n" not in message
    assert list(tmp_path.iterdir()) == []


def test_nearly_orthonormal_cad_rotation_is_snapped(validator, tmp_path):
    m = rotation_z(37.0)
    m[:3, :3] = np.round(m[:3, :3], 6)  # direction cosines written with 6 decimals
    scene = single(tetra_part(), m)
    path = tmp_path / "snapped.glb"
    write_glb(scene, path)
    assert_clean(validator, path)
    check_geometry(path, scene, tol_mm=1e-4)


def test_shared_subassembly_and_part_with_children(validator, tmp_path):
    # node 1 (a sub-assembly) is a child of both 0 and 3: glTF needs it written twice.
    # node 2 places a part and has a child of its own.
    nodes = (
        Node("Left", translation(-100, 0, 0), children=(1,)),
        Node("Sub", rotation_z(90), children=(2,)),
        Node("Holder", translation(0, 30, 0), children=(4,), part=0),
        Node("Right", translation(100, 0, 0), children=(1,)),
        Node("Screw", translation(0, 0, 15), part=1),
    )
    parts = (cube_part("Holder part", centre=(3.0, 4.0, 5.0), color=RED),
             tetra_part("Screw part", color=GREEN))
    scene = Scene("dag.step", nodes, (0, 3), parts)
    path = tmp_path / "dag.glb"
    write_glb(scene, path)
    assert_clean(validator, path)
    check_geometry(path, scene)
    doc, _ = read_glb(path)
    names = [n.get("name") for n in doc["nodes"]]
    assert names == ["Left", "Sub", "Holder", "Holder part", "Screw",
                     "Right", "Sub", "Holder", "Holder part", "Screw"]
    assert [n.get("mesh") for n in doc["nodes"]] == [None, None, None, 0, 1] * 2
    assert doc["nodes"][2]["children"] == [3, 4]  # the mesh carrier, then the real child


def test_extras_go_into_asset_extras(validator, tmp_path):
    scene = Scene("e.step", (Node("n", np.eye(4), part=0),), (0,), (tetra_part(),),
                  extras={"source": "e.step", "tolerance_mm": 0.1, "overridden": 1})
    path = tmp_path / "extras.glb"
    write_glb(scene, path, extras={"overridden": 2, "ключ": ["значение", None, True]})
    assert_clean(validator, path)
    doc, _ = read_glb(path)
    assert doc["asset"]["extras"] == {"source": "e.step", "tolerance_mm": 0.1, "overridden": 2,
                                      "ключ": ["значение", None, True]}
    assert "extras" not in doc["scenes"][0]

    with pytest.raises(PrepError, match="JSON"):
        write_glb(scene, tmp_path / "bad.glb", extras={"when": object()})
    with pytest.raises(PrepError, match="JSON"):
        write_glb(scene, tmp_path / "bad.glb", extras={"nan": float("nan")})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["extras.glb"]


def test_no_extras_no_extras_key(tmp_path):
    path = tmp_path / "plain.glb"
    write_glb(single(tetra_part()), path)
    doc, _ = read_glb(path)
    assert "extras" not in doc["asset"]


def test_same_scene_gives_identical_bytes(tmp_path):
    def build():
        face_colors = np.full((6, 4), np.nan, dtype=np.float32)
        face_colors[2] = GLASS
        nodes = (Node("Сборка", translation(1, 2, 3), children=(1, 2)),
                 Node("a", rotation_z(33.3), part=0), Node("b", translation(4000, 0, 0), part=1))
        return Scene("d.step", nodes, (0,), (cube_part(face_colors=face_colors, color=RED),
                                             tetra_part()), extras={"b": 1, "a": [1, 2]})

    a, b = tmp_path / "a.glb", tmp_path / "b.glb"
    write_glb(build(), a)
    write_glb(build(), b)
    first = a.read_bytes()
    assert first == b.read_bytes()
    write_glb(build(), a)  # overwriting gives the same bytes too
    assert a.read_bytes() == first
    assert len(first) % 4 == 0


def test_scene_without_nodes_is_valid(validator, tmp_path):
    path = tmp_path / "nothing.glb"
    counts = write_glb(Scene("empty.step", (), (), ()), path)
    assert_clean(validator, path)
    assert counts["POSITION"] == counts["NORMAL"] == counts["indices"] == 0
    doc, binary = read_glb(path)
    assert binary == b"" and "buffers" not in doc and "meshes" not in doc


def test_trimesh_reads_the_file(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    scene = single(cube_part(size=1000.0, centre=(2000.0, 0, 0), color=RED))
    path = tmp_path / "cube.glb"
    write_glb(scene, path)
    loaded = trimesh.load(path, force="scene")
    np.testing.assert_allclose(loaded.bounds, [[1.5, -0.5, -0.5], [2.5, 0.5, 0.5]], atol=1e-6)


# --------------------------------------------------------------------------- tests: atomicity


def leftovers(directory):
    return sorted(p.name for p in Path(directory).iterdir())


def test_missing_directory_is_a_prep_error(tmp_path):
    path = tmp_path / "no" / "such" / "dir" / "x.glb"
    with pytest.raises(PrepError) as info:
        write_glb(single(tetra_part()), path)
    assert "does not exist" in str(info.value) and "\n" not in str(info.value)
    assert leftovers(tmp_path) == []


def test_output_path_that_is_a_directory(tmp_path):
    (tmp_path / "out.glb").mkdir()
    with pytest.raises(PrepError, match="directory"):
        write_glb(single(tetra_part()), tmp_path / "out.glb")
    assert leftovers(tmp_path) == ["out.glb"] and (tmp_path / "out.glb").is_dir()


def test_invalid_scene_leaves_existing_file_alone(tmp_path):
    path = tmp_path / "x.glb"
    path.write_bytes(b"previous")
    bad_part_ref = Scene("x", (Node("n", np.eye(4), part=7),), (0,), (tetra_part(),))
    with pytest.raises(AssertionError):
        write_glb(bad_part_ref, path)
    cycle = Scene("x", (Node("a", np.eye(4), children=(1,)), Node("b", np.eye(4), children=(0,))),
                  (0,), ())
    with pytest.raises(AssertionError):
        write_glb(cycle, path)
    assert path.read_bytes() == b"previous" and leftovers(tmp_path) == ["x.glb"]


@pytest.mark.parametrize("where", ["fsync", "replace", "interrupt"])
def test_failure_while_writing_removes_the_temp_file(tmp_path, monkeypatch, where):
    import prep.gltf.write

    path = tmp_path / "x.glb"
    path.write_bytes(b"previous")
    seen = []

    def fail(*args):
        seen.append(leftovers(tmp_path))  # the temp file exists at this point
        if where == "interrupt":
            raise KeyboardInterrupt
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(prep.gltf.write.os, "replace" if where == "replace" else "fsync", fail)
    expected = KeyboardInterrupt if where == "interrupt" else PrepError
    with pytest.raises(expected) as info:
        write_glb(single(tetra_part()), path)
    monkeypatch.undo()
    assert len(seen) == 1 and len(seen[0]) == 2 and seen[0][0].endswith(".tmp")
    if expected is PrepError:
        assert "No space left on device" in str(info.value)
    assert path.read_bytes() == b"previous" and leftovers(tmp_path) == ["x.glb"]


def test_written_file_permissions_follow_umask(tmp_path):
    old = os.umask(0o022)
    try:
        write_glb(single(tetra_part()), tmp_path / "x.glb")
    finally:
        os.umask(old)
    assert (tmp_path / "x.glb").stat().st_mode & 0o777 == 0o644


# --------------------------------------------------------------------------- tests: validator


def test_validator_reports_problems(validator, tmp_path):
    good = tmp_path / "good.glb"
    write_glb(single(tetra_part()), good)
    data = bytearray(good.read_bytes())
    broken = tmp_path / "broken.glb"
    broken.write_bytes(bytes(data[:-8]))  # truncated BIN chunk
    text = tmp_path / "text.glb"
    text.write_text("not a glTF")
    missing = tmp_path / "missing.glb"

    reports = validator([good, broken, text, missing])
    assert list(reports) == [str(good), str(broken), str(text), str(missing)]
    assert reports[str(good)]["numErrors"] == 0
    assert reports[str(good)]["validator"] == validate.pinned_version()
    assert reports[str(good)]["info"]["generator"] == f"prep {__version__}"
    for p, code in ((broken, None), (text, "VALIDATOR_REJECTED"), (missing, "IO_ERROR")):
        r = reports[str(p)]
        assert r["numErrors"] >= 1, r
        if code:
            assert r["messages"][0]["code"] == code


def test_validator_unavailable_without_node(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # an empty directory: no node here
    assert not validate.validator_available()
    assert "node" in validate.validator_problem()
    with pytest.raises(PrepError, match="node"):
        validate.validate_gltf([tmp_path / "x.glb"])


def test_validator_dir_override(validator, monkeypatch, tmp_path):
    monkeypatch.setenv(validate.ENV_DIR, str(tmp_path))
    assert "holds no gltf-validator" in validate.validator_problem()
    with pytest.raises(PrepError, match="holds no gltf-validator"):
        validate.validate_gltf([tmp_path / "x.glb"])
    # an install prefix like .tools, its node_modules, or the package folder itself
    for d in (validate.TOOLS_DIR, validate.TOOLS_DIR / "node_modules",
              validate.TOOLS_DIR / "node_modules" / "gltf-validator"):
        monkeypatch.setenv(validate.ENV_DIR, str(d))
        assert validate.validator_available(), d


def test_many_rotations_round_trip(validator, tmp_path):
    # Every branch of the quaternion extraction: random rotations, half turns about each
    # axis and a diagonal, mirrors, mixed with scale.
    rng = np.random.default_rng(7)
    matrices = []
    for _ in range(40):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        m = np.eye(4)
        m[:3, :3] = q * rng.choice([0.5, 1.0, 2.0], size=3)
        m[:3, 3] = rng.uniform(-5000, 5000, size=3)
        matrices.append(m)
    for axis in (np.eye(3).tolist() + [[1.0, 1.0, 1.0]]):
        a = np.asarray(axis) / np.linalg.norm(axis)
        m = np.eye(4)
        m[:3, :3] = 2 * np.outer(a, a) - np.eye(3)  # 180 degrees about a
        matrices.append(m)
    nodes = tuple(Node(f"n{i}", m, part=0) for i, m in enumerate(matrices))
    scene = Scene("r.step", nodes, tuple(range(len(nodes))), (cube_part(color=RED),))
    path = tmp_path / "rotations.glb"
    write_glb(scene, path)
    assert_clean(validator, path)
    check_geometry(path, scene, tol_mm=1e-4)


def test_texcoords_and_tangents_only_where_the_part_has_them(validator, tmp_path):
    """TEXCOORD_0 (VEC2) and TANGENT (VEC4) are written for a part that carries them, and
    pass the validator: tangents unit, orthogonal to the written normals (a tangent given
    slightly off is projected), w exactly +-1. A part without them writes neither."""
    import dataclasses

    plain = cube_part("plain")
    n = len(plain.positions)
    uv = (plain.positions[:, :2] / 7.0).astype(np.float32)
    rng = np.random.default_rng(3)
    t = np.cross(plain.normals, [0.3, 0.5, 0.8]) + 0.01 * rng.standard_normal((n, 3))
    w = np.where(np.arange(n) % 2, -1.0, 1.0)[:, None] * 0.999
    tangent = np.hstack([t, w]).astype(np.float32)
    rich = dataclasses.replace(plain, name="rich", texcoord=uv, tangent=tangent)
    for part, has in ((rich, True), (plain, False)):
        path = tmp_path / f"{part.name}.glb"
        sizes = write_glb(single(part), path)
        # Infos only: the plain material has no normal texture to use them yet (the
        # material presets that sample textures write one).
        assert_clean(validator, path, allow=("UNUSED_MESH_TANGENT", "UNUSED_OBJECT") if has else ())
        doc, binary = read_glb(path)
        for prim in doc["meshes"][0]["primitives"]:
            attrs = prim["attributes"]
            assert ("TEXCOORD_0" in attrs) == has and ("TANGENT" in attrs) == has
            if not has:
                continue
            nrm = accessor(doc, binary, attrs["NORMAL"]).astype(np.float64)
            tan = accessor(doc, binary, attrs["TANGENT"]).astype(np.float64)
            tex = accessor(doc, binary, attrs["TEXCOORD_0"])
            assert doc["accessors"][attrs["TANGENT"]]["type"] == "VEC4"
            assert np.abs(np.linalg.norm(tan[:, :3], axis=1) - 1).max() < 1e-6
            assert np.abs(np.einsum("ij,ij->i", tan[:, :3], nrm)).max() < 1e-6
            assert set(np.unique(tan[:, 3])) <= {-1.0, 1.0}
            assert tex.shape[1] == 2 and np.isfinite(tex).all()
        assert (sizes["TEXCOORD_0"] > 0) == has and (sizes["TANGENT"] > 0) == has
