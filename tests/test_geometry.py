"""The bulk exact-surface geometry (prep.kernel.geometry, prep.kernel.nurbs) against OCCT's own.

In:  the samples and, where ../shared is beside the checkout, corpus parts chosen to hold every
     surface kind the corpus has (B-spline rational and not, degree up to 12, knots of full
     multiplicity, revolutions of lines, circles, ellipses and B-splines, extrusions of lines
     and B-splines); each meshed coarsely by OCCT.
Out: per kind, the largest difference from OCCT of the points and first derivatives
     (GeomAdaptor_Surface.D2) and of the distances of the measuring samples (triangle
     centroids and edge midpoints, from their interpolated (u, v)) and of points off the
     surface and off the trimmed region (ShapeAnalysis_Surface.NextValueOfUV, which is what
     prep used before), with the same foot point.
Units: mm.

`compare_file` is shared with bench/geometry.py, which runs it over the whole corpus.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from conftest import CORPUS, REPO, corpus_missing

from OCP.BRep import BRep_Tool
from OCP.BRepTools import BRepTools
from OCP.GeomAdaptor import GeomAdaptor_Surface
from OCP.gp import gp_Pnt, gp_Pnt2d, gp_Vec
from OCP.ShapeAnalysis import ShapeAnalysis_Surface

from prep.kernel import geometry, tessellate
from prep.kernel.read import read_cad
from prep.mesh.subdivide import unique_edges

SAMPLES = sorted((REPO / "sample_cad").glob("*.st*p")) + sorted((REPO / "sample_cad").glob("*.igs"))
# One of each kind the whole corpus holds (bench/geometry.py runs all 40 files).
CORPUS_KINDS = ["gmsh/model1.igs", "gmsh/wing_fuselage.step", "occt/bug32596_abc_0_13.step",
                "occt/bearing.iges", "occt/BIGES.igs", "occt/trj4_pm2-ec-214.stp"]
DISTANCE_TOL_MM = 1e-6
# Or this much of the part's size, where larger (issue 13's rule: 1e-6 mm or 1e-9 of the
# part): the projector converges to 1e-11 of the part's size, 1.5e-6 mm on as1_motor's
# 145 m assembly.
DISTANCE_TOL_REL = 1e-9
MAX_POINTS_PER_FACE = 400


def _occt_d1(adaptor, uv: np.ndarray) -> np.ndarray:
    out = np.empty((len(uv), 3, 3))
    p, du, dv, duu, dvv, duv = gp_Pnt(), gp_Vec(), gp_Vec(), gp_Vec(), gp_Vec(), gp_Vec()
    for i, (u, v) in enumerate(uv.tolist()):
        adaptor.D2(u, v, p, du, dv, duu, dvv, duv)
        out[i] = (p.Coord(), du.Coord(), dv.Coord())
    return out


def _occt_project(face, pts: np.ndarray, uvs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sas = ShapeAnalysis_Surface(BRep_Tool.Surface_s(face))
    dist = np.empty(len(pts))
    foot = np.empty((len(pts), 3))
    p3, p2 = gp_Pnt(), gp_Pnt2d()
    for i in range(len(pts)):
        p3.SetCoord(*pts[i])
        p2.SetCoord(*uvs[i])
        uv = sas.NextValueOfUV(p2, p3, 1e-9)
        dist[i] = sas.Gap()
        foot[i] = sas.Value(uv).Coord()
    return dist, foot


def _samples(face, rng, diag: float):
    """The measuring samples of the face's mesh, and points off the surface (along the
    normal at random (u, v) of the face's box and of the whole surface, which reaches
    past the trim), with (u, v) guesses: (points (s, 3), guesses (s, 2))."""
    fm = tessellate._extract_face(face)
    if fm is None:
        return None
    t = fm.tris
    edges, _ = unique_edges(t)
    pts = np.concatenate([fm.positions[t].mean(axis=1), fm.positions[edges].mean(axis=1)])
    uvs = np.concatenate([fm.uv[t].mean(axis=1), fm.uv[edges].mean(axis=1)])
    if len(pts) > MAX_POINTS_PER_FACE:
        keep = rng.choice(len(pts), MAX_POINTS_PER_FACE, replace=False)
        pts, uvs = pts[keep], uvs[keep]
    ev = geometry.evaluator(face)
    u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
    (su0, su1), (sv0, sv1) = ev.bounds
    su0, su1 = max(su0, u0 - (u1 - u0)), min(su1, u1 + (u1 - u0))
    sv0, sv1 = max(sv0, v0 - (v1 - v0)), min(sv1, v1 + (v1 - v0))
    off = np.column_stack([np.r_[rng.uniform(u0, u1, 30), rng.uniform(su0, su1, 30)],
                           np.r_[rng.uniform(v0, v1, 30), rng.uniform(sv0, sv1, 30)]])
    s, du, dv = ev.d1(off)
    normal = np.cross(du, dv)
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    ok = length[:, 0] > 1e-12 * max(1.0, float(length.max(initial=0.0)))
    normal = normal[ok] / length[ok]
    # As far off as a measured sample may be: a chord tolerance, at most 1 mm.
    reach = min(1e-3 * diag, 1.0)
    away = s[ok] + rng.uniform(-reach, reach, (int(ok.sum()), 1)) * normal
    # The guess a hair off the foot, as interpolated (u, v) are.
    guess = off[ok] + rng.normal(0.0, 1e-3, (int(ok.sum()), 2)) * [[u1 - u0, v1 - v0]]
    return np.concatenate([pts, away]), np.concatenate([uvs, guess]), off, len(pts)


def compare_file(path: Path, seed: int = 0) -> dict:
    """Per surface kind: faces, points, worst evaluation difference (mm, points and
    first derivatives relative to their size), worst distance difference (mm) and worst
    foot difference (mm), and the faces left to OCCT (kind not covered)."""
    rng = np.random.default_rng(seed)
    model = read_cad(path, allow_partial=True)
    stats: dict = defaultdict(lambda: {"faces": 0, "points": 0, "eval": 0.0, "distance": 0.0,
                                       "foot": 0.0, "not_converged": 0, "off_points": 0,
                                       "off_unexplained": 0, "occt_farther": 0, "occt_outside": 0})
    for proto in model.prototypes:
        diag = tessellate.shape_diagonal(proto.shape)
        tessellate._mesh(proto.shape, proto.faces, 0.01 * diag, math.radians(20), "delabella")
        for face in proto.faces:
            surf = BRep_Tool.Surface_s(face)
            if surf is None:
                continue
            ev = geometry.evaluator(face)
            if ev is None:
                stats[f"occt:{GeomAdaptor_Surface(surf).GetType().name}"]["faces"] += 1
                continue
            got = _samples(face, rng, diag)
            if got is None:
                continue
            pts, guesses, uv, n_samples = got
            st = stats[ev.kind]
            st["faces"] += 1
            ref = _occt_d1(GeomAdaptor_Surface(surf), uv)
            s, du, dv = ev.d1(uv)
            for ours, theirs in ((s, ref[:, 0]), (du, ref[:, 1]), (dv, ref[:, 2])):
                size = max(1.0, float(np.abs(theirs).max(initial=0.0)))
                st["eval"] = max(st["eval"], float(np.abs(ours - theirs).max(initial=0.0)) / size)
            if not ev.compiled:
                continue  # closed forms: tessellate measures them by their exact distance
            t0 = time.perf_counter()
            dist, foot_uv, converged = geometry.project(ev, pts, guesses, diag)
            t1 = time.perf_counter()
            ref_dist, ref_foot = _occt_project(face, pts, guesses)
            st["seconds_bulk"] = st.get("seconds_bulk", 0.0) + t1 - t0
            st["seconds_occt"] = st.get("seconds_occt", 0.0) + time.perf_counter() - t1
            st["points"] += n_samples
            st["off_points"] += len(pts) - n_samples
            st["not_converged"] += int((~converged).sum())
            # Where OCCT's foot lies past the surface's bounds (it extrapolates the end
            # spans), prep's stays on the surface: not comparable.
            inside = _inside(ev, face, ref_foot, ref_dist)
            st["occt_outside"] += int((~inside).sum())
            diff = dist - ref_dist
            # Where the two differ, each may be a local minimum: prep's counts as right
            # when OCCT's global extrema search finds it too (OCCT's Newton stopped
            # farther: prep is the more exact), and is a failure otherwise.
            limit = max(DISTANCE_TOL_MM, DISTANCE_TOL_REL * diag)
            st["limit"] = max(st.get("limit", 0.0), limit)
            differ = converged & inside & (np.abs(diff) > limit)
            best = _global_distance(face, pts[differ])
            agrees = np.abs(dist[differ] - best) <= limit
            wrong = np.zeros(len(pts), dtype=bool)
            wrong[np.flatnonzero(differ)[~agrees]] = True
            st["occt_farther"] += int((agrees & (diff[differ] < 0)).sum())
            sample = np.arange(len(pts)) < n_samples
            sel = converged & inside & sample & ~differ
            # Samples held to OCCT: all but those where prep is the global minimum.
            held = converged & inside & sample & ~(differ & ~wrong)
            st["distance"] = max(st["distance"], float(np.abs(diff)[held].max(initial=0.0)))
            # The same foot, to what the distances fix of it: a foot e away along a
            # surface of curvature radius R (at most the part's size, here) changes the
            # distance by e^2 / 2R, so equal distances leave sqrt(2 R |diff|) free.
            ours_foot = ev.d1(foot_uv)[0]
            free = np.sqrt(2.0 * diag * np.maximum(np.abs(diff), 1e-15))
            gap = np.linalg.norm(ours_foot - ref_foot, axis=1) - np.maximum(free, 1e-4)
            st["foot"] = max(st["foot"], float(np.maximum(gap, 0.0)[sel].max(initial=0.0)))
            # Off the surface by up to a tolerance, on strongly curved B-splines, Newton
            # from a guess and OCCT's may settle in different local minima, neither the
            # global one: counted, held to a small share.
            st["off_unexplained"] += int((wrong & ~sample).sum())
    return {k: dict(v) for k, v in stats.items()}


def _global_distance(face, pts: np.ndarray) -> np.ndarray:
    """OCCT's global extrema search (GeomAPI_ProjectPointOnSurf): the least distance (k,) mm."""
    from OCP.GeomAPI import GeomAPI_ProjectPointOnSurf

    surf = BRep_Tool.Surface_s(face)
    out = np.full(len(pts), np.inf)
    for i, p in enumerate(pts.tolist()):
        proj = GeomAPI_ProjectPointOnSurf(gp_Pnt(*p), surf)
        if proj.NbPoints():
            out[i] = proj.LowerDistance()
    return out


