"""The tessellation stage against real OCCT geometry: no mocks, every assertion on a
measured quantity.

Parts are built with cadquery, written to STEP in tmp_path and read back with
`prep.kernel.read.read_cad`, so the whole reading path (STEP writer, XCAF reader, face order) is
exercised; the committed samples in sample_cad/ are read the same way (and meshed once per
session per tolerance: conftest.sample_mesh). The deviation that
`mesh_prototype` reports is re-measured here independently: triangle centroids are
projected onto the exact surfaces with OCCT's global projection (GeomAPI_ProjectPointOnSurf),
not the Newton/analytic shortcuts prep itself uses.

Run with -s to see the measured numbers (triangle counts, ratios, deviations).
"""

from __future__ import annotations

import math
import re
import time

import cadquery as cq
import numpy as np
import pytest
from conftest import SAMPLES, proto_from_file, signed_volume, step_proto
from OCP.BRep import BRep_Tool
from OCP.BRepGProp import BRepGProp
from OCP.BRepTools import BRepTools
from OCP.GeomAPI import GeomAPI_ProjectPointOnSurf
from OCP.GProp import GProp_GProps
from OCP.gp import gp_Pnt
from scipy.spatial import cKDTree

from prep.kernel.read import CadPrototype
from prep.errors import TessellationError
from prep.mesh.part import Part
from prep.kernel.tessellate import MeshReport, MeshSettings, mesh_prototype
from prep.mesh.edges import edge_stats

N_CHECK = 300          # centroids re-measured independently per part
COS_1DEG = math.cos(math.radians(1.0))


# --------------------------------------------------------------------------- helpers

def mesh(proto: CadPrototype, tol: float, **kw) -> tuple[Part, MeshReport]:
    return mesh_prototype(proto, MeshSettings(chord_tolerance_mm=tol, **kw))


def allowed(report: MeshReport, tol: float) -> float:
    """The deviation bound the report may claim: the request, or the file's own tolerance
    where that is coarser (and then the report must say so)."""
    assert report.guarantee in ("met", "model_tolerance"), (report.guarantee, report.message)
    if report.max_deviation_mm > tol:
        assert report.guarantee == "model_tolerance", report
    if report.guarantee == "model_tolerance":
        assert report.model_tolerance_mm > tol and report.max_deviation_mm > tol, report
    return max(tol, report.model_tolerance_mm)


def _search_box(face, surf):
    """The face's (u, v) box, widened by half its size (a boundary centroid's foot may lie outside the
    trimmed domain) but kept inside the surface's own bounds in non-periodic directions."""
    u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
    su0, su1, sv0, sv1 = surf.Bounds()
    du, dv = 0.5 * (u1 - u0) + 1e-9, 0.5 * (v1 - v0) + 1e-9
    return (*_widen(u0, u1, du, su0, su1, surf.IsUPeriodic() and surf.UPeriod()),
            *_widen(v0, v1, dv, sv0, sv1, surf.IsVPeriodic() and surf.VPeriod()))


def _widen(a, b, margin, lo, hi, period):
    if period:  # at most one period (OCCT's analytic extrema reject wider ranges)
        return (a, a + period) if b - a + 2 * margin >= period else (a - margin, b + margin)
    return max(a - margin, lo), min(b + margin, hi)


def independent_deviation(proto: CadPrototype, part: Part, n: int = N_CHECK, seed: int = 0) -> np.ndarray:
    """Distances (mm) from the centroids of a random subset of triangles to their faces'
    exact surfaces, by OCCT's global point-on-surface projection."""
    rng = np.random.default_rng(seed)
    m = part.n_triangles
    pick = rng.choice(m, size=min(n, m), replace=False)
    cent = part.positions[part.triangles[pick]].mean(axis=1)
    faces = part.triangle_face[pick]
    out = np.full(len(pick), np.nan)
    proj = GeomAPI_ProjectPointOnSurf()
    for fi in np.unique(faces):
        face = proto.faces[int(fi)]
        surf = BRep_Tool.Surface_s(face)  # located copy: the part frame
        proj.Init(surf, *_search_box(face, surf))
        for k in np.nonzero(faces == fi)[0]:
            proj.Perform(gp_Pnt(*cent[k]))
            assert proj.NbPoints() > 0, f"no projection of {cent[k]} onto face {fi}"
            out[k] = proj.LowerDistance()
    return out


