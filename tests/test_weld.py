"""Mesh-level healing (`prep.mesh.heal`: remove_degenerate, zip_cracks, weld, heal_mesh) on real
OCCT meshes of cadquery shapes built here, plus a few hand-made triangle sets where the
case needs exact coordinates. Every assertion is on a measured quantity: open and
non-manifold edges and their length, normals per welded point, vertex displacement, and
triangle orientation against the exact B-rep surface normals (projected with OCCT).

Run with -s to see the measured numbers.
"""

from __future__ import annotations

import math
import time

import cadquery as cq
import numpy as np
import pytest
from conftest import signed_volume
from OCP.BRep import BRep_Tool
from OCP.BRepGProp import BRepGProp, BRepGProp_Face
from OCP.BRepTools import BRepTools
from OCP.GeomAPI import GeomAPI_ProjectPointOnSurf
from OCP.gp import gp_Pnt, gp_Vec
from OCP.GProp import GProp_GProps
from quilts import SIZE, compound, patch, prototype, quilt
from scipy.spatial import cKDTree

from prep.kernel.read import CadPrototype
from prep.kernel.sew import default_sewing_tolerance, free_edge_points, prototype_with_shape, sew
from prep.mesh.part import Part
from prep.kernel.tessellate import MeshSettings, mesh_prototype, shape_diagonal
from prep.mesh.edges import edge_stats, merge_coincident
from prep.mesh.heal import heal_mesh, remove_degenerate, weld, zip_cracks

CHORD = 0.05         # mm, chord tolerance of the meshes


# --------------------------------------------------------------------------- builders

def mesh(proto: CadPrototype, chord: float = CHORD, **kw) -> Part:
    part, _ = mesh_prototype(proto, MeshSettings(chord_tolerance_mm=chord, **kw))
    return part


