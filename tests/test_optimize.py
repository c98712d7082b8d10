"""The optimize stage (prep.kernel.optimize, issue 14) on the committed samples: fewer
triangles, and everything the guarantee and the mesh's topology promised still true.

Each sample is meshed twice from a fresh prototype, optimize off and on (conftest.sample_mesh,
once per session). The deviation after the stage is measured here independently, with
OCCT's global projection (tests/test_tessellate.py's `independent_deviation`), not only read
from the report. Run with -s to see the numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_tessellate import assert_far_meshes_like_origin, independent_deviation

from prep.kernel.optimize import SLIVER_DEG, locked_vertices, min_angles_deg
from prep.mesh.edges import coincidence_eps, edge_stats

TOL = 0.1  # mm
# Measured with this code: rim.step 28362 -> 26510 (6.5%), body_panel.step 3886 -> 3292 (15%).
# Since BRepMesh is given edges at the tolerance and its faces their edges' deflection
# (tessellate.EDGE_RESERVE, `_params`), its meshes are leaner and the stage has less to take
# (it took 22% and 40% of 50956 and 8062 before). The rim's mesh is mostly its edge
# polygons, which the stage keeps.
# The floors leave room for OCCT's own run-to-run noise, not for a regression.
MIN_REMOVED = {"rim.step": 0.04, "body_panel.step": 0.10}


@pytest.fixture(params=sorted(MIN_REMOVED))
def pair(request, sample_mesh):
    name = request.param
    off = sample_mesh(name, TOL, optimize=False)
    on = sample_mesh(name, TOL, optimize=True)
    return name, off, on


def test_triangles_drop_by_a_measured_amount(pair):
    name, (_, part_off, rep_off), (_, part_on, rep_on) = pair
    removed = rep_on.triangles_removed
    print(f"\n{name}: {part_off.n_triangles} -> {part_on.n_triangles} triangles ({removed} removed)")
    assert rep_off.triangles_removed == 0 and rep_off.seconds_optimize == 0.0
    assert part_on.n_triangles == part_off.n_triangles - removed
    assert removed >= MIN_REMOVED[name] * part_off.n_triangles, (removed, part_off.n_triangles)


def test_deviation_after_the_stage_holds_the_tolerance(pair):
    name, _, (proto, part, rep) = pair
    assert rep.guarantee == "met", (rep.guarantee, rep.message)
    assert rep.max_deviation_mm <= TOL
    # Every triangle's measured samples (the stage fills them as `measure` does).
    assert np.nanmax(part.triangle_deviation) <= TOL
    # Independently: OCCT's global projection of centroids, over many triangles.
    d = independent_deviation(proto, part, n=2000, seed=1)
    print(f"\n{name}: independent max {d.max():.4f} mm, reported {rep.max_deviation_mm:.4f} mm")
    assert float(d.max()) <= TOL * 1.001


def test_open_edges_and_non_manifold_unchanged(pair):
    # The face borders are locked: the B-rep edge polygons shared by neighbouring faces
    # are the same, so merging coincident vertices gives the same open boundary.
    _, (_, a, _), (_, b, _) = pair
    sa = edge_stats(a.positions, a.triangles, coincidence_eps(a.positions))
    sb = edge_stats(b.positions, b.triangles, coincidence_eps(b.positions))
    assert sb.open_edges == sa.open_edges
    assert sb.open_length_mm == pytest.approx(sa.open_length_mm, rel=1e-9, abs=1e-9)
    assert sb.non_manifold_edges == sa.non_manifold_edges


def test_face_borders_are_kept_vertex_for_vertex(pair):
    # Each face's border vertices (B-rep edges, seams) are all still there, unmoved.
    _, (_, a, _), (_, b, _) = pair
    for f in np.unique(a.triangle_face)[:200].tolist():
        ta, tb = a.triangles[a.triangle_face == f], b.triangles[b.triangle_face == f]
        va, vb = np.unique(ta), np.unique(tb)
        lock = locked_vertices(ta - va.min(), int(va.max() - va.min() + 1))
        border_a = a.positions[va.min() + np.flatnonzero(lock)]
        border_a = border_a[np.isin(va.min() + np.flatnonzero(lock), va)]
        pb = {tuple(p) for p in b.positions[vb].tolist()}
        assert all(tuple(p) in pb for p in border_a.tolist()), f"face {f} lost a border vertex"


def test_no_new_slivers_or_flips(pair):
    _, (_, a, _), (_, b, _) = pair
    for f in np.unique(b.triangle_face).tolist():
        ma = min_angles_deg(a.positions, a.triangles[a.triangle_face == f]).min()
        mb = min_angles_deg(b.positions, b.triangles[b.triangle_face == f]).min()
        assert mb >= min(SLIVER_DEG, ma) - 1e-9, (f, ma, mb)
    assert (_facing(b) <= 0).sum() <= (_facing(a) <= 0).sum()


def test_normals_and_uv_of_kept_vertices_are_the_originals(pair):
    # The stage only drops vertices: every vertex left is one BRepMesh made, with its
    # exact-surface normal and (u, v). Keyed by face, position and (u, v): a seam's two
    # copies of a node share the position and differ in (u, v).
    _, (_, a, _), (_, b, _) = pair

    def key(part, i):
        return (int(part.vertex_face[i]), *part.positions[i].tolist(), *part.surface_uv[i].tolist())

    index_a = {key(a, i): i for i in range(len(a.positions))}
    idx = np.array([index_a[key(b, i)] for i in range(len(b.positions))])
    assert np.array_equal(b.normals, a.normals[idx])


def test_off_reproduces_the_unoptimized_mesh(sample_mesh):
    # optimize=False is the mesh as it was before the stage existed: meshing the same
    # file twice with it off gives identical arrays (nothing in the stage runs).
    _, a, ra = sample_mesh("body_panel.step", TOL, optimize=False)
    from conftest import SAMPLES, proto_from_file

    from prep.kernel.tessellate import MeshSettings, mesh_prototype

    b, rb = mesh_prototype(proto_from_file(SAMPLES / "body_panel.step"),
                           MeshSettings(chord_tolerance_mm=TOL, optimize=False))
    assert rb.triangles_removed == 0 and ra.triangles_removed == 0
    for field in ("positions", "normals", "surface_uv", "triangles", "triangle_face", "vertex_face"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field


@pytest.mark.parametrize("kind", ["filleted_box_with_hole", "filleted_cylinder"])
def test_part_far_from_origin_optimizes_like_at_origin(kind, tmp_path):
    # The stage's collapse decisions must not depend on where the part sits: same
    # triangles per face, deviation and normals 4 m out as at the origin
    # (prep.kernel.optimize's canonical numbering, (u, v) tie-breaking and grid).
    assert_far_meshes_like_origin(kind, tmp_path, optimize=True)


def test_setting_reaches_the_mesher():
    from prep.config.settings import Settings

    # On by default (README: what it costs and buys, bench/tradeoff.py). The kernel's
    # MeshSettings keeps False: a caller of mesh_prototype asks for the stage.
    assert Settings.from_options().mesh_settings(100.0).optimize is True
    assert Settings.from_options(optimize=False).mesh_settings(100.0).optimize is False


def test_report_gives_n_over_ideal_of_a_cylinder_in_closed_form(tmp_path):
    # tessellation.ideal: the part's N_ideal at its measured deviation e. A cylinder has it
    # in closed form (prep.kernel.ideal's model): the side, curved one way, is covered by
    # strips as long as the face (C = 1, l1 = sqrt(2 e R), l2 = D); each cap by one
    # triangle per D^2 or by its boundary polygon, a circle of ceil(2 pi sqrt(R / 8 e))
    # chords; per face the larger of the interior and the polygon count.
    import math

    import cadquery as cq
    from conftest import step_proto
    from test_tessellate import mesh

    r, h = 20.0, 50.0
    proto = step_proto(cq.Workplane().cylinder(h, r), tmp_path, "cyl")
    part, rep = mesh(proto, TOL, ideal=True)
    e = rep.max_deviation_mm
    assert 0 < e <= TOL and rep.seconds_ideal > 0
    circle = math.ceil(2 * math.pi * math.sqrt(r) / math.sqrt(8 * e))
    want = 0.0
    for f in range(part.n_faces):
        p = part.positions[part.vertex_face == f]
        d = float(np.linalg.norm(np.ptp(p, axis=0)))
        if np.ptp(p[:, 2]) > h / 2:  # the side: two circles and the seam, twice
            n_int = 2 * math.pi * r * h / (math.sqrt(2 * e * r) * d)
            want += max(n_int, 2 * circle + 2 - 2)
        else:
            want += max(math.pi * r * r / d ** 2, circle - 2)
    assert rep.ideal_triangles == pytest.approx(want, rel=1e-6)
    print(f"\ncylinder: {rep.triangles} triangles, N_ideal {want:.1f}, N / N_ideal {rep.triangles / want:.2f}")
    # Through the whole conversion: the part's record and the stage's clock.
    import prep

    step = tmp_path / "cyl.step"
    report = prep.convert(step, chord_tolerance_mm=TOL, ideal=True).report
    (rec,) = report.meshes
    assert rec.ideal_triangles == pytest.approx(want, rel=1e-6)
    assert rec.n_over_ideal == pytest.approx(rep.triangles / want, rel=1e-6)
    assert report.seconds_by_stage.ideal > 0
    off = prep.convert(step, chord_tolerance_mm=TOL).report
    assert off.meshes[0].ideal_triangles is None and off.meshes[0].n_over_ideal is None
    assert off.seconds_by_stage.ideal == 0.0


def test_ideal_count_holds_each_face_to_its_own_deviation(tmp_path):
    # IdealCount(e) with one e per face (bench/tradeoff.py's "by face" yardstick): each
    # face's term at its own chord error, the scalar call where they are all equal. On a
    # cylinder in closed form: the side's strips at e_side, the caps' polygons at e_cap.
    import math

    import cadquery as cq
    from conftest import step_proto
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.GeomAbs import GeomAbs_SurfaceType

    from prep.kernel.ideal import IdealCount

    r, h = 20.0, 50.0
    proto = step_proto(cq.Workplane().cylinder(h, r), tmp_path, "cyl")
    side = [BRepAdaptor_Surface(f, True).GetType() == GeomAbs_SurfaceType.GeomAbs_Cylinder for f in proto.faces]
    assert sum(side) == 1 and len(side) == 3
    diag = [math.sqrt(8 * r * r + h * h) if s else 2 * r * math.sqrt(2) for s in side]
    ideal = IdealCount(proto.faces, diag)

    def closed_form(e_side, e_cap):
        total = 0.0
        for s, d in zip(side, diag):
            e = e_side if s else e_cap
            circle = math.ceil(2 * math.pi * math.sqrt(r) / math.sqrt(8 * e))
            if s:
                total += max(2 * math.pi * r * h / (math.sqrt(2 * e * r) * d), 2 * circle)
            else:
                total += max(math.pi * r * r / d ** 2, circle - 2)
        return total

    e_side, e_cap = 0.02, 0.3
    per_face = np.where(side, e_side, e_cap)
    assert ideal(per_face) == pytest.approx(closed_form(e_side, e_cap), rel=1e-6)
    assert ideal(np.full(3, 0.05)) == ideal(0.05) == pytest.approx(closed_form(0.05, 0.05), rel=1e-6)
    assert ideal(per_face) < ideal(e_side) and ideal(per_face) > ideal(e_cap)
    assert math.isnan(ideal(np.where(side, 0.0, 0.1)))  # a face at 0 has no ideal count


# ------------------------------------------------------------------ corpus faces the stage once left alone

def _corpus_pair(rel: str, tol: float):
    """(prototype, Part, MeshReport) of a corpus file meshed with the stage off and on, each
    from its own fresh read (meshing stores the triangulation on the shape)."""
    from conftest import CORPUS, corpus_missing, proto_from_file

    from prep.kernel.tessellate import MeshSettings, mesh_prototype

    if corpus_missing():
        pytest.skip(corpus_missing())
    out = []
    for optimize in (False, True):
        proto = proto_from_file(CORPUS / rel)
        part, rep = mesh_prototype(proto, MeshSettings(chord_tolerance_mm=tol, optimize=optimize))
        out.append((proto, part, rep))
    return out


def _facing(part) -> np.ndarray:
    """(t,) each triangle's geometric normal dotted with its corners' summed normals: <= 0
    where it folds against the surface."""
    t = part.triangles
    g = np.cross(part.positions[t[:, 1]] - part.positions[t[:, 0]], part.positions[t[:, 2]] - part.positions[t[:, 0]])
    return np.einsum("ij,ij->i", g, part.normals[t].astype(np.float64).sum(axis=1))


def _tri_set(part, mask) -> set:
    """Triangles as frozensets of corner positions, with their face."""
    p, t, f = part.positions, part.triangles[mask], part.triangle_face[mask]
    return {(int(fi), frozenset(map(tuple, p[ti].tolist()))) for ti, fi in zip(t, f)}


def _assert_sound(off, on, tol):
    (_, a, _), (proto, b, rep) = off, on
    assert rep.guarantee == "met", (rep.guarantee, rep.message)
    assert rep.max_deviation_mm <= tol and np.nanmax(b.triangle_deviation) <= tol
    d = independent_deviation(proto, b, n=1500, seed=3)
    assert float(np.nanmax(d)) <= tol * 1.001
    sa = edge_stats(a.positions, a.triangles, coincidence_eps(a.positions))
    sb = edge_stats(b.positions, b.triangles, coincidence_eps(b.positions))
    assert (sb.open_edges, sb.non_manifold_edges) == (sa.open_edges, sa.non_manifold_edges)
    assert sb.open_length_mm == pytest.approx(sa.open_length_mm, rel=1e-9, abs=1e-9)


def test_brepmesh_folds_stay_and_the_rest_of_their_faces_is_simplified():
    # wrenchnut.stp's thread B-splines come out of BRepMesh with 16 to 25 folded triangles a
    # face (facing against the exact normals). The stage used to leave such faces whole
    # (8,400 of the part's 11,214 triangles at 0.1 mm); now it locks the folds' corners,
    # keeps them as they are and simplifies around them. Measured: 11,214 -> 6,692.
    off, on = _corpus_pair("gmsh/wrenchnut.stp", TOL)
    a, b = off[1], on[1]
    print(f"\nwrenchnut: {a.n_triangles} -> {b.n_triangles}")
    assert b.n_triangles <= 0.7 * a.n_triangles
    folds_a = _facing(a) <= 0
    assert folds_a.sum() > 0  # the case under test is there
    assert _tri_set(a, folds_a) <= _tri_set(b, np.ones(b.n_triangles, dtype=bool))
    assert (_facing(b) <= 0).sum() == folds_a.sum()
    _assert_sound(off, on, TOL)


def test_second_pass_coarsens_faces_the_locks_could_not_mend():
    # cornetta.stp at 1 mm: long B-spline strips whose first candidate (1,218 -> 30
    # triangles) fails under most of what it removed; locking left nothing to collapse,
    # the second pass's smaller targets do. Measured: 10,554 -> 4,968 (7,014 with the
    # first pass alone).
    off, on = _corpus_pair("occt/bug27693_cornetta-step.stp", 1.0)
    a, b = off[1], on[1]
    print(f"\ncornetta at 1 mm: {a.n_triangles} -> {b.n_triangles}")
    assert b.n_triangles <= 0.55 * a.n_triangles
    _assert_sound(off, on, 1.0)


def test_compiled_triangle_checks_equal_numpy(sample_mesh):
    """prep/kernel/_checks.c computes what the numpy checks compute: on the rim's real
    triangles (positions, exact normals, (u, v)), on random triangles over its vertices
    (folds, slivers), on degenerate ones (two corners or all three the same) and with a NaN
    normal. The (u, v) cross product is the same expression, so equal; the dot products
    may sum in another order than einsum's, so the rest agree to rounding."""
    from prep.kernel import optimize

    assert optimize._checks is not None, "the C kernel prep/kernel/_checks.c was not built"
    _, part, _ = sample_mesh("rim.step", TOL, optimize=False)
    p = part.positions.astype(np.float64)
    nor = part.normals.astype(np.float64)
    uv = part.surface_uv.astype(np.float64)
    rng = np.random.default_rng(7)
    n = len(p)
    rand = rng.integers(0, n, (5000, 3))
    degenerate = np.array([[0, 0, 1], [2, 3, 3], [4, 4, 4], [5, 6, 5]])
    tris = np.concatenate([part.triangles.astype(np.int64), rand, degenerate])
    nor[7] = np.nan
    tris = np.concatenate([tris, [[7, 8, 9]]])
    compiled = optimize.triangle_checks(p, nor, uv, tris)
    saved = optimize._checks
    try:
        optimize._checks = None
        reference = optimize.triangle_checks(p, nor, uv, tris)
    finally:
        optimize._checks = saved
    assert compiled.shape == reference.shape == (len(tris), 4)
    assert np.array_equal(compiled[:, 1], reference[:, 1])
    # Facing: a dot of a cross product with a sum of normals, to a few ulps of its terms.
    a, b, c = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
    scale = np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - a, axis=1) * 3.0
    finite = np.isfinite(reference[:, 0])
    assert np.array_equal(finite, np.isfinite(compiled[:, 0]))
    assert np.all(np.abs(compiled[finite, 0] - reference[finite, 0]) <= 1e-12 * scale[finite] + 1e-300)
    for k in (2, 3):
        same_nan = np.isnan(compiled[:, k]) == np.isnan(reference[:, k])
        assert same_nan.all(), k
        ok = ~np.isnan(reference[:, k])
        assert np.abs(compiled[ok, k] - reference[ok, k]).max() <= 1e-9, k
    assert (compiled[-5:-1, 2] == 0).all()  # the degenerate triangles' smallest angle
    assert np.isnan(compiled[-1, 3])  # a NaN normal fails no spread check, as in numpy


