"""Vertex-cache and vertex-fetch order of what `prep.gltf.write` writes (issue 16).

In:  sample_cad/rim.step at 0.1 mm, the wheel assembly at 0.5 mm with levels (0.5, 0.1), the
     gearbox at the default tolerance (small faceted parts), all through `prep.convert`; and
     the wheel assembly's rim with its faces in three colours, so one part writes three
     primitives over shared vertices, with its levels rebuilt (`prep.mesh.lod.build_lods`).
     Each is written with _DEVIATION (`Scene.deviation_attribute`) and its `MeshLayout`s.
Out: assertions, from the GLB's own bytes: the vertex-cache misses per triangle (ACMR) of
     every primitive and level under a 16-entry FIFO, simulated here, not by meshoptimizer;
     every primitive writes its part's triangles (the same position triples, each corner in
     its place) and each level its level's; vertices numbered in first use; NORMAL,
     TEXCOORD_0, TANGENT, _DEVIATION and `MeshLayout.triangles` following the new order;
     levels sharing the full primitive's vertex accessors; byte-identical rewrites; the
     Khronos validator's 0 errors and 0 warnings.
Units: ACMR in vertex transforms per triangle; positions as the file holds them (float32 m,
     part frame relative to `MeshLayout.origin_mm`); _DEVIATION in mm.
"""

from __future__ import annotations

import dataclasses
import pickle
from collections import deque

import numpy as np
import pytest
from conftest import RIM, SAMPLES, WHEELS, assert_valid, read_glb

from prep.gltf.write import DEVIATION, DEVIATION_UNMEASURED, primitive_keys, write_glb

CACHE = 16  # entries of the simulated post-transform cache (FIFO)
GOAL = 0.75  # misses per triangle, issue 16
# No order misses less than once per vertex it uses: that floor, vertices / triangles, is
# 0.50-0.57 on the samples' smooth parts, where the goal holds. Where borders multiply the
# vertices (a simplified level's locked border and its fans, a part split into many
# primitives) it is 0.62-0.69, and meshoptimizer's order leaves 0.07-0.15 reloads per
# triangle over it (0.75-0.78 in all); on faceted parts (hard edges split every vertex)
# it is over 1, and the order comes within 3 % of it. The mesher's order misses 1.1-2.2.
RELOADS = 0.15
NEAR_FLOOR = 1.05
_COMPONENTS = {5123: "<u2", 5125: "<u4", 5126: "<f4"}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _accessor(doc: dict, binary: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    width = _WIDTH[acc["type"]]
    data = np.frombuffer(binary, dtype=_COMPONENTS[acc["componentType"]], count=acc["count"] * width,
                         offset=view.get("byteOffset", 0) + acc.get("byteOffset", 0))
    return data.reshape(acc["count"], width) if width > 1 else data


def fifo_acmr(indices: np.ndarray, size: int = CACHE) -> float:
    """Vertex transforms per triangle of an index buffer drawn through a FIFO cache of
    `size` entries: a hit leaves the cache as it is, a miss pushes out the oldest entry."""
    fifo: deque[int] = deque()
    held: set[int] = set()
    misses = 0
    for v in indices.tolist():
        if v in held:
            continue
        misses += 1
        fifo.append(v)
        held.add(v)
        if len(fifo) > size:
            held.discard(fifo.popleft())
    return misses / (len(indices) // 3)


def _sorted_rows(rows: np.ndarray) -> np.ndarray:
    return rows[np.lexsort(rows.T[::-1])]


def _nondegenerate(tris: np.ndarray) -> np.ndarray:
    return (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])


def _groups_in_order(part, tris: np.ndarray, faces: np.ndarray) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Of `part`'s triangles `tris` (B-rep faces `faces`): (the primitive groups in order of
    first appearance among the non-degenerate ones, the primitives' order; the group of
    each non-degenerate triangle; which are non-degenerate)."""
    keep = _nondegenerate(tris)
    group = primitive_keys(part)[1][faces[keep]]
    _, first = np.unique(group, return_index=True)
    return [int(group[i]) for i in np.sort(first)], group, keep


def _frame(part, origin_mm: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(k, 9) float32: the triangles' corners as POSITION holds them (m, relative to the
    part origin), corner after corner."""
    return ((np.asarray(part.positions)[tris] - origin_mm) * 1e-3).astype("<f4").reshape(-1, 9)