def synthetic(positions, triangles, faces) -> Part:
    """A Part from hand-made triangles: normals from the triangles (flat), one face per
    triangle as given."""
    p = np.asarray(positions, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    tf = np.asarray(faces, dtype=np.int32)
    g = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    n = np.zeros_like(p)
    vf = np.zeros(len(p), dtype=np.int32)
    for k in range(3):
        n[t[:, k]] = g
        vf[t[:, k]] = tf
    return Part("synthetic", p, n.astype(np.float32), np.zeros((len(p), 2)), vf, t, tf,
                np.full((int(tf.max()) + 1, 4), np.nan, dtype=np.float32))


def stats(part: Part):
    return edge_stats(part.positions, part.triangles, 1e-9 * max(1.0, float(np.abs(part.positions).max())))


def normals_per_point(part: Part) -> np.ndarray:
    """(points,) how many output vertices (distinct normals) each position has."""
    return np.bincount(merge_coincident(part.positions, 1e-9 * max(1.0, float(np.abs(part.positions).max()))))


def exact_agreement(proto: CadPrototype, part: Part) -> np.ndarray:
    """(m,) dot of each triangle's geometric normal with the exact surface normal of its
    B-rep face (orientation applied) at the centroid's projection onto the surface."""
    p, t = part.positions, part.triangles
    g = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    cent = p[t].mean(axis=1)
    out = np.empty(len(t))
    proj = GeomAPI_ProjectPointOnSurf()
    for fi in np.unique(part.triangle_face):
        face = proto.faces[int(fi)]
        surf = BRep_Tool.Surface_s(face)
        u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
        du, dv = 0.1 * (u1 - u0), 0.1 * (v1 - v0)
        proj.Init(surf, u0 - du, u1 + du, v0 - dv, v1 + dv)
        gp = BRepGProp_Face(face)
        for k in np.flatnonzero(part.triangle_face == fi):
            proj.Perform(gp_Pnt(*cent[k]))
            u, v = proj.LowerDistanceParameters()
            pnt, nrm = gp_Pnt(), gp_Vec()
            gp.Normal(u, v, pnt, nrm)
            out[k] = float(g[k] @ np.array([nrm.X(), nrm.Y(), nrm.Z()]))
    return out


def symmetric_displacement(a: np.ndarray, b: np.ndarray) -> float:
    """Hausdorff distance between two vertex sets, mm."""
    return max(float(cKDTree(b).query(a)[0].max()), float(cKDTree(a).query(b)[0].max()))


# --------------------------------------------------------------------------- closed solids

SOLIDS = {
    "box": lambda: cq.Workplane().box(30, 20, 10),
    "cylinder": lambda: cq.Workplane().cylinder(20, 5),
    "filleted_box": lambda: cq.Workplane().box(20, 20, 20).edges().fillet(4),
    "sphere": lambda: cq.Workplane().sphere(10),
}


@pytest.mark.parametrize("kind", sorted(SOLIDS))
def test_closed_solid_heals_to_zero_open_and_non_manifold(kind):
    proto = prototype(SOLIDS[kind]())
    diag = shape_diagonal(proto.shape)
    tol = default_sewing_tolerance(diag, 1e-7)
    sr = sew(proto.shape, tolerance_mm=tol)
    assert sr.skipped_reason == "no free edges"
    part = mesh(prototype_with_shape(proto, sr), chord=0.01)
    healed, rep = heal_mesh(part, tolerance_mm=tol, crease_deg=30.0,
                            boundary_points=free_edge_points(sr.shape, tol / 2))
    final = stats(healed)
    print(f"\n{kind}: {part.n_triangles} tris, {rep.vertices_before} -> {rep.vertices_after} vertices, "
          f"{rep.crease_splits} crease points, {rep.seconds * 1e3:.1f} ms")
    assert final.open_edges == 0 and final.non_manifold_edges == 0
    assert rep.open_edges_after == 0 and rep.non_manifold_after == 0 and rep.open_length_after_mm == 0.0
    assert rep.flipped_triangles == 0 and rep.merged_points == 0  # nothing to close: all shared
    assert np.all(exact_agreement(proto, healed) > 0)
    g = GProp_GProps()
    BRepGProp.VolumeProperties_s(proto.shape, g)
    assert signed_volume(healed) == pytest.approx(g.Mass(), rel=0.01)


def test_rim_heals_fast(sample_mesh):
    """The sample rim meshed at 0.01 mm: 142k triangles, closed (222k before BRepMesh was
    given edges at the tolerance). Measured heal_mesh time on the 2-core development
    machine (shared with other work): 0.5 s at 222k (0.9 s before labels were computed
    once and shared by the stages)."""
    _, part, _ = sample_mesh("rim.step", 0.01, guarantee=False)
    assert part.n_triangles > 120_000
    t0 = time.perf_counter()
    _, rep = heal_mesh(part, tolerance_mm=0.05, boundary_points=np.zeros((0, 3)))
    elapsed = time.perf_counter() - t0
    print(f"\nrim: {part.n_triangles} triangles healed in {elapsed:.3f} s")
    assert rep.open_edges_after == 0 and rep.non_manifold_after == 0 and rep.flipped_triangles == 0
    assert elapsed < 2.0


# --------------------------------------------------------------------------- creases

def test_box_corners_keep_three_normals():
    proto = prototype(cq.Workplane().box(30, 20, 10))
    healed, rep = heal_mesh(mesh(proto), tolerance_mm=0.01, crease_deg=30.0)
    assert rep.crease_splits == 8
    lab = merge_coincident(healed.positions, 1e-9)
    assert np.bincount(lab).tolist() == [3] * 8
    for point in range(8):
        n = healed.normals[lab == point].astype(np.float64)
        assert np.allclose(n @ n.T, np.eye(3), atol=1e-6)  # three perpendicular face normals


def test_cylinder_seam_is_smooth_and_rims_are_hard():
    proto = prototype(cq.Workplane().cylinder(20, 5))
    part = mesh(proto, chord=0.01)
    copies = np.bincount(merge_coincident(part.positions, 1e-9))
    assert copies.max() == 3  # a seam end on a rim: both seam copies and the cap's
    healed, _ = heal_mesh(part, tolerance_mm=0.01, crease_deg=30.0)
    # Every point is on a rim (a straight seam has no inner nodes): the side's one normal
    # (seam copies shared) and the cap's.
    assert normals_per_point(healed).tolist() == [2] * len(copies)
    seam_uv, _ = heal_mesh(part, tolerance_mm=0.01, crease_deg=30.0, keep_uv_seams=True)
    counts = normals_per_point(seam_uv)
    assert sorted(np.bincount(counts).nonzero()[0].tolist()) == [2, 3]  # the seam keeps both (u, v)


@pytest.mark.parametrize("kind", ["filleted_box", "sphere"])
def test_tangent_joins_share_one_normal(kind):
    # Fillets meet the flat faces tangentially (G1), the sphere's seam and poles join one
    # surface: every point gets one vertex with one normal.
    proto = prototype(SOLIDS[kind]())
    part = mesh(proto, chord=0.01)
    healed, rep = heal_mesh(part, tolerance_mm=0.01, crease_deg=30.0)
    assert rep.crease_splits == 0
    assert set(normals_per_point(healed).tolist()) == {1}
    assert rep.vertices_after < rep.vertices_before
    assert np.allclose(np.linalg.norm(healed.normals.astype(np.float64), axis=1), 1.0, atol=1e-6)


@pytest.mark.parametrize("crease, splits", [(30.0, 0), (15.0, 2)])
def test_crease_angle_decides(crease, splits):
    # A prism whose two side faces meet at 20 degrees along the vertical edge at (10, 0):
    # smooth under a 30 degree crease, hard under 15. The edge's two end points also touch
    # a cap (90 degrees: always split), so each has 2 vertices when the sides share a
    # normal and 3 when they do not.
    bend = math.radians(20.0)
    pts = [(0, 0), (10, 0), (10 + 10 * math.cos(bend), 10 * math.sin(bend)), (10, 8), (0, 8)]
    proto = prototype(cq.Workplane().polyline(pts).close().extrude(5))
    healed, _ = heal_mesh(mesh(proto), tolerance_mm=0.01, crease_deg=crease)
    lab = merge_coincident(healed.positions, 1e-9)
    at_bend = np.flatnonzero(np.all(np.abs(healed.positions[:, :2] - [10.0, 0.0]) < 1e-6, axis=1))
    per_point = np.bincount(lab[at_bend])
    per_point = per_point[per_point > 0]
    assert len(per_point) == 2  # z = 0 and z = 5
    # Each point: the cap, and the two sides merged (1) or apart (2).
    assert per_point.tolist() == [2 + splits // 2] * 2


# --------------------------------------------------------------------------- merging rules

def test_pair_across_a_rounding_boundary_merges():
    # x = 0.49999999 and 0.50000001 round to 0 and 1 on a 1.0 grid; a spatial search sees
    # them 2e-8 mm apart.
    lo, hi = 0.5 - 1e-8, 0.5 + 1e-8
    part = synthetic([(lo, 0, 0), (lo, 1, 0), (-0.5, 0.5, 0), (hi, 1, 0), (hi, 0, 0), (1.5, 0.5, 0)],
                     [(0, 2, 1), (3, 5, 4)], [0, 1])
    assert stats(part).open_edges == 6
    labels = merge_coincident(part.positions, 1e-7)
    assert labels[0] == labels[4] and labels[1] == labels[3]
    welded, rep = weld(part, tolerance_mm=1e-6)
    assert rep.merged_points == 2 and rep.open_edges_before == 6 and rep.open_edges_after == 4
    assert len(welded.positions) == 4
    np.testing.assert_allclose(welded.positions[welded.triangles[0, 0]], (0.5, 0, 0), atol=1e-12)


def test_same_face_vertices_never_merge():
    # Face 0 is a strip with a 0.001 mm slit (its two sides are both face 0): within the
    # 0.01 mm tolerance, yet never merged. Face 1's vertex next to the slit joins one side.
    t = 0.01
    pos = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0),                  # face 0, left of the slit
           (1.001, 0, 0), (2, 0, 0), (2, 1, 0), (1.001, 1, 0),          # face 0, right of it
           (1.0005, 1.002, 0), (1.5, 2, 0), (0.5, 2, 0)]                # face 1, above
    tris = [(0, 1, 2), (0, 2, 3), (4, 5, 6), (4, 6, 7), (8, 9, 10)]
    part = synthetic(pos, tris, [0, 0, 0, 0, 1])
    welded, rep = weld(part, tolerance_mm=t)
    out = welded.triangles.reshape(-1)
    src = part.triangles.reshape(-1)
    image = {int(s): int(o) for s, o in zip(src, out)}
    face0 = [0, 1, 2, 3, 4, 5, 6, 7]
    assert len({image[v] for v in face0}) == 8  # no two face-0 vertices became one
    assert image[8] in (image[2], image[7])     # the face-1 vertex merged with one side
    assert rep.refused_merges >= 1              # and the other merge was refused
    moved = np.linalg.norm(welded.positions[out] - part.positions[src], axis=1)
    assert moved.max() <= t


