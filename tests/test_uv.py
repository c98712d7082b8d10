"""Texture coordinates (prep.mesh.uv) on real OCCT meshes of cadquery shapes and the sample rim,
with real xatlas: density (mm of surface per texcoord unit), orientation, overlap of
atlas charts, vertex splitting of welded input, the xatlas time bound, degenerate input.

Units: mm; texcoords in texture repeats.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import sys

import cadquery as cq
import numpy as np
import pytest
from OCP.BRepAdaptor import BRepAdaptor_Surface
from quilts import prototype

from prep.kernel.read import CadPrototype
from prep.mesh.part import Part
from prep.kernel.tessellate import MeshSettings, mesh_prototype
from prep.kernel.surface import FaceSurfaces  # noqa: E402
from prep.mesh.uv import (UVSettings, _run_xatlas, _xatlas_options, atlas_texcoords, surface_texcoords,
                     texcoord_areas, texcoords)
from prep.mesh.heal import heal_mesh

MM = 10.0  # mm per repeat in most tests: several repeats across each test part


# --------------------------------------------------------------------------- builders

def meshed(shape, chord: float = 0.05) -> tuple[CadPrototype, Part]:
    """(prototype, its unwelded mesh) of a cadquery Workplane or a prototype."""
    proto = shape if isinstance(shape, CadPrototype) else prototype(shape)
    part, _ = mesh_prototype(proto, MeshSettings(chord_tolerance_mm=chord))
    return proto, part


def healed(part: Part, **kw) -> Part:
    return heal_mesh(part, tolerance_mm=0.01, **kw)[0]


def edge_ratios(part: Part, mm: float) -> np.ndarray:
    """(3D length) / (texcoord length x mm) of every edge of the triangles with area."""
    P, T = part.positions, part.triangles
    tc = part.texcoord.astype(np.float64)
    p = P[T]
    real = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1) > 1e-12
    t = T[real]
    e3 = np.linalg.norm(P[t[:, [1, 2, 0]]] - P[t], axis=2).ravel()
    et = np.linalg.norm(tc[t[:, [1, 2, 0]]] - tc[t], axis=2).ravel() * mm
    return e3 / et


def areas3(part: Part) -> np.ndarray:
    p = part.positions[part.triangles]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def same_corners(a: Part, b: Part) -> bool:
    """Every triangle's corner positions are, bit for bit, the same in a and b."""
    return a.triangles.shape == b.triangles.shape and np.array_equal(
        a.positions[a.triangles], b.positions[b.triangles])


def overlapping_pairs(texcoord: np.ndarray, triangles: np.ndarray) -> int:
    """Pairs of triangles whose texcoord triangles overlap with interior (not just touch),
    by the separating-axis test on candidate pairs from a sweep of their boxes. Exact up to
    eps: touching along a shared edge or vertex is no overlap."""
    q = texcoord.astype(np.float64)[triangles]
    a, b = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    keep = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) > 0
    q = q[keep]
    m = len(q)
    extent = float(np.abs(q).max(initial=1.0))
    eps = 1e-6 * extent  # float32 texcoords of this size keep ~1e-7 relative
    lo, hi = q.min(axis=1), q.max(axis=1)
    order = np.argsort(lo[:, 0], kind="stable")
    q, lo, hi = q[order], lo[order], hi[order]
    end = np.searchsorted(lo[:, 0], hi[:, 0] - eps, side="left")  # j < end: x ranges meet
    counts = np.maximum(end - np.arange(m) - 1, 0)
    i = np.repeat(np.arange(m), counts)
    j = i + 1 + (np.arange(len(i)) - np.repeat(np.cumsum(counts) - counts, counts))
    ok = (lo[j, 1] < hi[i, 1] - eps) & (lo[i, 1] < hi[j, 1] - eps)
    i, j = i[ok], j[ok]
    overlaps = 0
    for s in range(0, len(i), 200_000):
        qi, qj = q[i[s:s + 200_000]], q[j[s:s + 200_000]]
        separated = np.zeros(len(qi), dtype=bool)
        for tri in (qi, qj):
            for k in range(3):
                e = tri[:, (k + 1) % 3] - tri[:, k]
                n = np.stack([-e[:, 1], e[:, 0]], axis=1)
                n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
                pi = np.einsum("tkc,tc->tk", qi, n)
                pj = np.einsum("tkc,tc->tk", qj, n)
                separated |= (pi.max(axis=1) <= pj.min(axis=1) + eps) | (pj.max(axis=1) <= pi.min(axis=1) + eps)
        overlaps += int((~separated).sum())
    return overlaps