def check_independently(proto, part, report, bound, seed=0) -> float:
    """Assert the independently measured centroid deviations hold `bound` and do not
    exceed what prep reported (prep measures these very centroids). Returns the max."""
    d = independent_deviation(proto, part, seed=seed)
    worst = float(d.max())
    assert np.all(d <= bound * 1.001 + 1e-9), f"independent max {worst:.6g} mm > bound {bound:g} mm"
    assert worst <= report.max_deviation_mm * 1.001 + 1e-9, (worst, report.max_deviation_mm)
    return worst


def tri_geometry(part: Part) -> tuple[np.ndarray, np.ndarray]:
    """(m, 3) unnormalised geometric normals (right-hand rule) and (m,) triangle areas."""
    p, t = part.positions, part.triangles
    g = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    return g, 0.5 * np.linalg.norm(g, axis=1)


def normal_agreement(part: Part) -> np.ndarray:
    """(m,) dot of each triangle's geometric normal with the sum of its vertex normals."""
    g, _ = tri_geometry(part)
    vn = part.normals[part.triangles].astype(np.float64).sum(axis=1)
    return np.einsum("ij,ij->i", g, vn)


def assert_finite(part: Part) -> None:
    # face_colors is excluded: NaN rows there mean "no colour of its own" by contract.
    for name in ("positions", "normals", "surface_uv"):
        arr = getattr(part, name)
        assert np.all(np.isfinite(arr)), f"{name}: {int((~np.isfinite(arr)).sum())} non-finite values"
    rows = np.isnan(part.face_colors)
    assert np.all(rows.all(axis=1) | ~rows.any(axis=1)), "face colour rows partly NaN"
    assert part.color is None or np.all(np.isfinite(part.color))
    assert part.triangles.min() >= 0 and part.triangles.max() < len(part.positions)


def assert_unit_normals(part: Part) -> None:
    length = np.linalg.norm(part.normals.astype(np.float64), axis=1)
    assert np.all(np.abs(length - 1.0) < 1e-6), f"worst | |n| - 1 | = {np.abs(length - 1).max():.3g}"


def brep_volume_area(proto: CadPrototype) -> tuple[float, float]:
    g = GProp_GProps()
    BRepGProp.VolumeProperties_s(proto.shape, g)
    a = GProp_GProps()
    BRepGProp.SurfaceProperties_s(proto.shape, a)
    return g.Mass(), a.Mass()


# --------------------------------------------------------------------------- 1 samples

@pytest.mark.parametrize("tol", [0.5, 0.1, 0.02])
@pytest.mark.parametrize("name", ["rim.step", "body_panel.step", "patches.igs"])
def test_sample_deviation_within_tolerance(sample_mesh, name, tol):
    # The core promise: on real parts (solid, open B-spline shell, inch IGES quilt) the
    # reported deviation holds the request, and an independent measurement agrees.
    proto, part, report = sample_mesh(name, tol)
    bound = allowed(report, tol)
    assert report.triangles == part.n_triangles > 0
    assert report.max_deviation_mm <= bound
    worst = check_independently(proto, part, report, bound)
    print(f"{name} tol {tol}: {report.triangles} tris, reported max {report.max_deviation_mm:.5g} mm, "
          f"independent max {worst:.5g} mm, {report.guarantee}")


# --------------------------------------------------------------------------- 2 growth

def _growth_part(kind, tmp_path):
    if kind == "body_panel":
        return proto_from_file(SAMPLES / "body_panel.step")
    if kind == "sphere":
        return step_proto(cq.Workplane().sphere(50), tmp_path, "sphere")
    return step_proto(cq.Workplane().cylinder(100, 50), tmp_path, "cylinder")


@pytest.mark.parametrize("kind", ["body_panel", "sphere", "cylinder"])
def test_triangle_count_doubles_when_tolerance_halves(kind, tmp_path):
    # Doubly curved surfaces need N ~ 1/tol triangles: a count off that law means the
    # mesher over- or under-refines (and the budget prediction is wrong).
    proto = _growth_part(kind, tmp_path)
    counts = []
    for tol in (0.2, 0.1, 0.05):
        part, report = mesh(proto, tol)
        assert report.max_deviation_mm <= allowed(report, tol)
        counts.append(report.triangles)
    ratios = [counts[i + 1] / counts[i] for i in range(2)]
    print(f"{kind}: triangles {counts}, ratios {[round(r, 3) for r in ratios]}")
    if kind == "cylinder":  # singly curved: ~sqrt(2), informative only
        assert counts[0] <= counts[1] <= counts[2]
    else:
        assert all(1.5 <= r <= 2.6 for r in ratios), ratios