def _recoloured(part):
    """`part` with its faces in three colours (by face index), so that it writes three
    primitives whose vertex sets overlap where faces of two colours meet."""
    colours = np.array([[0.8, 0.1, 0.1, 1.0], [0.1, 0.8, 0.1, 1.0], [0.1, 0.1, 0.8, 1.0]], dtype=np.float32)
    return dataclasses.replace(part, face_colors=colours[np.arange(part.n_faces) % 3])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """name -> (scene as written, GLB path, MeshLayouts, byte counts) of each case."""
    import prep
    from prep.mesh.lod import build_lods

    out = tmp_path_factory.mktemp("vertex_order")
    scenes = {
        "rim": prep.convert(str(RIM), chord_tolerance_mm=0.1).scene,
        "wheels": prep.convert(str(WHEELS), chord_tolerance_mm=0.5, lods=[0.5, 0.1]).scene,
        "gearbox": prep.convert(str(SAMPLES / "gearbox.step")).scene,
    }
    wheels = scenes["wheels"]
    k = next(i for i, p in enumerate(wheels.parts) if p.name == "rim")
    rim3 = _recoloured(wheels.parts[k])
    levels = tuple((level, info.screen_coverage) for level, info in build_lods(rim3, (0.5, 0.1)))
    scenes["rim3"] = dataclasses.replace(
        wheels, parts=wheels.parts[:k] + (rim3,) + wheels.parts[k + 1:],
        part_lods=wheels.part_lods[:k] + (levels,) + wheels.part_lods[k + 1:])
    res = {}
    for name, scene in scenes.items():
        # Float attributes: this file compares the written order with the part's own values
        # (tests/test_delivery.py checks the quantized and compressed files).
        scene = dataclasses.replace(scene, deviation_attribute=True, quantize=False)
        layout: list = []
        path = out / f"{name}.glb"
        counts = write_glb(scene, path, layout=layout)
        res[name] = (scene, path, layout, counts)
    return res


def _levels(doc: dict, mesh: int) -> list[int]:
    """The glTF meshes of `mesh`'s levels, coarser ones later (MSFT_lod of a node drawing it)."""
    for node in doc["nodes"]:
        if node.get("mesh") == mesh:
            ids = node.get("extensions", {}).get("MSFT_lod", {}).get("ids", [])
            return [doc["nodes"][i]["mesh"] for i in ids]
    return []