def test_a_merged_point_never_moves_a_vertex_beyond_the_tolerance():
    # Five faces' vertices in a row, 0.6 * tol apart: each neighbour pair is within the
    # tolerance, the chain is not. Merging the chain into its mean would move its ends
    # 1.2 * tol; the union stops where a point's copies spread beyond the tolerance.
    t = 0.01
    pos, tris = [], []
    for i in range(5):
        x = 0.6 * t * i
        pos += [(x, 0, 0), (x + 3, 10, float(i)), (x - 3, 10, float(i))]
        tris.append((3 * i, 3 * i + 1, 3 * i + 2))
    part = synthetic(pos, tris, list(range(5)))
    welded, rep = weld(part, tolerance_mm=t)
    moved = np.linalg.norm(welded.positions[welded.triangles.reshape(-1)]
                           - part.positions[part.triangles.reshape(-1)], axis=1)
    assert rep.merged_points >= 2 and rep.refused_merges >= 1
    assert moved.max() <= t * (1 + 1e-9)


def test_four_corners_beyond_the_tolerance_across_become_one_point():
    # Four faces' corners on a square of side 0.75 * tol: neighbours within the tolerance,
    # opposite corners 1.06 * tol apart. The mean is 0.53 * tol from each: one point.
    t = 0.01
    pos, tris = [], []
    for i, (sx, sy) in enumerate([(-1, -1), (1, -1), (1, 1), (-1, 1)]):
        c = np.array([sx, sy, 0.0]) * 0.375 * t
        pos += [tuple(c), tuple(c + [sx * 5, 0, 0]), tuple(c + [0, sy * 5, 0])]
        tris.append((3 * i, 3 * i + 1, 3 * i + 2) if sx * sy > 0 else (3 * i, 3 * i + 2, 3 * i + 1))
    part = synthetic(pos, tris, [0, 1, 2, 3])
    assert np.all(part.normals[:, 2] == 1.0)
    welded, rep = weld(part, tolerance_mm=t)
    corners = welded.triangles[:, 0]
    # 3 merges at the centre, 1 for each pair of neighbouring arm ends (0.75 * tol apart).
    assert len(set(corners.tolist())) == 1 and rep.merged_points == 3 + 4
    assert rep.open_edges_after == 4  # the arms' edges closed in pairs: the outer ones are left
    np.testing.assert_allclose(welded.positions[corners[0]], 0.0, atol=1e-15)