# --------------------------------------------------------------------------- 3 tiny

@pytest.mark.parametrize("kind", ["sphere", "filleted_box"])
def test_tiny_part_at_one_micron(kind, tmp_path):
    # 0.8 mm parts at 1 um push OCCT far below its default minimum segment size: the
    # mesh must still hold the tolerance and carry clean, unit normals.
    shape = (cq.Workplane().sphere(0.4) if kind == "sphere"
             else cq.Workplane().box(0.8, 0.8, 0.8).edges().fillet(0.2))
    proto = step_proto(shape, tmp_path, kind)
    tol = 0.001
    part, report = mesh(proto, tol)
    assert report.guarantee in ("met", "model_tolerance")
    assert report.max_deviation_mm <= tol
    assert_finite(part)
    assert_unit_normals(part)
    worst = check_independently(proto, part, report, tol)
    print(f"tiny {kind}: {report.triangles} tris, reported {report.max_deviation_mm:.4g} mm, "
          f"independent {worst:.4g} mm")


# --------------------------------------------------------------------------- 4 budget

def _car_body(tmp_path):
    """A 5 m x 2 m x 1.5 m lofted B-spline body."""
    body = (cq.Workplane("YZ").workplane(offset=-2500).ellipse(300, 200)
            .workplane(offset=1200).ellipse(1000, 750)
            .workplane(offset=2600).ellipse(900, 700)
            .workplane(offset=1200).ellipse(200, 150)
            .loft(ruled=False))
    return step_proto(body, tmp_path, "car_body")


def test_huge_request_fails_fast_with_advice(tmp_path):
    # A 5 m body at 0.01 mm would need millions of triangles: it must stop before meshing
    # with an actionable one-line message, not exhaust memory or run for hours.
    proto = _car_body(tmp_path)
    budget = 1_000_000  # the estimate at 0.01 mm is about 2.0 M
    t0 = time.perf_counter()
    with pytest.raises(TessellationError) as info:
        mesh(proto, 0.01, max_triangles=budget)
    elapsed = time.perf_counter() - t0
    msg = str(info.value)
    print(f"raised after {elapsed:.2f} s: {msg}")
    assert elapsed < 30.0
    assert "\n" not in msg and "\r" not in msg
    assert "max_triangles" in msg
    found = re.search(r"tolerance to about ([0-9.]+(?:e[-+]?\d+)?) mm", msg)
    assert found, msg
    suggested = float(found.group(1))
    assert 0.01 < suggested < 1.0

    # The same body at a sensible tolerance converts.
    part, report = mesh(proto, 1.0, max_triangles=budget)
    assert report.max_deviation_mm <= allowed(report, 1.0)
    assert 0 < report.triangles < budget
    assert_finite(part)
    # The advice is honest: extrapolating the measured 1 mm count by N ~ 1/tol, the
    # suggested tolerance lands near the budget (within a factor of 2).
    extrapolated = report.triangles * 1.0 / suggested
    print(f"1 mm: {report.triangles} tris, max {report.max_deviation_mm:.4g} mm; "
          f"at the suggested {suggested} mm about {extrapolated:,.0f} tris")
    assert budget / 2 <= extrapolated <= budget * 2


# --------------------------------------------------------------------------- 5 far away

def _far_part(kind):
    if kind == "filleted_box_with_hole":
        return cq.Workplane().box(40, 30, 20).edges().fillet(5).faces(">Z").workplane().hole(8)
    return cq.Workplane().cylinder(30, 10).edges().fillet(3)


@pytest.mark.parametrize("kind", ["filleted_box_with_hole", "filleted_cylinder"])
def test_part_far_from_origin_meshes_like_at_origin(kind, tmp_path):
    # Parts placed 4 m out in a car's frame lose float precision in careless code: the
    # mesh, its deviation and its normals must be those of the same part at the origin.
    assert_far_meshes_like_origin(kind, tmp_path)