def _inside(ev, face, ref_foot: np.ndarray, ref_dist: np.ndarray) -> np.ndarray:
    """Whether OCCT's foot is on the bounded surface: re-projected there, it is itself."""
    sas = ShapeAnalysis_Surface(BRep_Tool.Surface_s(face))
    out = np.ones(len(ref_foot), dtype=bool)
    (u0, u1), (v0, v1) = ev.bounds
    p3 = gp_Pnt()
    for i in range(len(ref_foot)):
        p3.SetCoord(*ref_foot[i])
        uv = sas.ValueOfUV(p3, 1e-9)
        u, v = uv.X(), uv.Y()
        tol_u = 1e-9 * max(1.0, abs(u1 - u0)) if math.isfinite(u1 - u0) else 0.0
        tol_v = 1e-9 * max(1.0, abs(v1 - v0)) if math.isfinite(v1 - v0) else 0.0
        inside_u = ev.periods[0] is not None or (u0 - tol_u <= u <= u1 + tol_u)
        inside_v = ev.periods[1] is not None or (v0 - tol_v <= v <= v1 + tol_v)
        out[i] = inside_u and inside_v and sas.Gap() <= 1e-7 * max(1.0, ref_dist[i])
    return out


def _check(stats: dict, name: str) -> None:
    for kind, st in stats.items():
        assert not kind.startswith("occt:"), f"{name}: {st['faces']} faces of kind {kind} not covered"
        assert st["eval"] <= 1e-9, (name, kind, st)
        if st["points"]:
            assert st["distance"] <= st["limit"], (name, kind, st)
            # Feet on a bound count as converged (nurbs.project_many): what is left to OCCT
            # is where Newton found no descent: at most 2.1% measured (trj4_pm2, its revolved faces).
            assert st["not_converged"] <= 0.05 * (st["points"] + st["off_points"]), (name, kind, st)
            assert st["foot"] == 0.0, (name, kind, st)
            assert st["off_unexplained"] <= 0.01 * max(st["off_points"], 1), (name, kind, st)


