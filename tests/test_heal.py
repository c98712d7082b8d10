"""B-rep sewing (`prep.kernel.sew`) against real OCCT geometry: no mocks, every assertion on a
measured quantity.

The unsewn cases are built here: a 3x3 quilt of separate B-spline patches (each patch its
own surface, fitted to the same height field over its own cell, so neighbouring edges
only nearly coincide and are discretised differently), optionally pulled apart by a gap;
a box whose 6 faces are separate faces, each moved 0.02 mm outward, so all 12 edges are
gaps. Each case is sewn, meshed with prep's tessellation, healed with `prep.mesh.heal.heal_mesh`
and measured with `prep.mesh.edges.edge_stats`.

Run with -s to see the measured numbers.
"""

from __future__ import annotations

import math
import multiprocessing
import time

import cadquery as cq
import numpy as np
import pytest
from OCP.BRepGProp import BRepGProp
from OCP.GProp import GProp_GProps
from quilts import SIZE, compound, gap_box, prototype, quilt

from prep.kernel.read import CadPrototype
from prep.kernel.sew import (REASON_NO_FREE_EDGES, default_sewing_tolerance, free_boundary,
                       free_edge_points, prototype_with_shape, sew)
from prep.mesh.part import Part
from prep.kernel.tessellate import MeshSettings, mesh_prototype, shape_diagonal
from prep.mesh.edges import edge_stats
from prep.mesh.heal import heal_mesh

CHORD = 0.05         # mm, chord tolerance the cases are meshed at


# --------------------------------------------------------------------------- builders

def mesh(proto: CadPrototype) -> Part:
    part, _ = mesh_prototype(proto, MeshSettings(chord_tolerance_mm=CHORD))
    return part


def open_length(part: Part) -> float:
    return edge_stats(part.positions, part.triangles, 1e-6).open_length_mm


def face_props(face) -> tuple[float, np.ndarray]:
    props = GProp_GProps()
    BRepGProp.SurfaceProperties_s(face, props)
    c = props.CentreOfMass()
    return props.Mass(), np.array([c.X(), c.Y(), c.Z()])


def default_tol(shape) -> float:
    return default_sewing_tolerance(shape_diagonal(shape), 1e-7)


# --------------------------------------------------------------------------- tolerance

@pytest.mark.parametrize("diag, file_tol, expected", [
    (100.0, 1e-7, 0.03),        # relative floor: 3e-4 of the diagonal
    (100.0, 0.05, 0.1),         # the file's own tolerance, doubled, wins
    (0.01, 1e-7, 1e-4),         # clamped below at 0.1 um
    (0.0, 0.0, 1e-4),
    (10_000.0, 1e-7, 1.0),      # clamped above at 1 mm (a 10 m body)
    (100.0, 2.0, 1.0),          # a file claiming 2 mm gaps is still sewn at 1 mm at most
])
def test_default_sewing_tolerance(diag, file_tol, expected):
    assert default_sewing_tolerance(diag, file_tol) == pytest.approx(expected, rel=1e-12)


# --------------------------------------------------------------------------- quilt