def assert_far_meshes_like_origin(kind, tmp_path, **kw):
    """The far-from-origin checks, with MeshSettings options `kw` (tests/test_optimize.py
    runs them with the optimize stage on)."""
    shape = _far_part(kind)
    shift = np.array([4000.0, 4000.0, 4000.0])
    tol = 0.05
    p0, r0 = mesh(step_proto(shape, tmp_path, "origin"), tol, **kw)
    far_proto = step_proto(shape.translate(tuple(shift)), tmp_path, "far")
    p1, r1 = mesh(far_proto, tol, **kw)
    print(f"{kind}: origin {r0.triangles} tris max {r0.max_deviation_mm:.9g}; "
          f"far {r1.triangles} tris max {r1.max_deviation_mm:.9g}")
    assert r1.max_deviation_mm <= allowed(r1, tol)
    assert abs(r1.max_deviation_mm - r0.max_deviation_mm) <= 1e-6
    assert r1.triangles == r0.triangles
    assert np.array_equal(np.bincount(p0.triangle_face, minlength=p0.n_faces),
                          np.bincount(p1.triangle_face, minlength=p1.n_faces))
    check_independently(far_proto, p1, r1, tol)
    flipped = []
    for i in range(p0.n_faces):
        a, b = p0.vertex_face == i, p1.vertex_face == i
        dist, j = cKDTree(p0.positions[a]).query(p1.positions[b] - shift)
        assert dist.max() <= 1e-6, f"face {i}: vertices moved by {dist.max():.3g} mm"
        dots = np.einsum("ij,ij->i", p0.normals[a][j].astype(np.float64), p1.normals[b].astype(np.float64))
        if dots.min() < 1 - 1e-6:
            flipped.append((i, round(float(dots.min()), 6)))
    assert not flipped, f"(face, min dot) whose normals differ between origin and far copy: {flipped}"


# --------------------------------------------------------------------------- 6 singular points

def test_sphere_poles_normals(tmp_path):
    # Sphere poles are parametric singularities (Su x Sv = 0): normals there must still be
    # finite, unit and along the axis, and the whole sphere must face outward.
    r, tol = 20.0, 0.01
    proto = step_proto(cq.Workplane().sphere(r), tmp_path, "sphere")
    part, report = mesh(proto, tol)
    assert report.max_deviation_mm <= allowed(report, tol)
    assert_finite(part)
    assert_unit_normals(part)
    n = part.normals.astype(np.float64)
    p = part.positions
    radial = np.einsum("ij,ij->i", n, p) / np.linalg.norm(p, axis=1)
    assert radial.min() > 0.99, radial.min()  # outward (and near radial) everywhere
    for sign in (1.0, -1.0):
        pole = np.linalg.norm(p - [0.0, 0.0, sign * r], axis=1) < 1e-6
        assert pole.any(), "no vertex at the pole"
        assert np.all(n[pole, 2] * sign >= COS_1DEG), n[pole]
    _, area = tri_geometry(part)
    good = area > 1e-12
    agree = normal_agreement(part)
    per_vertex = np.einsum("ijk,ik->ij", part.normals[part.triangles].astype(np.float64),
                           tri_geometry(part)[0])
    print(f"sphere: {report.triangles} tris, max {report.max_deviation_mm:.4g} mm, "
          f"{int((~good).sum())} zero-area triangles")
    assert np.all(agree[good] > 0) and np.all(per_vertex[good] > 0)
    check_independently(proto, part, report, tol)