def sub_part(part: Part, tris, extra=None, extra_tris=None) -> Part:
    """A Part of some of `part`'s triangles (vertices compacted), plus optional extra
    vertices `extra` = (positions (k, 3), (u, v) (k, 2)), with vertex 0's normal and face,
    and triangles `extra_tris` over all of them."""
    t = np.asarray(tris)
    used, inv = np.unique(part.triangles[t], return_inverse=True)
    fields = dict(positions=part.positions[used], normals=part.normals[used],
                  surface_uv=part.surface_uv[used], vertex_face=part.vertex_face[used],
                  triangles=inv.reshape(-1, 3).astype(np.int64), triangle_face=part.triangle_face[t],
                  triangle_deviation=None)  # a made-up mesh: nothing of it was measured
    if extra is not None:
        k = len(extra[0])
        fields["positions"] = np.concatenate([fields["positions"], extra[0]])
        fields["normals"] = np.concatenate([fields["normals"], np.repeat(fields["normals"][:1], k, axis=0)])
        fields["surface_uv"] = np.concatenate([fields["surface_uv"], extra[1]])
        fields["vertex_face"] = np.concatenate([fields["vertex_face"], np.repeat(fields["vertex_face"][:1], k)])
        fields["triangles"] = np.concatenate([fields["triangles"], np.asarray(extra_tris, dtype=np.int64)])
        fields["triangle_face"] = np.concatenate(
            [fields["triangle_face"], np.repeat(fields["triangle_face"][:1], len(extra_tris))])
    return dataclasses.replace(part, **fields)


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def cylinder():
    return meshed(cq.Workplane().cylinder(20, 5))


@pytest.fixture(scope="module")
def box():
    return meshed(cq.Workplane().box(30, 20, 10))


@pytest.fixture(scope="module")
def filleted():
    proto, part = meshed(cq.Workplane().box(20, 20, 20).edges().fillet(4))
    return proto, healed(part)


@pytest.fixture(scope="module")
def rim(sample_mesh):
    proto, part, _ = sample_mesh("rim.step", 0.5)
    return proto, healed(part)


@pytest.fixture(scope="module")
def rim_atlas(rim):
    proto, part = rim
    return atlas_texcoords(part, UVSettings(mm_per_repeat=MM), surfaces=FaceSurfaces(proto.faces))


@pytest.fixture(scope="module")
def rim_dense(sample_mesh):
    """The rim at 0.2 mm and its atlas: enough triangles that xatlas takes long enough to
    be stopped mid-run (at 0.5 mm it took 0.89 s here once BRepMesh was given its edges
    at the tolerance, too short for a bound of 40% of it above 0.5 s)."""
    proto, part, _ = sample_mesh("rim.step", 0.2)
    part = healed(part)
    return (proto, part), atlas_texcoords(part, UVSettings(mm_per_repeat=MM), surfaces=FaceSurfaces(proto.faces))


@pytest.fixture(scope="module")
def filleted_atlas(filleted):
    proto, part = filleted
    return atlas_texcoords(part, UVSettings(mm_per_repeat=MM), surfaces=FaceSurfaces(proto.faces))


# --------------------------------------------------------------------------- surface mode