def test_compiled_covered_equals_numpy():
    """The repair's search for removed vertices under failing triangles (`_covered`) gives
    the same points compiled as in numpy: small triangles scattered over (u, v) domains of
    1e-3, 1 and 100 units, points on their corners (on a box's edge) and around them, and
    non-finite coordinates (which cover, and are covered by, nothing)."""
    from prep.kernel import optimize

    assert optimize._checks is not None, "the C kernel prep/kernel/_checks.c was not built"
    rng = np.random.default_rng(1)
    hits = 0
    for scale in (1e-3, 1.0, 100.0):
        for trial in range(10):
            n = int(rng.integers(3, 3000))
            uv = rng.random((n, 2)) * scale
            c = rng.integers(0, n, int(rng.integers(1, 300)))
            corners = [uv[c] + rng.normal(size=(len(c), 2)) * 0.01 * scale for _ in range(2)]
            uv = np.concatenate([uv, *corners])
            tris = np.column_stack([c, n + np.arange(len(c)), n + len(c) + np.arange(len(c))])
            pts = np.concatenate([uv[:10], rng.random((int(rng.integers(1, 3000)), 2)) * scale])
            if trial % 3 == 0:
                uv[rng.integers(0, len(uv), 5), rng.integers(0, 2)] = (np.nan, np.inf, -np.inf)[trial % 9 // 3]
                pts[rng.integers(0, len(pts), 5), rng.integers(0, 2)] = np.nan
            compiled = optimize._covered(uv, tris, pts)
            saved = optimize._checks
            try:
                optimize._checks = None
                reference = optimize._covered(uv, tris, pts)
            finally:
                optimize._checks = saved
            assert compiled.dtype == bool and np.array_equal(compiled, reference)
            hits += int(reference.sum())
    assert hits > 0  # some points were inside, some (most) not


def test_stalled_face_is_simplified_within_what_it_measures():
    # hammer.iges at 1 mm: a face whose edges lie off its surface (a model gap), so its
    # refinement stalls over the target (2.4 mm); the stage simplifies it all the same, with
    # the deviation it measures as its bound, and that deviation does not grow (measured
    # here, unsewn: 2,285 -> 1,267 triangles; sewn, through prep.convert: 1,218 -> 516).
    # It used to leave such faces whole.
    off, on = _corpus_pair("occt/hammer.iges", 1.0)
    (_, a, ra), (_, b, rb) = off, on
    assert ra.guarantee == rb.guarantee == "stalled"

    def per_face(part):
        dev = np.zeros(part.n_faces)
        np.maximum.at(dev, part.triangle_face, np.nan_to_num(part.triangle_deviation.astype(float)))
        return dev, np.bincount(part.triangle_face, minlength=part.n_faces)

    dev_a, n_a = per_face(a)
    dev_b, n_b = per_face(b)
    over = np.flatnonzero(dev_a > 1.0)
    assert len(over) > 0  # the case under test is there
    print(f"\nhammer at 1 mm: stalled faces {over.tolist()}, triangles {n_a[over].tolist()} -> {n_b[over].tolist()}")
    assert n_b[over].sum() < 0.8 * n_a[over].sum()
    assert np.all(dev_b[over] <= dev_a[over] * (1 + 1e-9) + 1e-9)
    assert rb.max_deviation_mm <= ra.max_deviation_mm * (1 + 1e-9) + 1e-9


def test_face_limit_keeps_a_face_over_the_request_at_its_deviation():
    # Within the request: the request less the reserve, never below what the face measures;
    # over it (a B-rep's looser tolerance, a stall): what it measures; no finite deviation:
    # the face is left alone.
    from prep.kernel.optimize import OPTIMIZE_RESERVE, face_limit

    assert face_limit(0.1, 0.05) == pytest.approx((1 - OPTIMIZE_RESERVE) * 0.1)
    assert face_limit(0.1, 0.095) == 0.095
    assert face_limit(0.1, 2.4) == 2.4
    assert face_limit(0.1, float("nan")) is None