def test_cone_apex_normals(tmp_path):
    # A cone apex is a degenerated edge with no tangent plane: its normals must not be NaN,
    # must point along the axis (the only symmetric choice), and the triangles around it
    # must keep facing outward.
    tol = 0.01
    proto = step_proto(cq.Workplane().add(cq.Solid.makeCone(10, 0, 20)), tmp_path, "cone")
    part, report = mesh(proto, tol)
    assert report.max_deviation_mm <= allowed(report, tol)
    assert_finite(part)
    assert_unit_normals(part)
    g, area = tri_geometry(part)
    good = area > 1e-12
    per_vertex = np.einsum("ijk,ik->ij", part.normals[part.triangles].astype(np.float64), g)
    assert np.all(normal_agreement(part)[good] > 0) and np.all(per_vertex[good] > 0)
    volume, _ = brep_volume_area(proto)
    assert signed_volume(part) > 0.9 * volume  # outward winding
    check_independently(proto, part, report, tol)
    apex = np.linalg.norm(part.positions - [0.0, 0.0, 20.0], axis=1) < 1e-6
    assert apex.any(), "no vertex at the apex"
    off_axis = np.degrees(np.arccos(np.clip(part.normals[apex, 2].astype(np.float64), -1, 1)))
    print(f"cone: {report.triangles} tris, max {report.max_deviation_mm:.4g} mm, "
          f"{int(apex.sum())} apex vertices at {np.round(off_axis, 2).tolist()} deg off axis, "
          f"{int((~good).sum())} zero-area triangles")
    assert np.all(off_axis <= 1.0), f"apex normals {off_axis} deg off the axis"


# --------------------------------------------------------------------------- 7 degenerate

def _degenerate_part(kind):
    y0, tilt_deg = 9.99, 0.057  # a plane 1 mrad off the top face, crossing it 0.01 mm from an edge
    near_parallel = (cq.Workplane().box(100, 100, 10).translate((0, y0, 10))
                     .rotate((0, y0, 5), (1, y0, 5), tilt_deg))
    parts = {
        # 0.001 mm thick lip: side faces 1 um tall.
        "box_with_1um_slab": cq.Workplane().box(20, 20, 10)
        .union(cq.Workplane().box(30, 30, 0.001).translate((0, 0, 5.0005))),
        # 1 um cylindrical band (curved sliver face).
        "cylinder_with_1um_disc": cq.Workplane().cylinder(10, 10)
        .union(cq.Workplane().cylinder(0.001, 15).translate((0, 0, 5.0005))),
        # Nearly parallel cut: a 20 x 0.01 mm strip of the old top face and wedge slivers.
        "near_parallel_cut": cq.Workplane().box(20, 20, 10).cut(near_parallel),
        # Near-tangent cut of a cylinder: a 0.09 mm planar strip.
        "near_tangent_cut": cq.Workplane().cylinder(30, 10)
        .cut(cq.Workplane().box(10, 100, 100).translate((9.9999 + 5, 0, 0))),
        # Degenerated edges (apex, pole) meeting at a boolean seam.
        "cone_on_sphere": cq.Workplane().add(cq.Solid.makeCone(5, 0, 10))
        .union(cq.Workplane().sphere(3).translate((0, 0, -1))),
    }
    return parts[kind]


@pytest.mark.parametrize("kind", ["box_with_1um_slab", "cylinder_with_1um_disc", "near_parallel_cut",
                                  "near_tangent_cut", "cone_on_sphere"])
def test_degenerate_and_sliver_faces(kind, tmp_path):
    # Slivers and degenerated edges are where meshers emit zero-area triangles, NaN
    # normals or nothing at all; the part and its report must stay sound.
    tol = 0.01
    proto = step_proto(_degenerate_part(kind), tmp_path, kind)
    part, report = mesh(proto, tol)
    assert_finite(part)
    assert_unit_normals(part)
    _, area = tri_geometry(part)
    zero = area <= 1e-12
    assert np.all(np.isfinite(part.normals[part.triangles[zero]])), "zero-area triangles with NaN normals"
    # The report describes this part.
    assert report.triangles == part.n_triangles > 0
    assert report.faces == len(proto.faces) == part.n_faces
    unmeshed = part.n_faces - len(np.unique(part.triangle_face))
    assert report.faces_unmeshed == unmeshed == 0
    assert report.max_deviation_mm <= allowed(report, tol)
    es = edge_stats(part.positions, part.triangles, 1e-6)
    print(f"{kind}: {len(proto.faces)} faces, {report.triangles} tris, max {report.max_deviation_mm:.3g} mm, "
          f"{report.guarantee}, {int(zero.sum())} zero-area tris, smallest {area.min():.3g} mm2, {es}")
    assert es.open_edges == 0 and es.non_manifold_edges == 0, es
    check_independently(proto, part, report, allowed(report, tol))


# --------------------------------------------------------------------------- 8 reversed faces