@pytest.mark.parametrize("welded", [False, True])
def test_surface_density_cylinder(cylinder, welded):
    proto, part = cylinder
    part = healed(part) if welded else part
    out, rep = surface_texcoords(part, FaceSurfaces(proto.faces), UVSettings(mode="surface", mm_per_repeat=MM))
    r = edge_ratios(out, MM)
    assert abs(np.median(r) - 1) < 0.02
    assert np.percentile(np.maximum(r, 1 / r), 99) < 1.10
    assert abs(rep.stretch_median - np.median(r)) < 1e-6  # the report measures the same
    assert np.isfinite(out.texcoord).all()
    # Not mirrored, none collapsed: every triangle with area keeps a positive texcoord area.
    assert (texcoord_areas(out.texcoord, out.triangles)[areas3(out) > 1e-12] > 0).all()
    assert rep.mirrored_triangles == 0 and rep.collapsed_triangles == 0


def test_surface_density_exact_on_planes(box):
    proto, part = box
    out, rep = surface_texcoords(healed(part), FaceSurfaces(proto.faces), UVSettings(mode="surface", mm_per_repeat=MM))
    r = edge_ratios(out, MM)
    assert np.abs(r - 1).max() < 1e-6
    assert (texcoord_areas(out.texcoord, out.triangles) > 0).all()
    # Per face, texcoords start in [0, 1): whole repeats are subtracted.
    for f in range(out.n_faces):
        tc = out.texcoord[out.vertex_face == f]
        assert (tc.min(axis=0) >= -1e-6).all() and (tc.min(axis=0) < 1).all()


def test_surface_welded_input_is_split_per_face(filleted):
    """A weld without keep_uv_seams shares vertices across the fillets' tangent edges; the
    output gives each face its own vertices, with (u, v) valid on that face's surface."""
    proto, part = filleted
    out, rep = surface_texcoords(part, FaceSurfaces(proto.faces), UVSettings(mode="surface", mm_per_repeat=MM))
    assert rep.vertices_after > rep.vertices_before == len(part.positions)
    assert rep.projected_vertices > 0
    assert out.triangles.min() >= 0 and out.triangles.max() < len(out.positions)
    assert same_corners(part, out)
    assert np.array_equal(out.triangle_face, part.triangle_face)
    # Every corner's vertex belongs to its triangle's face ...
    assert (out.vertex_face[out.triangles] == out.triangle_face[:, None]).all()
    # ... and its (u, v) is that face's: the surface there is the vertex (within the weld).
    worst = 0.0
    for f in range(out.n_faces):
        vs = np.flatnonzero(out.vertex_face == f)
        ad = BRepAdaptor_Surface(proto.faces[f], False)
        pts = np.array([ad.Value(u, v).Coord() for u, v in out.surface_uv[vs]])
        worst = max(worst, float(np.linalg.norm(pts - out.positions[vs], axis=1).max()))
    assert worst < 0.011  # the heal tolerance: welded points sit within it of each copy
    assert (texcoord_areas(out.texcoord, out.triangles)[areas3(out) > 1e-12] > 0).all()
    assert abs(np.median(edge_ratios(out, MM)) - 1) < 0.02


def test_surface_welded_seam_equals_unwelded(cylinder):
    """The welded cylinder's seam vertices are split again, and the texcoords of every
    triangle equal those made from the unwelded mesh."""
    proto, part = cylinder
    welded = healed(part)
    assert len(welded.positions) < len(part.positions)  # the seam was welded
    assert same_corners(part, welded)
    s = UVSettings(mode="surface", mm_per_repeat=MM)
    a, ra = surface_texcoords(part, FaceSurfaces(proto.faces), s)
    b, rb = surface_texcoords(welded, FaceSurfaces(proto.faces), s)
    assert rb.vertices_after > rb.vertices_before
    assert rb.vertices_after == ra.vertices_after == len(part.positions)
    assert np.allclose(a.texcoord[a.triangles], b.texcoord[b.triangles], atol=1e-6)
    # keep_uv_seams leaves nothing to split.
    kept, rk = surface_texcoords(healed(part, keep_uv_seams=True), FaceSurfaces(proto.faces), s)
    assert rk.vertices_after == rk.vertices_before