def test_quilt_keeps_only_its_outer_boundary():
    # The acceptance case: 9 unsewn patches, 0.01 mm apart. Meshed as they come every
    # patch edge is open; sewn, meshed and healed, only the outer square is, to within 2%
    # of the free boundary OCCT's sewing reports.
    shape = quilt(gap=0.01)
    tol = default_tol(shape)
    assert 0.02 < tol < 0.05, tol  # a 128 mm diagonal: 0.038 mm, over the 0.01 mm gaps
    proto = prototype(shape)
    unsewn = open_length(mesh(proto))

    sr = sew(shape, tolerance_mm=tol)
    assert sr.skipped_reason is None and not sr.bound_hit
    assert sr.faces == sr.faces_in == 9 and sr.deleted_faces == 0 and sr.multiple_edges == 0
    assert sr.free_edges_in == 36 and sr.free_edges == 12
    assert sr.free_boundary_length_mm == pytest.approx(4 * SIZE, rel=0.01)  # curved sides
    assert sr.free_boundary_length_in_mm > 2.9 * sr.free_boundary_length_mm
    assert sorted(sr.face_origin.tolist()) == list(range(9))

    part = mesh(prototype_with_shape(proto, sr))
    sewn_open = open_length(part)
    healed, rep = heal_mesh(part, tolerance_mm=tol, boundary_points=free_edge_points(sr.shape, tol / 2))
    after = open_length(healed)
    print(f"\nquilt: tol {tol:.4f} mm; unsewn mesh open {unsewn:.2f} mm; sewing free boundary "
          f"{sr.free_boundary_length_in_mm:.2f} -> {sr.free_boundary_length_mm:.2f} mm in {sr.seconds:.4f} s; "
          f"sewn mesh open {sewn_open:.2f} mm; healed {after:.2f} mm ({rep.open_edges_after} edges)")
    assert unsewn > 2.9 * sr.free_boundary_length_mm  # before: all 24 patch-edge gaps open too
    assert after == pytest.approx(sr.free_boundary_length_mm, rel=0.02)
    assert rep.open_length_after_mm == pytest.approx(after, rel=1e-9)
    assert rep.non_manifold_after == 0 and rep.flipped_triangles == 0
    assert rep.boundary_length_after_mm == pytest.approx(after, rel=1e-6)
    assert rep.crack_length_after_mm == pytest.approx(0.0, abs=1e-6)


def test_unsewn_quilt_healed_against_sewn_boundary_closes_its_cracks():
    # The B-rep says where the true boundary is; the mesh of the unsewn patches is healed
    # against it. The patches' corners on the outer square are crack ends and boundary
    # vertices at once: the cracks must still close up to them.
    shape = quilt(gap=0.01)
    tol = default_tol(shape)
    sr = sew(shape, tolerance_mm=tol)
    part = mesh(prototype(shape))
    before = open_length(part)
    _, rep = heal_mesh(part, tolerance_mm=tol, boundary_points=free_edge_points(sr.shape, tol / 2))
    print(f"\nunsewn quilt healed: open {before:.2f} -> {rep.open_length_after_mm:.2f} mm "
          f"(sewing free boundary {sr.free_boundary_length_mm:.2f} mm), {rep.tjunctions_fixed} T-junctions, "
          f"{rep.merged_points} crack merges")
    assert rep.open_length_before_mm == pytest.approx(before, rel=1e-9) and before > 1000
    assert rep.tjunctions_fixed > 0 and rep.merged_points > 0
    assert rep.open_length_after_mm == pytest.approx(sr.free_boundary_length_mm, rel=0.02)
    assert rep.crack_length_after_mm < 0.01 * sr.free_boundary_length_mm
    assert rep.non_manifold_after == 0 and rep.flipped_triangles == 0


# --------------------------------------------------------------------------- gap box

def test_gap_box_sews_into_a_closed_mesh():
    # 6 separate faces 0.02 mm apart: every edge a gap. Sewn at the default tolerance of a
    # 100 mm box (0.052 mm) and meshed, nothing is open and nothing non-manifold.
    shape = gap_box()
    tol = default_tol(shape)
    assert tol > 0.02 * math.sqrt(2), tol
    proto = prototype(shape, colors=True)
    unsewn = mesh(proto)
    st = edge_stats(unsewn.positions, unsewn.triangles, 1e-6)
    assert st.open_edges == 24 and st.open_length_mm == pytest.approx(24 * 100.0, rel=1e-9)  # 4 sides x 6

    sr = sew(shape, tolerance_mm=tol)
    assert sr.skipped_reason is None and sr.free_edges_in == 24 and sr.free_edges == 0
    assert sr.free_boundary_length_mm == 0.0 and sr.faces == 6
    proto2 = prototype_with_shape(proto, sr)
    np.testing.assert_array_equal(proto2.face_colors, proto.face_colors[sr.face_origin])
    part = mesh(proto2)
    healed, rep = heal_mesh(part, tolerance_mm=tol, boundary_points=free_edge_points(sr.shape, tol / 2))
    final = edge_stats(healed.positions, healed.triangles, 1e-9)
    print(f"\ngap box: tol {tol:.4f} mm, sewn in {sr.seconds:.4f} s; unsewn mesh {st.open_edges} open edges "
          f"{st.open_length_mm:.1f} mm; sewn+healed {final.open_edges} open, {final.non_manifold_edges} non-manifold")
    assert final.open_edges == 0 and final.non_manifold_edges == 0
    assert rep.open_edges_after == 0 and rep.non_manifold_after == 0 and rep.flipped_triangles == 0
    assert rep.crease_splits == 8  # the corners: three normals each