@pytest.mark.parametrize("path", SAMPLES, ids=lambda p: p.name)
def test_bulk_geometry_matches_occt_on_the_samples(path):
    stats = compare_file(path)
    assert stats, path
    _check(stats, path.name)


@pytest.mark.skipif(corpus_missing() is not None, reason=str(corpus_missing()))
@pytest.mark.parametrize("name", CORPUS_KINDS)
def test_bulk_geometry_matches_occt_on_every_corpus_kind(name):
    stats = compare_file(CORPUS / name)
    _check(stats, name)


def test_every_kind_of_the_corpus_is_in_the_test():
    """The kinds above cover those bench/results/geometry.json found in the whole corpus."""
    import json

    results = REPO / "bench" / "results" / "geometry.json"
    if not results.exists():
        pytest.skip("bench/results/geometry.json not written yet (bench/geometry.py)")
    kinds = {k for entry in json.loads(results.read_text())["files"].values() for k in entry}
    assert not {k for k in kinds if k.startswith("occt:")} - {"occt:GeomAbs_OtherSurface"}, kinds


def test_periodic_wrap_and_poles_on_a_made_surface(tmp_path):
    """A periodic B-spline (a revolved profile made into one, seam included) and a sphere
    made B-spline (poles): projections across the seam agree with OCCT."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.GeomConvert import GeomConvert
    from OCP.Geom import Geom_SphericalSurface, Geom_ToroidalSurface
    from OCP.gp import gp_Ax3

    rng = np.random.default_rng(3)
    for surf in (Geom_ToroidalSurface(gp_Ax3(), 30.0, 7.0), Geom_SphericalSurface(gp_Ax3(), 12.0)):
        bs = GeomConvert.SurfaceToBSplineSurface_s(surf)
        if isinstance(surf, Geom_ToroidalSurface):
            bs.SetUPeriodic()
            bs.SetVPeriodic()
        (u0, u1, v0, v1) = bs.Bounds()
        face = BRepBuilderAPI_MakeFace(bs, u0, u1, v0, v1, 1e-7).Face()
        ev = geometry.evaluator(face)
        assert ev is not None and ev.kind == "bspline"
        uv = np.column_stack([rng.uniform(u0, u1, 300), rng.uniform(v0, v1, 300)])
        uv[:20, 0] = u0 + rng.uniform(-1e-3, 1e-3, 20)      # about the seam
        uv[20:40, 1] = v0                                   # a pole (sphere) / v seam (torus)
        s, du, dv = ev.d1(uv)
        ref = _occt_d1(GeomAdaptor_Surface(bs), uv)
        assert np.abs(s - ref[:, 0]).max() <= 1e-9 * 30
        n = np.cross(du, dv)
        ln = np.linalg.norm(n, axis=1)
        ok = ln > 1e-9 * ln.max()
        pts = s[ok] + rng.uniform(-2, 2, (int(ok.sum()), 1)) * (n[ok] / ln[ok, None])
        guess = uv[ok] + rng.normal(0, 1e-3, (int(ok.sum()), 2))
        dist, _, conv = geometry.project(ev, pts, guess, 60.0)
        ref_dist, _ = _occt_project(face, pts, guess)
        assert conv.mean() > 0.99
        assert np.abs(dist - ref_dist)[conv].max() <= DISTANCE_TOL_MM


def _bspline_patch_face():
    """A doubly curved B-spline patch (a sphere's octant made B-spline, trimmed to its own
    bounds) as a face, with its evaluator."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.Geom import Geom_RectangularTrimmedSurface, Geom_SphericalSurface
    from OCP.GeomConvert import GeomConvert
    from OCP.gp import gp_Ax3

    octant = Geom_RectangularTrimmedSurface(Geom_SphericalSurface(gp_Ax3(), 20.0), 0.0, math.pi / 2, 0.0, 1.2)
    bs = GeomConvert.SurfaceToBSplineSurface_s(octant)
    u0, u1, v0, v1 = bs.Bounds()
    face = BRepBuilderAPI_MakeFace(bs, u0, u1, v0, v1, 1e-7).Face()
    ev = geometry.evaluator(face)
    assert ev is not None and ev.kind == "bspline"
    return face, ev, (u0, u1, v0, v1)