def test_merge_that_would_flip_a_triangle_is_refused():
    # Face 1's sliver (0,0)-(1,0)-(0.5,0.002) has its apex 0.006 mm from face 0's vertex
    # at (0.5,-0.004): merged at their mean (0.5,-0.001) the sliver would turn over.
    pos = [(0, 0, 0), (1, 0, 0), (0.5, 0.002, 0), (0.5, -0.004, 0), (0, -1, 0), (1, -1, 0)]
    part = synthetic(pos, [(0, 1, 2), (3, 4, 5)], [1, 0])
    welded, rep = weld(part, tolerance_mm=0.01)
    assert rep.flipped_triangles == 0 and rep.merged_points == 0 and rep.refused_merges == 1
    g = np.cross(*(welded.positions[welded.triangles[:, k]] - welded.positions[welded.triangles[:, 0]]
                   for k in (1, 2)))
    assert g[0, 2] > 0 and g[1, 2] > 0


def test_tjunction_is_zipped():
    # Face 0's top edge (0,0)-(2,0) meets face 1's two bottom edges (0,0)-(1,0)-(2,0),
    # 0.001 mm above it: (1, 0.001) is a T-junction in face 0's edge.
    d = 0.001
    pos = [(0, 0, 0), (1, -1, 0), (2, 0, 0),
           (0, d, 0), (1, d, 0), (2, d, 0), (0.5, 1, 0), (1.5, 1, 0)]
    tris = [(0, 1, 2), (3, 4, 6), (4, 5, 7), (4, 7, 6)]
    part = synthetic(pos, tris, [0, 1, 1, 1])
    zipped, n = zip_cracks(part, 0.01)
    assert n == 1 and zipped.n_triangles == 5
    _, rep = heal_mesh(part, tolerance_mm=0.01)
    assert rep.tjunctions_fixed == 1 and rep.open_edges_before == 8 and rep.open_edges_after == 5
    assert rep.non_manifold_after == 0 and rep.flipped_triangles == 0
    assert rep.open_length_after_mm == pytest.approx(2 * math.sqrt(2) + 2 * math.hypot(0.5, 1 - d) + 1, rel=1e-3)
    # Without zipping, welding alone closes nothing here (the T-vertex has no partner).
    _, alone = weld(part, tolerance_mm=0.01)
    assert alone.open_edges_after > rep.open_edges_after