# --------------------------------------------------------------------------- bounds

def test_closed_solid_is_passed_through():
    shape = cq.Workplane().box(10, 20, 30).val().wrapped
    sr = sew(shape, tolerance_mm=0.01, max_seconds=5.0)
    assert sr.skipped_reason == REASON_NO_FREE_EDGES and not sr.bound_hit
    assert sr.shape is shape and sr.free_edges == 0 and sr.faces == 6
    proto = prototype(shape)
    assert prototype_with_shape(proto, sr) is proto


def test_face_bound_skips_with_its_reason():
    shape = quilt()
    sr = sew(shape, tolerance_mm=0.03, max_faces=5)
    assert sr.skipped_reason == "face count over max_faces (9 > 5)"
    assert sr.bound_hit and sr.shape is shape
    assert sr.free_edges == sr.free_edges_in == 36
    np.testing.assert_array_equal(sr.face_origin, np.arange(9))


def test_tiny_time_bound_skips_with_its_reason():
    shape = quilt(gap=0.01)
    t0 = time.perf_counter()
    sr = sew(shape, tolerance_mm=0.03, max_seconds=1e-3)
    elapsed = time.perf_counter() - t0
    assert sr.skipped_reason == "time limit (0.001 s)"
    assert sr.bound_hit and sr.shape is shape and sr.free_edges == 36
    assert elapsed < 1.0


def test_time_bound_kills_a_long_sewing():
    # A 32 x 32 quilt (1024 patches) takes about 1 s to sew on the development machine:
    # with 0.25 s allowed, the child is killed at the deadline and the shape passes through.
    shape = quilt(k=32, gap=0.004, fit_points=(4, 5))
    t0 = time.perf_counter()
    sr = sew(shape, tolerance_mm=0.03, max_seconds=0.25)
    elapsed = time.perf_counter() - t0
    print(f"\n1024-patch quilt, 0.25 s bound: {sr.skipped_reason!r} after {elapsed:.3f} s")
    assert sr.skipped_reason == "time limit (0.25 s)" and sr.bound_hit
    assert sr.shape is shape and sr.faces == 1024
    assert 0.25 <= elapsed < 1.0
    assert not multiprocessing.active_children()  # killed and reaped