def test_a_foot_on_a_bound_is_the_closest_point_of_the_bounded_surface():
    """Points beyond one bound of a patch project onto that boundary curve, converged, at
    the distance OCCT's global search gives over the bounded surface, also from a guess on
    the bound far along it (a step the bound cuts short is not convergence). A foot in a
    corner is left unconverged (for OCCT's projector)."""
    from OCP.GeomAPI import GeomAPI_ProjectPointOnSurf

    face, ev, (u0, u1, v0, v1) = _bspline_patch_face()
    rng = np.random.default_rng(5)
    v = rng.uniform(v0 + 0.2 * (v1 - v0), v1 - 0.2 * (v1 - v0), 50)
    edge = np.column_stack([np.full(50, u1), v])
    s, su, sv = ev.d1(edge)
    # Out past the u = u1 boundary, along the surface's u direction, and off it a little.
    n = np.cross(su, sv)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pts = s + 0.8 * su / np.linalg.norm(su, axis=1, keepdims=True) + 0.3 * n
    far = np.column_stack([np.full(50, u1), v + 0.15 * (v1 - v0) * rng.choice([-1, 1], 50)])
    surf = BRep_Tool.Surface_s(face)
    occt = np.array([GeomAPI_ProjectPointOnSurf(gp_Pnt(*p), surf).LowerDistance() for p in pts.tolist()])
    # The exact answer: the nearest of 200k points along the boundary curve (spacing 1e-4
    # mm, so within 1e-8 mm of it). OCCT's global search is only within 1e-4 mm here.
    curve = ev.d1(np.column_stack([np.full(200_001, u1), np.linspace(v0, v1, 200_001)]))[0]
    best = np.array([np.sqrt(((curve - p) ** 2).sum(axis=1).min()) for p in pts])
    assert np.all(best <= occt + 1e-9)
    for guess in (edge, far):
        dist, foot, conv = geometry.project(ev, pts, guess, 40.0)
        assert conv.all()
        assert np.allclose(foot[:, 0], u1)
        assert np.abs(dist - best).max() <= DISTANCE_TOL_MM
    # Guesses that may be far from their feet (bound_ok off): bound feet go to the caller.
    assert not geometry.project(ev, pts, far, 40.0, bound_ok=False)[2].any()
    # Past a corner: blocked both ways, not accepted.
    c, cu, cv = (x[0] for x in ev.d1(np.array([[u1, v1]])))
    out = c + 0.8 * cu / np.linalg.norm(cu) + 0.8 * cv / np.linalg.norm(cv)
    dist, foot, conv = geometry.project(ev, out[None], np.array([[u1, v1]]), 40.0)
    assert np.allclose(foot, [[u1, v1]]) and not conv[0]


