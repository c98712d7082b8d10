"""Instancing found after the fact (`prep.scene.instances.find_matches`) on real OCCT meshes.

In:  cadquery solids (a hex-head bolt and variants of it, a chiral block, a cube with an
     off-centre hole), copies moved and turned as geometry (BRepBuilderAPI_Transform with
     copy, so no location is left to find), each written to STEP, read back through prep's
     reader and meshed by `prep.kernel.tessellate.mesh_prototype` at TOL.
Out: assertions on the matches: who matches whom; the matrices (rigid, determinant, the
     relative motion a symmetry of the bolt, the placed prototype's vertices on the
     member's exact B-rep by OCCT's distance); the reported distance against a brute-force
     Hausdorff measured here; and what must not match (other shapes, a mirror image
     unless allowed, other colours or materials).
Units: mm.
"""

from __future__ import annotations

import dataclasses
import math

import cadquery as cq
import numpy as np
import pytest
from conftest import step_proto
from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeVertex, BRepBuilderAPI_Transform
from OCP.BRepExtrema import BRepExtrema_DistShapeShape
from OCP.gp import gp_Ax1, gp_Ax2, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec

from prep.kernel.tessellate import MeshSettings, mesh_prototype
from prep.scene.instances import find_matches

TOL = 0.05   # mm, chord tolerance of every mesh here and the matching tolerance
RED = np.array([0.8, 0.05, 0.05, 1.0], np.float32)
GREY = np.array([0.5, 0.5, 0.5, 1.0], np.float32)

# (turn about the bolt's own axis deg, tilt axis, tilt deg, shift mm) of each copy.
MOTIONS = [(37.0, (1.0, 2.0, 0.5), 53.0, (100.0, -20.0, 7.0)),
           (101.0, (0.0, 1.0, 0.0), 170.0, (-50.0, 40.0, 30.0)),
           (12.5, (-0.3, 0.2, 1.0), 95.0, (3.0, 250.0, -80.0)),
           (263.0, (0.7, -0.7, 0.1), 31.0, (-120.0, -5.0, 44.0))]


# --------------------------------------------------------------------------- shapes and meshes


def bolt(length: float = 30.0, across: float = 13.0, sides: int = 6):
    """Hex-head bolt, axis +Z: head z in [0, 5] (top edges chamfered), shank of radius 4 down
    to z = -length (tip chamfered), the head-shank edge filleted."""
    head = cq.Workplane("XY").polygon(sides, across).extrude(5.0).edges(">Z").chamfer(0.8)
    shank = cq.Workplane("XY").circle(4.0).extrude(-length).faces("<Z").chamfer(0.5)
    body = head.union(shank)
    return body.edges("%CIRCLE").edges(cq.selectors.NearestToPointSelector((4.0, 0.0, 0.0))).fillet(0.6).val()


def chiral_block():
    """A block with a vertical hole and a sideways blind hole placed so that no mirror or
    turn maps it onto itself."""
    return (cq.Workplane().box(30, 20, 10)
            .faces(">Z").workplane().center(-8, 4).hole(6)
            .faces(">X").workplane().center(-5, -3).hole(4, 12)).val()


def motion(turn_deg, tilt_axis, tilt_deg, shift) -> gp_Trsf:
    """Turn about Z, then tilt about tilt_axis through the origin, then shift."""
    turn, tilt, move = gp_Trsf(), gp_Trsf(), gp_Trsf()
    turn.SetRotation(gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(0, 0, 1)), math.radians(turn_deg))
    tilt.SetRotation(gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(*tilt_axis)), math.radians(tilt_deg))
    move.SetTranslation(gp_Vec(*shift))
    return move.Multiplied(tilt.Multiplied(turn))


def matrix(trsf: gp_Trsf) -> np.ndarray:
    """(4, 4) float64 of an OCCT transform (column vectors)."""
    m = np.eye(4)
    for i in range(3):
        for j in range(4):
            m[i, j] = trsf.Value(i + 1, j + 1)
    return m


def moved(shape, trsf: gp_Trsf):
    """A copy of shape with its geometry moved (no location left on it)."""
    return cq.Shape.cast(BRepBuilderAPI_Transform(shape.wrapped, trsf, True).Shape())