def test_degenerate_triangles_are_removed():
    part = synthetic([(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 0, 0)], [(0, 1, 2)], [0])
    part = Part(part.name, part.positions, part.normals, part.surface_uv, part.vertex_face,
                np.array([(0, 1, 2), (1, 3, 2)]), np.array([0, 0], dtype=np.int32), part.face_colors)
    out, n = remove_degenerate(part)
    assert n == 1 and out.n_triangles == 1


# --------------------------------------------------------------------------- cracks

@pytest.mark.parametrize("sew_tol, gap", [(None, 0.01), (0.005, 0.01), (None, 0.03)])
def test_unsewn_quilt_cracks_zip_at_the_mesh_level(sew_tol, gap):
    # Sewing off (None), or sewing at 0.005 mm, under the 0.01 mm gaps (it sews nothing):
    # the mesh stage, given no boundary (as for a bound hit), zips and welds every crack
    # within its 0.038 mm tolerance and keeps the outer square open. With 0.03 mm gaps the
    # four corners where patches meet are 0.042 mm apart across the diagonal, beyond the
    # tolerance, yet they become one point (each corner moves 0.021 mm).
    shape = quilt(gap=gap)
    tol = default_sewing_tolerance(shape_diagonal(shape), 1e-7)
    proto = prototype(shape)
    if sew_tol is not None:
        sr = sew(shape, tolerance_mm=sew_tol)
        assert sr.free_edges == sr.free_edges_in == 36  # nothing sewn
        proto = prototype_with_shape(proto, sr)
    part = mesh(proto)
    outer = sew(shape, tolerance_mm=tol).free_boundary_length_mm
    healed, rep = heal_mesh(part, tolerance_mm=tol)
    _, alone = weld(part, tolerance_mm=tol)
    print(f"\nunsewn quilt (gap {gap}, sewing {sew_tol}): open {rep.open_length_before_mm:.2f} -> "
          f"{rep.open_length_after_mm:.2f} mm (weld alone {alone.open_length_after_mm:.2f}), outer "
          f"{outer:.2f} mm, {rep.tjunctions_fixed} T-junctions, {rep.merged_points} merges")
    assert rep.tjunctions_fixed > 0
    assert rep.open_length_before_mm > 2.9 * outer
    assert rep.open_length_after_mm == pytest.approx(outer, rel=0.02)
    assert alone.open_length_after_mm > rep.open_length_after_mm + 10.0  # zipping closed the rest
    assert rep.non_manifold_after == 0 and rep.flipped_triangles == 0 and rep.degenerate_removed >= 0
    # Nothing flipped against the exact surfaces, and no vertex went farther than the tolerance.
    assert np.all(exact_agreement(proto, part) > 0)
    assert np.all(exact_agreement(proto, healed) > 0)
    shift = symmetric_displacement(part.positions, healed.positions)
    print(f"  vertex set moved {shift:.4f} mm, surface moved at most {rep.max_moved_mm:.4f} mm (tol {tol:.4f})")
    assert shift <= tol and shift <= rep.max_moved_mm * (1 + 1e-9) and rep.max_moved_mm <= tol