def test_threaded_projection_is_bit_identical(monkeypatch):
    """The kernels' thread chunks (geometry.threads) change nothing: one thread and
    several give the same distances and feet, bit for bit."""
    face, ev, (u0, u1, v0, v1) = _bspline_patch_face()
    rng = np.random.default_rng(9)
    k = 4 * geometry.THREADED_MIN_POINTS + 17
    uv = np.column_stack([rng.uniform(u0, u1, k), rng.uniform(v0, v1, k)])
    pts = ev.d1(uv)[0] + rng.normal(0.0, 0.5, (k, 3))
    guess = uv + rng.normal(0.0, 1e-3, (k, 2))
    got = {}
    for n in ("1", "3"):
        monkeypatch.setenv("PREP_THREADS", n)
        assert geometry.threads() == int(n)
        got[n] = geometry.project(ev, pts, guess, 40.0) + (ev.d2(uv)[3],)
    for a, b in zip(got["1"], got["3"]):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_unique_edges_equal_numpy(seed):
    """prep.mesh.edge_kernel (large meshes) gives what np.unique gives, including a pole's
    fan (one vertex in thousands of triangles) and triangles in any order."""
    from prep.mesh import subdivide
    from prep.mesh.edge_kernel import unique_edges_compiled

    rng = np.random.default_rng(seed)
    n = 3000
    grid = np.arange(n).reshape(60, 50)
    a, b, c, d = grid[:-1, :-1].ravel(), grid[:-1, 1:].ravel(), grid[1:, :-1].ravel(), grid[1:, 1:].ravel()
    tris = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c]),
                           np.column_stack([np.full(49, n), grid[0, 1:], grid[0, :-1]])])  # a fan
    tris = tris[rng.permutation(len(tris))]
    assert len(tris) >= subdivide.COMPILED_MIN_TRIANGLES
    e = np.sort(np.stack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]], axis=1).reshape(-1, 2), axis=1)
    keys, inverse = np.unique(e[:, 0] * (n + 1) + e[:, 1], return_inverse=True)
    edges, inv = unique_edges_compiled(np.ascontiguousarray(tris, dtype=np.int64))
    assert np.array_equal(edges, np.column_stack([keys // (n + 1), keys % (n + 1)]))
    assert np.array_equal(inv, inverse.ravel())
    edges2, tri_edge = unique_edges(tris)
    assert np.array_equal(edges2, edges) and np.array_equal(tri_edge.ravel(), inv)


def test_compiled_tie_flips_equal_numpy(monkeypatch):
    """prep.mesh.edge_kernel.flip_ties_compiled flips the same Delaunay ties as the numpy
    passes of canonical_diagonals, on a cylinder's regular (u, v) grid (every cell a tie)
    whose diagonals were drawn at random, and on a twisted one (a helicoid, where 3D length
    decides)."""
    from prep.mesh import canonical

    rng = np.random.default_rng(4)
    nu, nv = 40, 30
    u, v = np.meshgrid(np.linspace(0, 2.0, nu), np.linspace(0, 1.5, nv), indexing="ij")
    uv = np.column_stack([u.ravel(), v.ravel()])
    g = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = g[:-1, :-1].ravel(), g[1:, :-1].ravel(), g[1:, 1:].ravel(), g[:-1, 1:].ravel()
    flip = rng.random(len(a)) < 0.5
    tris = np.concatenate([np.where(flip[:, None], np.column_stack([a, b, d]), np.column_stack([a, b, c])),
                           np.where(flip[:, None], np.column_stack([b, c, d]), np.column_stack([a, c, d]))])
    for twist in (0.0, 0.7):
        p = np.column_stack([10 * np.cos(uv[:, 0] + twist * uv[:, 1]), 10 * np.sin(uv[:, 0] + twist * uv[:, 1]),
                             8 * uv[:, 1]])
        local = canonical.local_positions(p)
        order = canonical.canonical_order(local, uv)
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
        got = {}
        for limit in (10 ** 9, 0):
            monkeypatch.setattr(canonical, "COMPILED_MIN_TRIANGLES", limit)
            got[limit] = canonical.canonical_diagonals(uv, tris, rank, local)
        assert (got[0] != tris).any()  # ties were flipped
        assert np.array_equal(got[0], got[10 ** 9])


def test_no_foot_at_a_pole_of_a_revolved_circle():
    """A sphere made by revolving a whole circle (both directions periodic, so no bound
    stops Newton): from a guess at the pole, where Su = 0 and the step vanishes, the kernel
    must not report the pole as the foot of a point whose closest point lies beside it
    (gmsh/model1.igs: 0.39 mm reported, 0.0006 mm in fact). It either converges to the
    right distance or leaves the point to OCCT."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.Geom import Geom_Circle, Geom_SurfaceOfRevolution
    from OCP.gp import gp_Ax1, gp_Ax2, gp_Dir

    r = 127.0
    circle = Geom_Circle(gp_Ax2(gp_Pnt(0, 0, 0), gp_Dir(0, 1, 0), gp_Dir(0, 0, 1)), r)
    surf = Geom_SurfaceOfRevolution(circle, gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(0, 0, 1)))
    face = BRepBuilderAPI_MakeFace(surf, 0.0, 2 * math.pi, 0.0, math.pi / 2, 1e-7).Face()
    ev = geometry.evaluator(face)
    assert ev is not None and ev.kind == "revolution" and ev.periods[1] is not None
    beside = np.array([[2.1, 0.003], [0.4, 0.002], [4.0, 0.004]])
    s, su, sv = ev.d1(beside)
    n = np.cross(su, sv)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pts = s + 6e-4 * n
    pole = ev.d1(np.array([[1.5708, 0.0]]))[0][0]
    assert np.linalg.norm(pts - pole, axis=1).min() > 0.2  # the pole is no foot of these
    dist, _, conv = geometry.project(ev, pts, np.tile([[1.5708, 0.0]], (3, 1)), 2 * r)
    assert np.all(~conv | (np.abs(dist - 6e-4) <= DISTANCE_TOL_MM)), (dist, conv)
    # And the measurement as a whole (OCCT behind the kernel) gets them right.
    d = tessellate.distances(face, pts, np.tile([[1.5708, 0.0]], (3, 1)), close_guesses=False)
    assert np.abs(d - 6e-4).max() <= DISTANCE_TOL_MM, d