def meshed(shape, folder, name: str, **kw):
    """(Part, CadPrototype): shape through STEP, prep's reader and tessellation at TOL."""
    proto = step_proto(cq.Workplane().add(shape), folder, name)
    part, report = mesh_prototype(proto, MeshSettings(chord_tolerance_mm=TOL, **kw))
    assert report.guarantee in ("met", "model_tolerance"), report.guarantee
    return part, proto


@pytest.fixture(scope="module")
def bolts(tmp_path_factory):
    """The bolt (index 0), its four moved copies (1-4) and a fifth copy meshed with a 1.5 mm
    edge limit, so its triangles differ (5): {"parts", "protos", "true"}, true[k] the (4, 4)
    motion that made copy k (identity for 0)."""
    folder = tmp_path_factory.mktemp("bolts")
    base = bolt()
    trsfs = [gp_Trsf()] + [motion(*m) for m in MOTIONS] + [motion(200.0, (1.0, 0.0, 1.0), 120.0, (9.0, 9.0, 9.0))]
    parts, protos = [], []
    for k, t in enumerate(trsfs):
        part, proto = meshed(base if k == 0 else moved(base, t), folder, f"bolt{k}",
                             **({"max_edge_length_mm": 1.5} if k == 5 else {}))
        parts.append(part)
        protos.append(proto)
    return {"parts": parts, "protos": protos, "true": [matrix(t) for t in trsfs]}


# --------------------------------------------------------------------------- measurements


def occt_distance(points: np.ndarray, shape) -> np.ndarray:
    """(k,) mm: OCCT's exact distance from each point to the B-rep shape."""
    out = []
    for p in points:
        vertex = BRepBuilderAPI_MakeVertex(gp_Pnt(*map(float, p))).Vertex()
        out.append(BRepExtrema_DistShapeShape(vertex, shape).Value())
    return np.array(out)