def test_vertex_cache_misses_per_triangle(files):
    """ACMR (FIFO 16) of every primitive and level: the goal, or near the floor of one miss
    per vertex where that leaves a 16-entry cache no room for it (see RELOADS)."""
    over = []
    for name, (_, path, layout, _) in files.items():
        doc, binary = read_glb(path)
        for m in layout:
            for mesh in [m.mesh] + _levels(doc, m.mesh):
                for p, prim in enumerate(doc["meshes"][mesh]["primitives"]):
                    idx = _accessor(doc, binary, prim["indices"]).astype(np.int64)
                    acmr = fifo_acmr(idx)
                    floor = len(np.unique(idx)) / (len(idx) // 3)
                    limit = max(GOAL, floor + RELOADS, NEAR_FLOOR * floor)
                    if acmr > limit:
                        over.append((name, doc["meshes"][mesh].get("name"), p, round(acmr, 3), round(floor, 3)))
    assert not over, f"(case, mesh, primitive, ACMR, floor) over the limit: {over}"


def test_smooth_parts_meet_the_goal(files):
    """Every full-resolution primitive of the rim and the wheel assembly, at most GOAL."""
    for name in ("rim", "wheels"):
        _, path, layout, _ = files[name]
        doc, binary = read_glb(path)
        for m in layout:
            for prim in doc["meshes"][m.mesh]["primitives"]:
                acmr = fifo_acmr(_accessor(doc, binary, prim["indices"]))
                assert acmr <= GOAL, (name, m.name, acmr)


def test_each_primitive_writes_its_parts_triangles(files):
    """Per primitive, the same triangles as the part's of its colour and material, as
    position triples with each corner in its place (so the winding too), each once; and
    `MeshLayout.triangles` names, for every written triangle, the part's that it is."""
    for name, (scene, path, layout, _) in files.items():
        doc, binary = read_glb(path)
        assert len(layout) == len({m.part for m in layout})
        for m in layout:
            part = scene.parts[m.part]
            tris = np.asarray(part.triangles)
            order, group, keep = _groups_in_order(part, tris, np.asarray(part.triangle_face))
            prims = doc["meshes"][m.mesh]["primitives"]
            assert len(prims) == len(order)
            written = []
            for g, prim in zip(order, prims):
                pos = _accessor(doc, binary, prim["attributes"]["POSITION"])
                idx = _accessor(doc, binary, prim["indices"]).astype(np.int64).reshape(-1, 3)
                got = pos[idx].reshape(-1, 9)
                want = _frame(part, m.origin_mm, tris[keep][group == g])
                np.testing.assert_array_equal(_sorted_rows(got), _sorted_rows(want), err_msg=f"{name} {m.name}")
                written.append(got)
            np.testing.assert_array_equal(np.sort(m.triangles), np.flatnonzero(keep))
            np.testing.assert_array_equal(np.concatenate(written), _frame(part, m.origin_mm, tris[m.triangles]))
        if name == "rim3":
            assert sorted(len(doc["meshes"][m.mesh]["primitives"]) for m in layout) == [1, 1, 3]


def test_vertices_in_first_use_order_and_attributes_follow(files):
    """Each primitive's vertices are numbered as its triangles first use them, and every
    attribute at a vertex is the one of the part's vertex that the triangles put there."""
    for name, (scene, path, layout, _) in files.items():
        doc, binary = read_glb(path)
        for m in layout:
            part = scene.parts[m.part]
            start = 0
            for prim in doc["meshes"][m.mesh]["primitives"]:
                a = prim["attributes"]
                idx = _accessor(doc, binary, prim["indices"]).astype(np.int64)
                n = doc["accessors"][a["POSITION"]]["count"]
                values, first = np.unique(idx, return_index=True)
                np.testing.assert_array_equal(values, np.arange(n))  # each vertex used
                assert (np.diff(first) > 0).all(), (name, m.name)  # vertex v first used before v + 1
                # The part's vertex under each written vertex, from the layout's triangles.
                t = len(idx) // 3
                corners = np.asarray(part.triangles)[m.triangles[start:start + t]].reshape(-1)
                start += t
                source = np.full(n, -1)
                source[idx] = corners
                assert (source[idx] == corners).all(), "a written vertex stands for two part vertices"
                np.testing.assert_array_equal(_accessor(doc, binary, a["POSITION"]),
                                              ((np.asarray(part.positions)[source] - m.origin_mm) * 1e-3).astype("<f4"))
                normals = np.asarray(part.normals, dtype=np.float64)[source]
                normals /= np.linalg.norm(normals, axis=1)[:, None]
                np.testing.assert_allclose(_accessor(doc, binary, a["NORMAL"]), normals, atol=1e-6)
                if "TEXCOORD_0" in a:
                    np.testing.assert_array_equal(_accessor(doc, binary, a["TEXCOORD_0"]),
                                                  np.asarray(part.texcoord, dtype=np.float64)[source].astype("<f4"))
                if "TANGENT" in a:
                    tangent = np.asarray(part.tangent)[source]
                    got = _accessor(doc, binary, a["TANGENT"])
                    np.testing.assert_allclose(got[:, :3], tangent[:, :3], atol=1e-4)
                    np.testing.assert_array_equal(got[:, 3], np.where(tangent[:, 3] < 0, -1.0, 1.0))


def test_deviation_follows_the_vertices(files):
    """_DEVIATION at each written vertex: the largest deviation of the part's triangles the
    file draws around it (-1 where none was measured)."""
    seen = 0
    for name, (scene, path, layout, _) in files.items():
        doc, binary = read_glb(path)
        for m in layout:
            dev = scene.parts[m.part].triangle_deviation
            if dev is None:
                continue
            start = 0
            for prim in doc["meshes"][m.mesh]["primitives"]:
                idx = _accessor(doc, binary, prim["indices"]).astype(np.int64).reshape(-1, 3)
                d = np.asarray(dev, dtype=np.float64)[m.triangles[start:start + len(idx)]]
                start += len(idx)
                want = np.full(doc["accessors"][prim["attributes"]["POSITION"]]["count"], -np.inf)
                for c in range(3):
                    np.maximum.at(want, idx[:, c], np.where(np.isnan(d), -np.inf, d))
                want[want == -np.inf] = DEVIATION_UNMEASURED
                np.testing.assert_array_equal(_accessor(doc, binary, prim["attributes"][DEVIATION]),
                                              want.astype("<f4"), err_msg=f"{name} {m.name}")
                seen += 1
    assert seen >= 5


def test_levels_share_the_vertices_and_keep_their_triangles(files):
    """A level's primitives use the full primitive's vertex accessors (_DEVIATION left out)
    and draw the level's own triangles, each once, corners in place."""
    n_levels = 0
    for name, (scene, path, layout, counts) in files.items():
        doc, binary = read_glb(path)
        for m in layout:
            levels = scene.part_lods[m.part] if scene.part_lods else ()
            meshes = _levels(doc, m.mesh)
            assert len(meshes) == len(levels)
            part = scene.parts[m.part]
            full_order = _groups_in_order(part, np.asarray(part.triangles), np.asarray(part.triangle_face))[0]
            full = dict(zip(full_order, doc["meshes"][m.mesh]["primitives"]))
            for (level, _), mesh in zip(levels, meshes):
                tris = np.asarray(level.triangles)
                order, group, keep = _groups_in_order(part, tris, np.asarray(level.triangle_face))
                prims = doc["meshes"][mesh]["primitives"]
                assert len(prims) == len(order)
                # A level's primitives come in its full mesh's order, those it has triangles in.
                for g, prim in zip(sorted(order, key=full_order.index), prims):
                    base = full[g]
                    assert prim["attributes"] == {k: v for k, v in base["attributes"].items() if k != DEVIATION}
                    assert prim["material"] == base["material"]
                    pos = _accessor(doc, binary, prim["attributes"]["POSITION"])
                    idx = _accessor(doc, binary, prim["indices"]).astype(np.int64).reshape(-1, 3)
                    want = _frame(part, m.origin_mm, tris[keep][group == g])
                    np.testing.assert_array_equal(_sorted_rows(pos[idx].reshape(-1, 9)), _sorted_rows(want))
                n_levels += 1
    assert n_levels >= 8  # body, rim, tyre and the three-colour rim, two levels each


def test_rewrites_are_byte_identical(files, tmp_path):
    """The same scene gives the same bytes, again and from a copy of every array."""
    for name, (scene, path, _, _) in files.items():
        again = tmp_path / f"{name}.glb"
        write_glb(pickle.loads(pickle.dumps(scene)), again)
        assert again.read_bytes() == path.read_bytes(), name
        write_glb(scene, again)
        assert again.read_bytes() == path.read_bytes(), name


def test_validator_is_clean(files, validator, tmp_path):
    plain = []
    for name, (scene, _, _, _) in files.items():
        plain.append(tmp_path / f"{name}-plain.glb")
        write_glb(dataclasses.replace(scene, deviation_attribute=False), plain[-1])
    assert_valid(validator, [path for _, path, _, _ in files.values()] + plain)