def test_surface_sphere_poles_keep_orientation():
    """At a pole OCCT's (u, v) of the pole node belongs to another triangle; without the
    pole handling two triangles came out mirrored (measured)."""
    proto, part = meshed(cq.Workplane().sphere(10))
    out, rep = surface_texcoords(healed(part), FaceSurfaces(proto.faces), UVSettings(mode="surface", mm_per_repeat=MM))
    assert (texcoord_areas(out.texcoord, out.triangles)[areas3(out) > 1e-12] > 0).all()
    assert rep.mirrored_triangles == 0
    assert abs(np.median(edge_ratios(out, MM)) - 1) < 0.05  # a constant metric on a sphere


def test_surface_rim(rim):
    proto, part = rim
    out, rep = surface_texcoords(part, FaceSurfaces(proto.faces), UVSettings(mode="surface", mm_per_repeat=MM))
    r = edge_ratios(out, MM)
    assert abs(np.median(r) - 1) < 0.01
    assert rep.stretch_p99 < 1.2 and rep.planar_faces == 0
    assert (texcoord_areas(out.texcoord, out.triangles)[areas3(out) > 1e-12] > 0).all()
    assert same_corners(part, out)


def test_surface_without_faces_projects_planes(box):
    proto, part = box
    out, rep = surface_texcoords(part, None, UVSettings(mode="surface", mm_per_repeat=MM))
    assert rep.planar_faces == 6
    assert np.abs(edge_ratios(out, MM) - 1).max() < 1e-6
    assert (texcoord_areas(out.texcoord, out.triangles) > 0).all()


# --------------------------------------------------------------------------- atlas mode

@pytest.mark.parametrize("case", ["filleted", "rim"])
def test_atlas_charts_do_not_overlap(case, filleted, filleted_atlas, rim, rim_atlas):
    (proto, part), (out, rep) = (filleted, filleted_atlas) if case == "filleted" else (rim, rim_atlas)
    assert rep.mode_used == "atlas" and not rep.fallback, rep.fallback_reason
    assert rep.charts > 1 and rep.xatlas_seconds > 0
    assert np.isfinite(out.texcoord).all()
    assert overlapping_pairs(out.texcoord, out.triangles) == 0
    # The vertex mapping: same triangles, same corners, per-vertex data gathered.
    assert same_corners(part, out)
    assert np.array_equal(out.triangle_face, part.triangle_face)
    assert rep.vertices_after == len(out.positions) > rep.vertices_before
    # Density: one texcoord unit is MM mm (xatlas scales charts to their 3D area).
    r = edge_ratios(out, MM)
    assert abs(np.median(r) - 1) < 0.02
    assert rep.collapsed_triangles == 0