def _cut_part(kind):
    wp = cq.Workplane().box(60, 40, 20)
    if kind == "filleted_box_cut":
        wp = wp.edges().fillet(4)
    wp = wp.faces(">Z").workplane().rarray(20, 20, 3, 2).hole(6)
    wp = wp.cut(cq.Workplane().sphere(5))  # closed inner cavity: a reversed sphere
    return wp.cut(cq.Workplane().box(10, 50, 5).translate((0, 0, 10)))  # slot


@pytest.mark.parametrize("kind", ["box_cut", "filleted_box_cut"])
def test_boolean_cut_orientation_and_closure(kind, tmp_path):
    # Boolean cuts leave REVERSED faces (hole walls, cavities): winding and normals must
    # both be flipped for them, and shared edges must stay conforming (a closed mesh).
    tol = 0.02
    proto = step_proto(_cut_part(kind), tmp_path, kind)
    part, report = mesh(proto, tol)
    assert report.max_deviation_mm <= allowed(report, tol)
    assert_finite(part)
    agree = normal_agreement(part) > 0
    es = edge_stats(part.positions, part.triangles, 1e-6)
    volume, area = brep_volume_area(proto)
    vol_mesh = signed_volume(part)
    bad_faces = sorted({int(f) for f in part.triangle_face[~agree]})
    print(f"{kind}: {len(proto.faces)} faces, {report.triangles} tris, {agree.mean():.5f} agree, "
          f"faces with disagreeing triangles {bad_faces}, {es}, volume mesh {vol_mesh:.1f} vs B-rep {volume:.1f}")
    assert es.open_edges == 0 and es.non_manifold_edges == 0, es
    # Winding is outward: the enclosed volume is right to within the chord error.
    assert abs(vol_mesh - volume) <= area * tol, (vol_mesh, volume)
    assert agree.mean() > 0.999, f"vertex normals disagree with the winding on faces {bad_faces}"
    check_independently(proto, part, report, tol)


# --------------------------------------------------------------------------- 9 re-tessellation

def test_retessellation_is_explicit(tmp_path):
    # OCCT keeps a triangulation on the shape and reuses it when it is fine enough: a
    # coarse request after a fine one must not silently return the fine mesh.
    proto = step_proto(cq.Workplane().sphere(100), tmp_path, "sphere")
    part1, r1 = mesh(proto, 1.0)
    part2, r2 = mesh(proto, 0.1)
    part3, r3 = mesh(proto, 1.0)
    print(f"1.0 -> {r1.triangles}, 0.1 -> {r2.triangles}, 1.0 -> {r3.triangles}; "
          f"max {r1.max_deviation_mm:.4g} / {r2.max_deviation_mm:.4g} / {r3.max_deviation_mm:.4g} mm")
    assert r2.triangles > 2 * r1.triangles
    assert r2.max_deviation_mm <= 0.1 < r1.max_deviation_mm <= 1.0
    assert r3.triangles == r1.triangles == part3.n_triangles
    assert r3.max_deviation_mm == pytest.approx(r1.max_deviation_mm, abs=1e-9)


# --------------------------------------------------------------------------- 10 edge length

def test_max_edge_length(tmp_path):
    # Long thin triangles on big flat faces shade badly and break vertex-based effects;
    # the edge limit must hold everywhere without opening the closed mesh.
    tol, max_len = 0.1, 50.0
    proto = step_proto(cq.Workplane().box(1000, 1000, 1000).edges().fillet(50), tmp_path, "big_box")
    part, report = mesh(proto, tol, max_edge_length_mm=max_len)
    p, t = part.positions, part.triangles
    lengths = np.linalg.norm(p[t] - p[t[:, [1, 2, 0]]], axis=2)
    es = edge_stats(p, t, 1e-6)
    print(f"big box: {report.triangles} tris, longest edge {lengths.max():.3f} mm, "
          f"max {report.max_deviation_mm:.4g} mm, {es}")
    assert lengths.max() <= max_len + 1e-9
    assert es.open_edges == 0 and es.non_manifold_edges == 0, es
    assert report.max_deviation_mm <= allowed(report, tol)
    assert_finite(part)
    check_independently(proto, part, report, tol)


# --------------------------------------------------------------------------- area check