def test_weld_moves_each_vertex_at_most_the_tolerance():
    shape = quilt(gap=0.01)
    tol = default_sewing_tolerance(shape_diagonal(shape), 1e-7)
    part = mesh(prototype(shape))
    welded, rep = weld(part, tolerance_mm=tol)
    moved = np.linalg.norm(welded.positions[welded.triangles.reshape(-1)]
                           - part.positions[part.triangles.reshape(-1)], axis=1)
    print(f"\nweld: {rep.merged_points} merges, largest move {moved.max():.4f} mm (tol {tol:.4f})")
    assert rep.merged_points > 0 and 0 < moved.max() <= tol
    assert rep.max_moved_mm == pytest.approx(moved.max(), rel=1e-9)
    g_old = np.cross(*(part.positions[part.triangles[:, k]] - part.positions[part.triangles[:, 0]] for k in (1, 2)))
    g_new = np.cross(*(welded.positions[welded.triangles[:, k]] - welded.positions[welded.triangles[:, 0]]
                       for k in (1, 2)))
    assert np.all(np.einsum("ij,ij->i", g_old, g_new) > 0)  # triangle for triangle: none flipped


# --------------------------------------------------------------------------- true boundary

def test_single_panel_boundary_stays_open():
    panel = patch(0.0, SIZE, 0.0, SIZE, 7)
    tol = default_sewing_tolerance(shape_diagonal(panel), 1e-7)
    sr = sew(panel, tolerance_mm=tol)
    assert sr.free_edges == 4
    part = mesh(prototype_with_shape(prototype(panel), sr))
    _, rep = heal_mesh(part, tolerance_mm=tol, boundary_points=free_edge_points(sr.shape, tol / 2))
    assert rep.open_length_after_mm == pytest.approx(rep.open_length_before_mm, rel=1e-12)
    assert rep.open_length_after_mm == pytest.approx(sr.free_boundary_length_mm, rel=1e-3)
    assert rep.boundary_length_after_mm == pytest.approx(rep.open_length_after_mm, rel=1e-9)
    assert rep.merged_points == 0 and rep.tjunctions_fixed == 0


def test_brep_free_boundary_is_never_closed():
    # Two panels 0.03 mm apart. Sewn at 0.01 mm they stay apart: the B-rep says both
    # facing edges are true boundary. The mesh stage at 0.05 mm would close the gap, but
    # given the B-rep's free edges it keeps both panels' whole perimeters open.
    gap = 0.03
    shape = compound([patch(0.0, 45.0, 0.0, 90.0, 5), patch(45.0 + gap, 90.0, 0.0, 90.0, 7)])
    sr = sew(shape, tolerance_mm=0.01)
    assert sr.free_edges == 8
    part = mesh(prototype_with_shape(prototype(shape), sr))
    _, rep = heal_mesh(part, tolerance_mm=0.05, boundary_points=free_edge_points(sr.shape, 0.005))
    _, unguarded = heal_mesh(part, tolerance_mm=0.05)
    print(f"\ntwo panels {gap} mm apart: open {rep.open_length_before_mm:.2f} mm; with the B-rep boundary "
          f"{rep.open_length_after_mm:.2f} mm, without {unguarded.open_length_after_mm:.2f} mm")
    assert rep.open_length_after_mm == pytest.approx(sr.free_boundary_length_mm, rel=1e-3)
    assert rep.merged_points == 0 and rep.tjunctions_fixed == 0
    assert unguarded.open_length_after_mm < rep.open_length_after_mm - 150.0  # the 2 x 90 mm gap closed