def brute_distance(points: np.ndarray, part) -> np.ndarray:
    """(k,) mm: distance from each point to the nearest of all the part's triangles, every
    triangle tried (no search structure): the plane's foot where it falls inside, else the
    nearest edge point."""
    tri = np.asarray(part.positions)[np.asarray(part.triangles)]          # (m, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1)[:, None]
    out = []
    for s in range(0, len(points), 32):
        p = points[s:s + 32, None, :]                                    # (k, 1, 3) against (m, 3)
        h = np.einsum("kmj,mj->km", p - a, n)
        foot = p - h[..., None] * n
        # Inside when the foot is on the inner side of all three edges.
        inside = np.ones(h.shape, bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("kmj,mj->km", np.cross(v - u, foot - u), n) >= 0.0
        best = np.where(inside, np.abs(h), np.inf)
        for u, v in ((a, b), (b, c), (c, a)):
            e = v - u
            t = np.clip(np.einsum("kmj,mj->km", p - u, e) / np.einsum("mj,mj->m", e, e), 0.0, 1.0)
            best = np.minimum(best, np.linalg.norm(u + t[..., None] * e - p, axis=2))
        out.append(best.min(axis=1))
    return np.concatenate(out)


def samples(part) -> np.ndarray:
    """Vertices, triangle centroids and edge midpoints of a part, (k, 3) mm."""
    pos, t = np.asarray(part.positions), np.asarray(part.triangles)
    edges = np.unique(np.sort(t[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    return np.concatenate([pos[np.unique(t)], pos[t].mean(axis=1), pos[edges].mean(axis=1)])


def place(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3].T + m[:3, 3]


def face_normals(part) -> np.ndarray:
    """(n_faces, 3): area-weighted mean triangle normal of each B-rep face (unit where the
    face is flat), mm frame of the part."""
    tri = np.asarray(part.positions)[np.asarray(part.triangles)]
    n = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros((part.n_faces, 3))
    np.add.at(out, np.asarray(part.triangle_face), n)
    return out / np.maximum(np.linalg.norm(out, axis=1), 1e-300)[:, None]


def flats(part) -> list[int]:
    """The six flat side faces of the bolt's head, in the bolt's own frame."""
    tri = np.asarray(part.positions)[np.asarray(part.triangles)]
    z = np.zeros(part.n_faces)
    np.maximum.at(z, np.asarray(part.triangle_face), tri[:, :, 2].mean(axis=1))
    n = face_normals(part)
    out = [f for f in range(part.n_faces) if abs(n[f, 2]) < 1e-6 and z[f] > 0.0]
    assert len(out) == 6, out
    return out


def recoloured(part, faces, rgba) -> object:
    colours = np.array(part.face_colors, dtype=np.float32)
    colours[list(faces)] = rgba
    return dataclasses.replace(part, face_colors=colours)


def check_rigid(m: np.ndarray, det: float) -> None:
    r = m[:3, :3]
    assert m.shape == (4, 4) and m.dtype == np.float64
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
    assert np.linalg.det(r) == pytest.approx(det, abs=1e-9)
    np.testing.assert_array_equal(m[3], [0.0, 0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- tests


def test_moved_copies_match_the_first(bolts):
    parts = bolts["parts"]
    assert parts[5].n_triangles != parts[0].n_triangles   # meshed differently: no count to rely on
    matches = find_matches(parts, [TOL] * len(parts))
    assert [(m.prototype, m.member) for m in matches] == [(0, k) for k in range(1, 6)]
    for m in matches:
        check_rigid(m.matrix, 1.0)
        assert not m.mirrored
        assert 0.0 <= m.distance_mm <= TOL
    # Measured: copies BRepMesh happened to mesh alike are round-off apart, the others
    # (968 triangles against 896) 0.0023 mm, the edge-limited one (19892) 0.016 mm.
    assert 1e-4 < matches[4].distance_mm


def test_placed_prototype_lies_on_the_member_brep(bolts):
    """OCCT's exact distance from the placed prototype's vertices to each member's B-rep;
    and the found motion differs from the true one by a turn of the hexagon only."""
    parts, protos = bolts["parts"], bolts["protos"]
    matches = find_matches(parts, [TOL] * len(parts))
    vertices = np.asarray(parts[0].positions)[::7]
    for m in matches:
        d = occt_distance(place(m.matrix, vertices), protos[m.member].shape)
        # The vertices lie on the prototype's B-rep, so this is the placement error alone:
        # measured 0.0008 mm at most (the edge-limited copy), round-off where meshes agree.
        assert d.max() <= TOL / 10, (m.member, d.max())
        # The bolt's own symmetry: true^-1 @ found turns about its axis by k * 60 deg.
        rel = np.linalg.inv(bolts["true"][m.member]) @ m.matrix
        np.testing.assert_allclose(rel[:3, 2], [0.0, 0.0, 1.0], atol=1e-3)
        assert np.linalg.norm(rel[:3, 3]) < TOL
        turn = math.degrees(math.atan2(rel[1, 0], rel[0, 0])) % 60.0
        assert min(turn, 60.0 - turn) < 0.1, turn


def test_reported_distance_is_the_brute_force_hausdorff(bolts):
    """distance_mm against every triangle tried from vertices, centroids and edge midpoints
    of both meshes, for a copy meshed differently (the one with an edge limit: BRepMesh now
    meshes the moved copies alike, 466 triangles each)."""
    parts = bolts["parts"]
    assert parts[5].n_triangles != parts[0].n_triangles
    (m,) = find_matches([parts[0], parts[5]], [TOL, TOL])
    there = brute_distance(place(m.matrix, samples(parts[0])), parts[5])
    back = brute_distance(place(np.linalg.inv(m.matrix), samples(parts[5])), parts[0])
    assert max(there.max(), back.max()) > 1e-4   # not round-off: two meshes
    assert m.distance_mm == pytest.approx(max(there.max(), back.max()), abs=1e-9)


def test_other_shapes_do_not_match(bolts, tmp_path):
    """Similar sizes, other shapes: 0.3 mm longer, a larger head, an octagonal head. (At this
    tolerance the longer one and the octagon pass the cheap invariants: the distance check
    turns them down.)"""
    trsf = motion(*MOTIONS[0])
    others = [meshed(moved(bolt(**kw), trsf), tmp_path, name)[0]
              for name, kw in (("longer", {"length": 30.3}), ("head", {"across": 14.0}),
                               ("octagon", {"sides": 8}))]
    parts = [bolts["parts"][0]] + others + [bolts["parts"][1]]
    matches = find_matches(parts, [TOL] * len(parts))
    assert [(m.prototype, m.member) for m in matches] == [(0, 4)]


def test_mirror_image_only_when_allowed(tmp_path):
    block = chiral_block()
    trsf = motion(20.0, (0.3, 1.0, -0.2), 65.0, (40.0, -15.0, 22.0))
    mirror = gp_Trsf()
    mirror.SetMirror(gp_Ax2(gp_Pnt(1.0, 2.0, 3.0), gp_Dir(0.3, 0.5, 0.8)))
    (p0, _), (p1, b1), (p2, b2) = (meshed(block, tmp_path, "block"),
                                  meshed(moved(block, trsf), tmp_path, "turned"),
                                  meshed(moved(block, mirror), tmp_path, "mirrored"))
    parts = [p0, p1, p2]
    plain = find_matches(parts, [TOL] * 3)
    assert [(m.member, m.mirrored) for m in plain] == [(1, False)]
    both = find_matches(parts, [TOL] * 3, allow_mirror=True)
    assert [(m.prototype, m.member, m.mirrored) for m in both] == [(0, 1, False), (0, 2, True)]
    check_rigid(both[0].matrix, 1.0)
    check_rigid(both[1].matrix, -1.0)
    vertices = np.asarray(p0.positions)[::3]
    for m, shape in zip(both, (b1.shape, b2.shape)):
        assert occt_distance(place(m.matrix, vertices), shape).max() < 1e-5
        assert m.distance_mm <= TOL


def test_proper_turn_preferred_over_a_mirror(bolts):
    """The bolt is its own mirror image (any plane through its axis and a corner): a copy
    fits both ways and must come out turned, not mirrored."""
    parts = bolts["parts"][:3]
    matches = find_matches(parts, [TOL] * 3, allow_mirror=True)
    assert [(m.member, m.mirrored) for m in matches] == [(1, False), (2, False)]
    for m in matches:
        check_rigid(m.matrix, 1.0)


def test_colour_and_material_must_agree(bolts):
    parts = bolts["parts"]
    base, copy = dataclasses.replace(parts[0], color=GREY), dataclasses.replace(parts[1], color=GREY)
    assert len(find_matches([base, copy], [TOL, TOL])) == 1
    assert find_matches([base, dataclasses.replace(copy, color=RED)], [TOL, TOL]) == []
    # Every face coloured as the part is, on one side; no face colour of its own on the other.
    painted = dataclasses.replace(copy, face_colors=np.tile(GREY, (copy.n_faces, 1)))
    assert len(find_matches([base, painted], [TOL, TOL])) == 1

    # One flat of the head red. Copy k's faces are the original's, moved (checked first).
    flat = flats(parts[0])
    true = bolts["true"][1]
    n0, n1 = face_normals(parts[0]), face_normals(parts[1])
    np.testing.assert_allclose(n1[flat], n0[flat] @ true[:3, :3].T, atol=1e-6)
    red0 = recoloured(base, [flat[0]], RED)
    # The same flat red in the copy: only the true turn carries the colour over.
    # (Copy 1 is meshed otherwise, so the fit is good to ~1e-4, against 60 deg a turn.)
    (m,) = find_matches([red0, recoloured(copy, [flat[0]], RED)], [TOL, TOL])
    np.testing.assert_allclose(m.matrix, true, atol=1e-3)
    # Another flat red: the shape fits that way too, so it matches, turned onto that flat.
    (m,) = find_matches([red0, recoloured(copy, [flat[3]], RED)], [TOL, TOL])
    np.testing.assert_allclose(m.matrix[:3, :3] @ n0[flat[0]], n1[flat[3]], atol=1e-3)
    # Red at the tip instead: no turn makes it look the same.
    centroids = np.asarray(parts[0].positions)[np.asarray(parts[0].triangles)].mean(axis=1)
    tip = int(np.asarray(parts[0].triangle_face)[np.argmin(centroids[:, 2])])
    assert find_matches([red0, recoloured(copy, [tip], RED)], [TOL, TOL]) == []
    # Two flats red, as much red either way: side by side on both, they match (a turn);
    # side by side against one apart, every turn that fits the shape puts the red wrong.
    apart = {round(math.degrees(math.acos(np.clip(n0[f] @ n0[flat[0]], -1.0, 1.0)))): f for f in flat}
    pair0 = recoloured(base, [flat[0], apart[60]], RED)
    (m,) = find_matches([pair0, recoloured(copy, [apart[120], apart[180]], RED)], [TOL, TOL])
    assert m.distance_mm <= TOL
    assert find_matches([pair0, recoloured(copy, [flat[0], apart[120]], RED)], [TOL, TOL]) == []

    # Materials: compared where both parts have them.
    mat0 = dataclasses.replace(base, face_material=np.zeros(base.n_faces, np.int32))
    same = np.zeros(copy.n_faces, np.int32)
    assert len(find_matches([mat0, dataclasses.replace(copy, face_material=same)], [TOL, TOL])) == 1
    other = np.zeros(copy.n_faces, np.int32)
    other[flat[0]] = 1
    assert find_matches([mat0, dataclasses.replace(copy, face_material=other)], [TOL, TOL]) == []


def test_cube_like_part_turned_anyhow(tmp_path):
    """Three equal principal moments (a cube; the small hole barely parts them): the axes
    say nothing, rotations of all of SO(3) are searched."""
    cube = cq.Workplane().box(20, 20, 20).faces(">Z").workplane().center(4, 3).hole(5, 8).val()
    parts, shapes = [], []
    for k, m in enumerate([None, (33.0, (1.0, 1.0, 0.3), 71.0, (50.0, 0.0, -20.0)),
                           (200.0, (0.2, -1.0, 0.5), 133.0, (-5.0, 60.0, 9.0))]):
        part, proto = meshed(cube if m is None else moved(cube, motion(*m)), tmp_path, f"cube{k}")
        parts.append(part)
        shapes.append(proto.shape)
    matches = find_matches(parts, [TOL] * 3)
    assert [(m.prototype, m.member) for m in matches] == [(0, 1), (0, 2)]
    for m in matches:
        check_rigid(m.matrix, 1.0)
        assert occt_distance(place(m.matrix, np.asarray(parts[0].positions)[::5]), shapes[m.member]).max() < 1e-5


def test_deterministic_one_prototype_per_member_and_skips(bolts):
    parts = bolts["parts"][:4]
    first = find_matches(parts, [TOL] * 4)
    again = find_matches(parts, [TOL] * 4)
    assert [(m.prototype, m.member, m.mirrored, m.distance_mm) for m in first] == \
        [(m.prototype, m.member, m.mirrored, m.distance_mm) for m in again]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.matrix, b.matrix)
    assert not {m.prototype for m in first} & {m.member for m in first}
    # The tolerance held is the smaller of the pair's: the copy meshed otherwise does not
    # fit to a micron.
    other = [bolts["parts"][0], bolts["parts"][5]]
    assert find_matches(other, [TOL, 1e-3]) == [] and find_matches(other, [1e-3, TOL]) == []
    # Too few triangles: neither prototype nor member. The copies have 466 each, the
    # edge-limited one 12,096: with the floor between, only that one is left, alone; at
    # the copies' count, both others match the first.
    small, big = bolts["parts"][0], bolts["parts"][5]
    assert big.n_triangles > small.n_triangles == parts[1].n_triangles
    assert find_matches([small, parts[1], big], [TOL] * 3, min_triangles=small.n_triangles + 1) == []
    assert [(m.prototype, m.member) for m in find_matches([small, parts[1], big], [TOL] * 3,
                                                          min_triangles=small.n_triangles)] == [(0, 1), (0, 2)]
    with pytest.raises(ValueError):
        find_matches(parts, [TOL] * 3)