def test_atlas_overlap_check_sees_overlap(filleted_atlas):
    """The overlap test itself: moving one chart onto another is caught."""
    out, _ = filleted_atlas
    tc = out.texcoord.astype(np.float64).copy()
    t0 = out.triangles[0]
    tc[t0] = tc[out.triangles[len(out.triangles) // 2]].mean(axis=0) + (tc[t0] - tc[t0].mean(axis=0))
    assert overlapping_pairs(tc, out.triangles) > 0


def test_atlas_density_uniform_across_part_sizes():
    """A 10 mm and a 1000 mm box: same mm per texcoord unit, so the big one spans 100x
    the texcoords (and the same resolution, so 100x fewer texels per mm)."""
    s = UVSettings(mm_per_repeat=100.0)
    res = {}
    for size in (10.0, 1000.0):
        proto, part = meshed(cq.Workplane().box(size, size, size))
        out, rep = atlas_texcoords(part, s, surfaces=FaceSurfaces(proto.faces))
        assert rep.mode_used == "atlas", rep.fallback_reason
        assert np.isfinite(out.texcoord).all() and overlapping_pairs(out.texcoord, out.triangles) == 0
        res[size] = (np.median(edge_ratios(out, 100.0)), out.texcoord.max(axis=0) - out.texcoord.min(axis=0),
                     rep.texels_per_mm)
    (r_small, ext_small, tpm_small), (r_big, ext_big, tpm_big) = res[10.0], res[1000.0]
    assert abs(r_small - 1) < 0.02 and abs(r_big - 1) < 0.02
    assert abs(r_small / r_big - 1) < 0.02
    assert np.allclose(ext_big / ext_small, 100, rtol=0.05)
    assert np.isclose(tpm_small / tpm_big, 100, rtol=0.05)


@pytest.mark.parametrize("fraction", [None, 0.4])
def test_atlas_time_bound_falls_back_to_surface(rim_dense, fraction):
    """A bound before the child is even up (0.01 s), and one at 40% of the time xatlas
    took on this mesh (measured by the fixture): the child is killed mid-run."""
    (proto, part), rim_atlas = rim_dense
    if fraction is None:
        limit = 0.01
    else:
        limit = round(fraction * rim_atlas[1].xatlas_seconds, 2)
        if limit < 0.5:
            pytest.skip(f"xatlas too fast here ({rim_atlas[1].xatlas_seconds:.2f} s) to stop it mid-run")
    s = UVSettings(mm_per_repeat=MM, max_seconds=limit)
    out, rep = texcoords(part, FaceSurfaces(proto.faces), s)
    assert rep.fallback and rep.mode_used == "surface"
    assert rep.fallback_reason == f"xatlas time limit ({limit:g} s)"
    assert rep.xatlas_seconds is None
    assert not multiprocessing.active_children()  # killed and reaped
    ref, ref_rep = surface_texcoords(part, FaceSurfaces(proto.faces), s)
    # Killed at the bound, not waited for: the atlas step (all but the surface mode's
    # time) took the bound, well under what xatlas needs here (margins for a shared
    # machine: the timing is the wall clock's).
    waited = rep.seconds - ref_rep.seconds
    # The lower margin: the two surface-mode runs subtracted here vary under load.
    assert 0.9 * limit <= waited < limit + 0.5 * (rim_atlas[1].xatlas_seconds - limit) + 0.3
    # The output is the surface mode's.
    assert np.array_equal(out.texcoord, ref.texcoord) and np.array_equal(out.triangles, ref.triangles)
    assert abs(np.median(edge_ratios(out, MM)) - 1) < 0.01
    assert (texcoord_areas(out.texcoord, out.triangles)[areas3(out) > 1e-12] > 0).all()


def test_xatlas_child_does_not_load_ocp(box):
    """The child imports this module and xatlas, not OCP (which this test process has)."""
    assert "OCP" in sys.modules
    _, part = box
    res, reason = _run_xatlas(part.positions.astype(np.float32), part.triangles.astype(np.uint32),
                              part.normals.astype(np.float32), _xatlas_options(UVSettings()), 30.0)
    assert reason is None
    assert res["ocp_loaded"] is False
    assert res["chart_count"] == 6  # a box: one chart per side


# --------------------------------------------------------------------------- degenerate input

@pytest.mark.parametrize("mode", ["atlas", "surface"])
def test_empty_part(box, mode):
    proto, part = box
    empty = dataclasses.replace(part, positions=np.zeros((0, 3)), normals=np.zeros((0, 3), np.float32),
                                surface_uv=np.zeros((0, 2)), vertex_face=np.zeros(0, np.int32),
                                triangles=np.zeros((0, 3), np.int64), triangle_face=np.zeros(0, np.int32),
                                triangle_deviation=None)
    out, rep = texcoords(empty, FaceSurfaces(proto.faces), UVSettings(mode=mode))
    assert out.texcoord.shape == (0, 2) and len(out.positions) == 0
    assert rep.vertices_before == rep.vertices_after == 0 and not rep.fallback and rep.charts == 0


@pytest.mark.parametrize("mode", ["atlas", "surface"])
def test_one_triangle(box, mode):
    proto, part = box
    one = sub_part(part, [0])
    out, rep = texcoords(one, FaceSurfaces(proto.faces), UVSettings(mode=mode, mm_per_repeat=MM))
    assert rep.mode_used == mode and not rep.fallback, rep.fallback_reason
    assert out.texcoord.shape == (3, 2) and np.isfinite(out.texcoord).all()
    assert np.abs(edge_ratios(out, MM) - 1).max() < (1e-6 if mode == "surface" else 0.01)
    assert abs(texcoord_areas(out.texcoord, out.triangles)[0]) * MM * MM == pytest.approx(areas3(out)[0], rel=0.01)


@pytest.mark.parametrize("mode", ["atlas", "surface"])
def test_zero_area_and_needle_triangles(box, mode):
    """One box side (two triangles) plus a needle (1e-6 of its length wide), a zero-area
    triangle (three collinear corners) and one with a repeated vertex."""
    proto, part = box
    f0 = np.flatnonzero(part.triangle_face == part.triangle_face[0])
    side = sub_part(part, f0)
    a, b = side.triangles[0, 0], side.triangles[0, 1]
    pa, pb = side.positions[a], side.positions[b]
    ua, ub = side.surface_uv[a], side.surface_uv[b]
    near = 1e-6  # a point this far along a -> b, and the midpoint: planes are affine in (u, v)
    extra_p = np.array([pa + near * (pb - pa), 0.5 * (pa + pb)])
    extra_uv = np.array([ua + near * (ub - ua), 0.5 * (ua + ub)])
    n = len(side.positions)
    c = side.triangles[0, 2]
    deg = sub_part(side, np.arange(len(side.triangles)), (extra_p, extra_uv),
                   [[a, n, c], [a, n + 1, b], [a, a, b]])
    areas = areas3(deg)
    assert areas[-3] > 0 and areas[-2] < 1e-12 and areas[-1] == 0
    out, rep = texcoords(deg, FaceSurfaces(proto.faces), UVSettings(mode=mode, mm_per_repeat=MM))
    assert rep.mode_used == mode and not rep.fallback, rep.fallback_reason
    assert np.isfinite(out.texcoord).all()
    assert same_corners(deg, out)
    tex_area = texcoord_areas(out.texcoord, out.triangles) * MM * MM
    # The side's two triangles map at the density, unmirrored in the surface mode.
    assert np.allclose(np.abs(tex_area[:2]), areas[:2], rtol=0.01)
    assert rep.collapsed_triangles == 0  # the needle has texcoord area; the others no 3D area
    if mode == "surface":
        assert (tex_area[:2] > 0).all()
        assert np.abs(edge_ratios(out, MM) - 1).max() < 1e-6  # a plane: exact, the needle too
        assert tex_area[-3] == pytest.approx(areas[-3], rel=1e-3)  # the needle keeps its area


def test_all_degenerate_atlas_falls_back(box):
    """xatlas gives NaN (u, v) for a mesh without area (measured); that becomes a fallback."""
    proto, part = box
    one = sub_part(part, [0])
    p = one.positions.copy()
    p[2] = 0.5 * (p[0] + p[1])  # collinear: zero area
    flat = dataclasses.replace(one, positions=p)
    out, rep = atlas_texcoords(flat, UVSettings(mm_per_repeat=MM), surfaces=FaceSurfaces(proto.faces))
    assert rep.fallback and rep.mode_used == "surface" and "no charts" in rep.fallback_reason
    assert np.isfinite(out.texcoord).all()


def test_settings_are_checked():
    for bad in (dict(mode="box"), dict(mm_per_repeat=0.0), dict(mm_per_repeat=float("nan")),
                dict(atlas_resolution=0), dict(atlas_padding=-1), dict(max_seconds=0.0), dict(max_cost=0.0)):
        with pytest.raises(ValueError):
            UVSettings(**bad)