# --------------------------------------------------------------------------- holes and wide cracks

OCTAHEDRON = ([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)],
              [(0, 2, 4), (2, 1, 4), (1, 3, 4), (3, 0, 4), (2, 0, 5), (1, 2, 5), (3, 1, 5), (0, 3, 5)])


def test_thin_hole_of_a_closed_mesh_is_filled_outward():
    """An octahedron with one triangle missing (8 faces, one each): a hole of three crack
    edges. A fill width over the hole's height closes it with one triangle oriented like
    its neighbours (the volume comes back, positive); under it, the hole stays open."""
    pos, tris = OCTAHEDRON
    full = synthetic(pos, tris, range(8))
    holed = synthetic(pos, tris[1:], range(1, 8))
    height = math.sqrt(1.5)  # of the missing face's triangle, over its longest edge
    out, rep = heal_mesh(holed, tolerance_mm=1e-3, fill_width_mm=height * 1.01)
    assert rep.open_edges_before == 3 and rep.holes_filled == 1
    assert rep.open_edges_after == 0 and rep.non_manifold_after == 0
    assert signed_volume(out) == pytest.approx(signed_volume(full)) and signed_volume(full) > 0
    kept, rep2 = heal_mesh(holed, tolerance_mm=1e-3, fill_width_mm=height * 0.99)
    assert rep2.holes_filled == 0 and rep2.open_edges_after == 3


def test_hole_on_the_true_boundary_is_not_filled():
    pos, tris = OCTAHEDRON
    holed = synthetic(pos, tris[1:], range(1, 8))
    p = np.asarray(pos, dtype=np.float64)
    along = np.concatenate([np.linspace(p[i], p[j], 50) for i, j in ((0, 2), (2, 4), (4, 0))])
    _, rep = heal_mesh(holed, tolerance_mm=1e-3, fill_width_mm=2.0, boundary_points=along)
    assert rep.holes_filled == 0 and rep.open_edges_after == 3
    assert rep.crack_length_after_mm == pytest.approx(0.0, abs=1e-9)


def test_crack_crossing_its_chord_is_closed_within_the_fill_width():
    """Face 0 meets face 1 along one curve: face 0 has the chord a-b, face 1 a chain that
    crosses it, 0.03 mm to either side (an S-shaped sliver no fill can cover); faces 2 and
    3 close the mesh around a and b. Under the sewing tolerance (0.01) nothing closes;
    with the chord tolerance (0.1) as fill width, face 0's triangle takes the chain, and
    only the outer boundary stays open, nothing flipped."""
    a, b, c, d, left, right = (0, 0, 0), (2, 0, 0), (1, -1, 0), (1, 1, 0), (-1, 0, 0), (3, 0, 0)
    pos = [a, b, c, (0.5, 0.03, 0), (1.0, -0.03, 0), (1.5, 0.03, 0), d, left, right]
    chain = [0, 3, 4, 5, 1]
    tris = ([(0, 2, 1)] + [(chain[i], chain[i + 1], 6) for i in range(4)]
            + [(7, 2, 0), (7, 0, 6), (1, 2, 8), (1, 8, 6)])
    part = synthetic(pos, tris, [0, 1, 1, 1, 1, 2, 2, 3, 3])
    narrow, r1 = heal_mesh(part, tolerance_mm=0.01)
    assert r1.open_edges_after == r1.open_edges_before == 9
    out, r2 = heal_mesh(part, tolerance_mm=0.01, fill_width_mm=0.1)
    assert r2.open_edges_after == 4, r2
    assert r2.open_length_after_mm == pytest.approx(4 * math.sqrt(5), rel=1e-9)
    assert r2.holes_filled == 3 and r2.flipped_triangles == 0 and r2.non_manifold_after == 0
    g = np.cross(out.positions[out.triangles[:, 1]] - out.positions[out.triangles[:, 0]],
                 out.positions[out.triangles[:, 2]] - out.positions[out.triangles[:, 0]])
    assert np.all(g[:, 2] > 0)  # every triangle still faces +z