def test_sewing_in_a_child_matches_sewing_in_process():
    # The shape that comes back through BinTools serialisation must be the same shape: the
    # same faces in the same order (face_origin and colours still map), and it meshes and
    # heals to the same result.
    shape = quilt(gap=0.01)
    tol = default_tol(shape)
    proto = prototype(shape, colors=True)
    here = sew(shape, tolerance_mm=tol)
    child = sew(shape, tolerance_mm=tol, max_seconds=60.0)
    assert child.skipped_reason is None and not child.bound_hit
    for name in ("faces", "free_edges", "multiple_edges", "deleted_faces", "fixed", "fix_failed"):
        assert getattr(child, name) == getattr(here, name), name
    assert child.free_boundary_length_mm == pytest.approx(here.free_boundary_length_mm, rel=1e-9)
    np.testing.assert_array_equal(child.face_origin, here.face_origin)
    assert free_boundary(child.shape) == (here.free_edges, pytest.approx(here.free_boundary_length_mm))

    p_here, p_child = prototype_with_shape(proto, here), prototype_with_shape(proto, child)
    np.testing.assert_array_equal(p_child.face_colors, proto.face_colors[child.face_origin])
    for i, (fa, fb) in enumerate(zip(p_here.faces, p_child.faces)):
        (area_a, c_a), (area_b, c_b) = face_props(fa), face_props(fb)
        area_in, c_in = face_props(proto.faces[child.face_origin[i]])
        assert area_b == pytest.approx(area_a, rel=1e-9) and np.allclose(c_a, c_b, atol=1e-9)
        assert area_b == pytest.approx(area_in, rel=1e-3) and np.allclose(c_b, c_in, atol=tol)

    part_a, part_b = mesh(p_here), mesh(p_child)
    assert part_b.n_triangles == part_a.n_triangles
    # Colours follow triangle_face into the mesh: each triangle's face colour is its input face's.
    np.testing.assert_array_equal(part_b.face_colors[part_b.triangle_face],
                                  proto.face_colors[child.face_origin[part_b.triangle_face]])
    bpts = free_edge_points(child.shape, tol / 2)
    _, rep_a = heal_mesh(part_a, tolerance_mm=tol, boundary_points=bpts)
    _, rep_b = heal_mesh(part_b, tolerance_mm=tol, boundary_points=bpts)
    assert rep_b.open_length_after_mm == pytest.approx(rep_a.open_length_after_mm, rel=1e-9)
    assert rep_b.open_length_after_mm == pytest.approx(child.free_boundary_length_mm, rel=0.02)


def test_prototype_with_bare_shape_matches_faces_by_identity():
    shape = quilt()
    proto = prototype(shape, colors=True)
    reordered = compound(reversed(proto.faces))
    p2 = prototype_with_shape(proto, reordered)
    np.testing.assert_array_equal(p2.face_colors, proto.face_colors[::-1])


def test_a_crashing_sewing_child_is_reported_not_fatal(monkeypatch):
    # Simulates a crash inside OCCT in the forked child (the only stand-in in this file:
    # a real segfault cannot be provoked on demand). The caller gets the shape back unsewn.
    import os

    import prep.kernel.sew

    monkeypatch.setattr(prep.kernel.sew, "_sew_and_fix", lambda *args: os._exit(3))
    shape = quilt()
    sr = sew(shape, tolerance_mm=0.03, max_seconds=30.0)
    assert sr.skipped_reason == "sewing failed: sewing process died (exit code 3)"
    assert not sr.bound_hit and sr.shape is shape and sr.free_edges == 36


def test_sewing_cuts_only_where_a_t_junction_needs_it():
    """Sewing runs without cutting mode first (kernel.sew._sewn, _cutting_may_help): a
    quilt whose patches meet edge to edge sews that way, and its free edges meet only at
    corners; a patch whose edge runs along two others' (a T-junction at its middle) is
    left open without cutting, and the test sends it to cutting mode, which closes it.
    Either way only the square's outer boundary stays free."""
    from quilts import patch

    from prep.kernel import sew as S

    tol = 0.01
    plain = quilt(3)
    sewn_plain = S._sewn(plain, tol, cutting=False)[1]
    assert not S._cutting_may_help(sewn_plain, tol)
    tee = compound([patch(0.0, SIZE / 2, 0.0, SIZE, 7), patch(SIZE / 2, SIZE, 0.0, SIZE / 2, 5),
                    patch(SIZE / 2, SIZE, SIZE / 2, SIZE, 9)])
    uncut = S._sewn(tee, tol, cutting=False)[1]
    assert free_boundary(uncut)[1] > 4 * SIZE + SIZE  # the middle edge left open, both sides
    assert S._cutting_may_help(uncut, tol)
    for shape in (plain, tee):
        result = S.sew(shape, tolerance_mm=tol)
        # The outer boundary (its edges follow the sheet's height: about 362 mm).
        assert 4 * SIZE < result.free_boundary_length_mm < 4.03 * SIZE, result.free_boundary_length_mm
        assert abs(result.free_boundary_length_mm - free_boundary(S._sewn(shape, tol, cutting=True)[1])[1]) < 1e-6