def test_area_check_flags_a_mesh_over_a_hole():
    """`_area_mismatch` compares each face's mesh area with its trimmed B-rep area. A
    40 x 40 mm plate face with a 30 mm hole, given the mesh of the same plate without the
    hole (what OCCT writes when it ignores an inner wire), is flagged with both areas; its
    own mesh, and a curved face's own mesh at a coarse tolerance, are not."""
    from prep.kernel import tessellate as ts

    holed = cq.Workplane().rect(40, 40).circle(15).extrude(2).faces(">Z").val().wrapped
    plain = cq.Workplane().rect(40, 40).extrude(2).faces(">Z").val().wrapped
    cyl = cq.Workplane().cylinder(30, 10).faces("not(|Z)").val().wrapped  # the mantle
    meshes = {}
    for name, face in (("holed", holed), ("plain", plain), ("cyl", cyl)):
        BRepTools.Clean_s(face)
        ts._run_mesher(face, 0.5, math.radians(30), "delabella")
        meshes[name] = ts._extract_face(face)
    hole_area = 40 * 40 - math.pi * 15 ** 2
    (hit,) = ts._area_mismatch([holed], [meshes["plain"]], 0.5)
    assert hit[0] == 0 and hit[1] == pytest.approx(1600, rel=1e-9) and hit[2] == pytest.approx(hole_area, rel=1e-4)
    assert ts._area_mismatch([holed], [meshes["holed"]], 0.5) == []
    assert ts._area_mismatch([cyl], [meshes["cyl"]], 0.5) == []


def test_tiny_faces_are_not_refined_by_the_angle_alone():
    # bearing.iges: B-spline faces 0.02 mm across. Below a deflection's worth the angular
    # criterion alone refines (each segment turns by angle_deg whatever its chord error),
    # down to BRepMesh's MinSize: at 0.01 of the deflection it took 6,862 triangles at
    # 0.1 mm to measure 0.0007 mm; at OCCT's own 0.1 (tessellate.MIN_SIZE) 815, and the
    # guarantee still holds every face.
    from conftest import CORPUS, corpus_missing

    if corpus_missing():
        pytest.skip(corpus_missing())
    proto = proto_from_file(CORPUS / "occt" / "bearing.iges")
    part, rep = mesh_prototype(proto, MeshSettings(chord_tolerance_mm=0.1))
    print(f"\nbearing at 0.1 mm: {part.n_triangles} triangles, {rep.max_deviation_mm:.4f} mm")
    assert rep.guarantee == "met" and rep.max_deviation_mm <= 0.1
    assert part.n_triangles <= 1500
    d = independent_deviation(proto, part, n=1000, seed=2)
    assert float(np.nanmax(d)) <= 0.1


def test_interior_angle_reaches_brepmesh(tmp_path):
    # tessellation.angle_interior_deg: BRepMesh's angle inside the faces (None: angle_deg).
    # On a lofted B-spline side at 1 mm, where the angle and not the chord decides, 40
    # degrees takes fewer triangles than the default 20 (measured: 674 -> 350), the corner
    # normals of a triangle spread further apart, and the guarantee and the open edges are
    # the same. (BRepMesh's own meshers for the analytic kinds, spheres and tori, take no
    # interior angle: the same triangles either way.)
    import cadquery as cq
    from conftest import step_proto

    from prep.kernel.optimize import _normal_spread_deg
    from prep.mesh.edges import coincidence_eps, edge_stats

    loft = cq.Workplane().circle(20).workplane(offset=30).circle(10).workplane(offset=30).circle(25).loft()
    proto = step_proto(loft, tmp_path, "loft")
    got = {}
    for interior in (None, 40.0):
        part, rep = mesh(proto, 1.0, angle_deg=20.0, angle_interior_deg=interior)
        assert rep.max_deviation_mm <= allowed(rep, 1.0)
        spread = _normal_spread_deg(part.normals.astype(np.float64), part.triangles)
        st = edge_stats(part.positions, part.triangles, coincidence_eps(part.positions))
        got[interior] = (part.n_triangles, float(np.median(spread)), st.open_edges, st.non_manifold_edges)
    print(f"\nloft at 1 mm: interior 20 deg {got[None]}, 40 deg {got[40.0]}")
    assert got[40.0][0] < 0.8 * got[None][0]
    assert got[40.0][1] > got[None][1]
    assert got[40.0][2:] == got[None][2:]
