"""Fewer triangles for the same measured deviation: simplify each face's mesh after the
guarantee has met the tolerance, and keep only what the exact surface accepts.

In:  one B-rep face, its measured `prep.kernel.tessellate._FaceMesh` (positions mm in the
     part frame, exact-surface normals and (u, v), outward CCW triangles, the samples
     `measure` filled) and the deviation it may reach (mm).
Out: the face's mesh with fewer triangles over a subset of its own vertices, measured
     (`cent_err`, `edge_err` filled as `measure` fills them), or the input unchanged where
     no candidate passed the checks; and the triangles removed.
Units: mm; angles in degrees.

Why simplification after BRepMesh, not an anisotropic mesher (issue 14's candidates).
BRepMesh places near-isotropic triangles on each face's (u, v) grid, so a cylinder or a
gently curved panel, curved in one direction only, gets the triangles of a sphere. A
quadric-error edge collapse finds the flat directions on its own: along a cylinder's
rulings a collapse costs nothing, across them it costs the sag, so the triangles it leaves
are long where the surface does not bend and short where it does, on every surface kind
(B-splines included), not only on the analytic kinds a dedicated mesher would cover.
meshoptimizer (almeshopt, as `prep.mesh.lod` uses it) does that at C speed and only drops
vertices, so every kept vertex keeps its exact position, normal and (u, v).

What keeps it safe, face by face:
  * the face's boundary is locked vertex by vertex (`vertex_lock`): its B-rep edge polygons,
    shared with the neighbouring faces, its seams (where OCCT duplicates the seam nodes, so
    the seam is an open edge in the index topology) and its poles; the candidate must have
    exactly the same open edges and no edge used more than twice. Conformity across faces,
    the open-edge length and the non-manifold count are then what they were (a candidate
    triangle on an edge used more than twice, or on an open edge that changed, fails and
    is mended like the others);
  * every candidate is measured against the exact surface with `tessellate.distances` at
    the samples `measure` uses (centroids, edge midpoints) and, because the triangles grow,
    at three more interior points each (barycentric (4, 1, 1) / 6 and its rotations); it
    must hold `limit`;
  * no triangle folds (BRepMesh's own folds excepted, which stay as they are, their corners
    locked): its geometric normal agrees with its corners' exact normals, and in
    (u, v) it keeps the orientation every original triangle had;
  * no new sliver: the smallest angle stays at least min(1 degree, the original's smallest
    outside its folds);
  * the angular deflection stays bounded: the largest angle between a triangle's corner
    normals stays at most max(SPREAD_FACTOR x MeshSettings.angle_deg, the original's largest);
  * with max_edge_length_mm, no edge grows past it.
Where a candidate fails a check, the removed vertices under its failing triangles are
locked and the face simplified again (`optimize_face`); a face that cannot be mended
keeps its mesh.
"""

from __future__ import annotations

import math

import numpy as np

from prep.kernel.tessellate import _FaceMesh, distances
from prep.mesh.canonical import canonical_mesh, canonical_tris
from prep.mesh.subdivide import unique_edges

try:
    from prep.kernel import _checks
except ImportError:  # not built: `triangle_checks` takes its numpy path
    _checks = None

# The error target given to meshoptimizer, as a fraction of the face's limit: its quadric
# error is a distance to the original facets at the vertices, not the chord error inside
# the triangles, so it aims under the limit and the exact check mends the rest.
OPTIMIZE_FRACTION = 0.5

# Simplify-check-lock rounds per face at most (see optimize_face).
REPAIR_ROUNDS = 6

# The share of the tolerance the stage leaves unspent: `prep.gltf.quantize` picks the
# position grid from the budget a part has left (tolerance minus measured deviation), and a
# mesh that spent it all would be written in float32, larger.
OPTIMIZE_RESERVE = 0.1

# Interior samples, barycentric weights (rows), beside the centroid and edge midpoints.
_INTERIOR = np.array([[4.0, 1.0, 1.0], [1.0, 4.0, 1.0], [1.0, 1.0, 4.0]]) / 6.0

SLIVER_DEG = 1.0

# In optimize_face's second pass, a repair round that would lock more than this share of
# the removed vertices halves the error target instead...
SPREAD_OUT = 0.5

# ... and runs only where the first pass removed less than this share of what its first
# candidate did (the faces it mended by locking nearly everything).
PASS2_BELOW = 0.5

# ... and on faces of fewer triangles than this. Measured over the 14 trade-off files at
# 0.01 mm: the second pass on the 26 faces of 5,000 triangles or more cost 38% of the
# stage's work (meshoptimizer runs times triangles: 1.65 M of 4.33 M) and removed none;
# on the smaller faces it removed 1,698. (At 1,000 it also skipped cornetta's B-spline
# strips at 0.1 mm, 3,800 triangles.)
PASS2_MAX_TRIANGLES = 5000

# The largest angle between two corner normals of a triangle the stage may leave, as a
# multiple of MeshSettings.angle_deg (or the face's own largest, where that is more).
# BRepMesh holds the angle per segment; held here at 1x it was the check most candidates
# failed on rim.step at 0.1 mm (its fillet tori): 11% fewer triangles there (50956 to
# 45384), at 2x 22% (to 39714). 2x keeps the shading of small fillets from turning
# faceted; the chord tolerance, not this, is the guarantee.
SPREAD_FACTOR = 2.0


def face_limit(request_mm: float, face_error_mm: float) -> float | None:
    """The deviation a face may reach in this stage, mm: the request less the reserve, but
    never below what it measures already (so a face over the request, held to its B-rep's
    looser tolerance or stalled over its target, may keep its deviation and not grow);
    None for a face without a finite measured deviation (leave it alone)."""
    if not math.isfinite(face_error_mm):
        return None
    return max((1.0 - OPTIMIZE_RESERVE) * request_mm, face_error_mm)


def locked_vertices(tris: np.ndarray, n: int, unique=None) -> np.ndarray:
    """(n,) bool: vertices on an edge used by one triangle (B-rep edges, seams, poles) or
    by more than two (left as they are), and vertices no triangle uses. `unique`: the
    triangles' `unique_edges`, where the caller has it."""
    edges, tri_edge = unique_edges(tris) if unique is None else unique
    use = np.bincount(tri_edge.ravel(), minlength=len(edges))
    lock = np.ones(n, dtype=bool)
    lock[tris.ravel()] = False
    lock[edges[use != 2].ravel()] = True
    return lock


def _open_edges(tris: np.ndarray, n: int, unique=None) -> tuple[np.ndarray, bool]:
    """(sorted open-edge keys, whether some edge is used by more than two triangles), for
    triangles over n vertices; `unique`: their `unique_edges`, where the caller has it."""
    edges, tri_edge = unique_edges(tris) if unique is None else unique
    use = np.bincount(tri_edge.ravel(), minlength=len(edges))
    keys = edges[use == 1, 0] * n + edges[use == 1, 1]
    return np.sort(keys), bool((use > 2).any())


def _topology_changed(cand, n, edges, tri_edge, open_before) -> np.ndarray:
    """(t,) bool: the candidate's triangles on an edge used more than twice, on an open edge
    the original did not have, or at an original open edge the candidate lost or closed.
    The locks keep every open edge's vertices, but beside BRepMesh's folds meshoptimizer
    was measured stacking a third triangle on a locked boundary edge (wrenchnut.stp's
    thread faces); those triangles are mended like any other failing ones."""
    use = np.bincount(tri_edge.ravel(), minlength=len(edges))
    # Both key lists are sorted and unique (unique_edges' order), so membership is a
    # searchsorted each way: np.isin and np.setdiff1d sort them again (0.15 s of the
    # rim's 1.6 s stage at 0.01 mm).
    keys = edges[:, 0] * n + edges[:, 1]
    wrong = (use > 2) | ((use == 1) != _find_sorted(open_before, keys)[0])
    bad = wrong[tri_edge].any(axis=1)
    lost = open_before[~_find_sorted(keys[use == 1], open_before)[0]]
    if len(lost):
        ends = np.zeros(n, dtype=bool)
        ends[np.concatenate([lost // n, lost % n])] = True
        bad |= ends[cand].any(axis=1)
    return bad


def _find_sorted(keys: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hit (len(q),) bool, index (len(q),) int64): which of q are in `keys`, a sorted
    int64 array, and where (the index is meaningless where hit is False)."""
    i = np.minimum(np.searchsorted(keys, q), max(len(keys) - 1, 0))
    hit = (keys[i] == q) if len(keys) else np.zeros(len(q), dtype=bool)
    return hit, i


def _tri_keys(tris: np.ndarray, n: int) -> np.ndarray:
    """(t,) int64: one key per triangle over n vertices, whatever its corners' order."""
    s = np.sort(tris, axis=1)
    return (s[:, 0] * n + s[:, 1]) * n + s[:, 2]


def min_angles_deg(p: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(t,) smallest interior angle of each triangle, degrees (0 for a degenerate one)."""
    a, b, c = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
    # Each side and its length once: the angle at a is between b - a and c - a = -(a - c).
    e = (b - a, c - b, a - c)
    ln = [np.sqrt(np.einsum("ij,ij->i", x, x)) for x in e]
    cmax = np.full(len(tris), -1.0)
    for i, j in ((0, 2), (1, 0), (2, 1)):
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = -np.einsum("ij,ij->i", e[i], e[j]) / (ln[i] * ln[j])
        cmax = np.maximum(cmax, np.clip(np.nan_to_num(cos, nan=1.0), -1.0, 1.0))
    # arccos falls as cos grows: the smallest angle is at the largest cosine.
    return np.degrees(np.arccos(cmax))


def _facing(p, nor, tris) -> np.ndarray:
    """(t,) dot of each triangle's geometric normal (unnormalised) with its corners'
    summed exact normals: > 0 where it faces the way the surface does."""
    u, v = p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]]
    g = np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1],
                  u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                  u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], axis=1)  # np.cross, without its overhead
    return np.einsum("ij,ij->i", g, nor[tris].sum(axis=1))


def _normal_spread_deg(nor, tris) -> np.ndarray:
    """(t,) largest angle between two corner normals of each triangle, degrees."""
    n = nor[tris]
    cos = np.minimum.reduce([np.einsum("ij,ij->i", n[:, i], n[:, j]) for i, j in ((0, 1), (1, 2), (2, 0))])
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def triangle_checks(p, nor, uv, tris) -> np.ndarray:
    """(t, 4) float64 per triangle: `_facing`, twice its signed (u, v) area,
    `min_angles_deg` and `_normal_spread_deg`, in one compiled pass where it was built
    (`prep/kernel/_checks.c`: the same expressions, equal to rounding, since its dot
    products may sum in another order than einsum's), else by those numpy functions.
    p, nor (n, 3) float64 (mm, unit normals), uv (n, 2)."""
    tris = np.ascontiguousarray(tris, dtype=np.int64).reshape(-1, 3)
    if _checks is None:
        d1, d2 = uv[tris[:, 1]] - uv[tris[:, 0]], uv[tris[:, 2]] - uv[tris[:, 0]]
        return np.column_stack([_facing(p, nor, tris), d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0],
                                min_angles_deg(p, tris), _normal_spread_deg(nor, tris)])
    out = np.empty((len(tris), 4))
    _checks.triangle_checks(np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(nor, dtype=np.float64),
                            np.ascontiguousarray(uv, dtype=np.float64), tris, out)
    return out


def _simplify(local: np.ndarray, tris: np.ndarray, lock: np.ndarray, error_mm: float) -> np.ndarray:
    """meshoptimizer's edge collapse on one face: (t', 3) int64 over the same vertices.
    `local`: (n, 3) float32 positions relative to the face's centre, mm."""
    import almeshopt

    idx = np.ascontiguousarray(tris.reshape(-1).astype(np.uint32))
    # No attribute steers the collapses (weight 0): normals and (u, v) of kept vertices
    # stay exact whatever is dropped, and the checks below judge the result.
    attrs = np.zeros((len(local), 1), dtype=np.float32)
    weights = np.zeros(1, dtype=np.float32)
    flags = np.ascontiguousarray(np.where(lock, almeshopt.SIMPLIFY_VERTEX_LOCK, 0).astype(np.uint8))
    # Target index count 0: the error bound decides how far it goes. Absolute error: mm.
    out, _ = almeshopt.simplify_with_attributes(idx, local, attrs, weights, 0, float(error_mm),
                                                vertex_lock=flags,
                                                options=almeshopt.SIMPLIFY_ERROR_ABSOLUTE)
    return out.reshape(-1, 3).astype(np.int64)


def _samples(fm: _FaceMesh, tris: np.ndarray, edges: np.ndarray):
    """Points (s, 3) mm and (u, v) guesses (s, 2): centroids, edge midpoints (in the order
    `measure` fills cent_err and edge_err), then the interior points."""
    p, uv = fm.positions, fm.uv
    pts = [p[tris].mean(axis=1), p[edges].mean(axis=1)]
    uvs = [uv[tris].mean(axis=1), uv[edges].mean(axis=1)]
    for w in _INTERIOR:
        pts.append(np.einsum("k,tkj->tj", w, p[tris]))
        uvs.append(np.einsum("k,tkj->tj", w, uv[tris]))
    return np.concatenate(pts), np.concatenate(uvs)


class _Measured:
    """The samples measured so far on one face, keyed by the triangle's (sorted corner
    triple) and the edge's (sorted pair) vertices, so that a repair round measures only
    the triangles and edges it has not seen: a triangle kept from the original mesh keeps
    the deviation `measure` gave it (its interior points are not needed: the stage leaves
    it as the guarantee accepted it), and one the previous round made keeps its samples.
    Sorted int64 keys with their values, merged as rounds add to them."""

    def __init__(self, n: int, fm: _FaceMesh):
        self.n = n
        self.tk, self.tc, self.ti = self._tkey(fm.tris), fm.cent_err.astype(float), np.full(len(fm.tris), -np.inf)
        self.ek, self.ed = self._ekey(fm.edges), fm.edge_err.astype(float)
        self._sort()

    def _tkey(self, tris):
        return _tri_keys(tris, self.n)

    def _ekey(self, edges):
        return np.minimum(edges[:, 0], edges[:, 1]) * self.n + np.maximum(edges[:, 0], edges[:, 1])

    def _sort(self):
        o = np.argsort(self.tk, kind="stable")
        self.tk, self.tc, self.ti = self.tk[o], self.tc[o], self.ti[o]
        o = np.argsort(self.ek, kind="stable")
        self.ek, self.ed = self.ek[o], self.ed[o]

    def lookup(self, face, fm: _FaceMesh, tris, edges):
        """(centroid (t,), interior max (t,), midpoint (e,)) deviations for `tris` and
        `edges`, measuring (`distances`) those not seen yet; None without a surface."""
        tk, ek = self._tkey(tris), self._ekey(edges)
        th, ti = _find_sorted(self.tk, tk)
        eh, ei = _find_sorted(self.ek, ek)
        new_t, new_e = np.flatnonzero(~th), np.flatnonzero(~eh)
        # A triangle twice in one candidate cannot be (the open-edge check ran first),
        # but an edge key may repeat nowhere either: unique_edges gave them.
        if len(new_t) or len(new_e):
            pts, uvs = _samples(fm, tris[new_t], edges[new_e])
            d = distances(face, pts, uvs)
            if d is None:
                return None
            a, b = len(new_t), len(new_e)
            cent, mid = d[:a], d[a:a + b]
            inner = d[a + b:].reshape(len(_INTERIOR), a)
            # NaN (a failed projection) must fail the check: max keeps it.
            inner = np.where(np.isfinite(inner), inner, np.inf).max(axis=0, initial=-np.inf)
            self.tk = np.concatenate([self.tk, tk[new_t]])
            self.tc = np.concatenate([self.tc, cent])
            self.ti = np.concatenate([self.ti, inner])
            self.ek = np.concatenate([self.ek, ek[new_e]])
            self.ed = np.concatenate([self.ed, mid])
            self._sort()
            _, ti = _find_sorted(self.tk, tk)
            _, ei = _find_sorted(self.ek, ek)
        return self.tc[ti], self.ti[ti], self.ed[ei]


def _covered(uv: np.ndarray, tris: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(k,) bool: which (u, v) points (k, 2) lie in the (u, v) bounding box of some triangle
    of `tris`, widened by a tenth of its size (a removed vertex near a bad triangle's edge
    belongs to it as well). Non-finite (u, v) cover, and are covered by, nothing.

    Cost: the points are sorted along the axis they spread most on; each box takes the run
    of points within its extent there (searchsorted) and tests only those on the other
    axis: the same answer as every point against every box, without the (t, k) product."""
    out = np.zeros(len(pts), dtype=bool)
    if len(pts) == 0 or len(tris) == 0:
        return out
    if _checks is not None:  # the same comparisons in one compiled loop (prep/kernel/_checks.c)
        pts = np.ascontiguousarray(pts, dtype=np.float64)
        ax = int(np.argmax(np.ptp(pts, axis=0)))
        flags = np.zeros(len(pts), dtype=np.uint8)
        _checks.covered(np.ascontiguousarray(uv, dtype=np.float64), np.ascontiguousarray(tris, dtype=np.int64),
                        pts, np.argsort(pts[:, ax], kind="stable").astype(np.int64), ax, flags)
        return flags.view(bool)
    # A box with a non-finite corner covers nothing, a non-finite point is covered by
    # nothing (as in the compiled loop).
    tris = tris[np.isfinite(uv[tris]).all(axis=(1, 2))]
    inf_pts = ~np.isfinite(pts).all(axis=1)
    if inf_pts.any():
        pts = np.where(inf_pts[:, None], np.nan, pts)
    if len(tris) == 0:
        return out
    lo, hi = uv[tris].min(axis=1), uv[tris].max(axis=1)
    pad = 0.1 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    ax = int(np.argmax(np.ptp(pts, axis=0)))
    other = 1 - ax
    srt = np.argsort(pts[:, ax], kind="stable")
    key = pts[srt, ax]
    start = np.searchsorted(key, lo[:, ax], side="left")
    stop = np.searchsorted(key, hi[:, ax], side="right")
    size = np.maximum(stop - start, 0)
    # Boxes in chunks of about a million (box, point) pairs.
    ends = np.cumsum(size)
    first = 0
    while first < len(tris):
        last = int(np.searchsorted(ends, (ends[first - 1] if first else 0) + 1_000_000, side="right"))
        last = max(last, first + 1)
        sz = size[first:last]
        total = int(sz.sum())
        if total:
            box = np.repeat(np.arange(first, last), sz)
            offs = np.arange(total) - np.repeat(np.cumsum(sz) - sz, sz)
            j = srt[start[box] + offs]
            q = pts[j, other]
            inside = (q >= lo[box, other]) & (q <= hi[box, other])
            out[j[inside]] = True
        first = last
    return out


def optimize_face(face, fm: _FaceMesh, limit_mm: float, angle_deg: float,
                  max_edge_mm: float | None = None, ceiling_mm: float | None = None) -> tuple[_FaceMesh, int]:
    """The face's mesh simplified as far as the checks above allow, with `limit_mm` as its
    deviation bound, and the triangles removed (0 where it keeps `fm`). `fm` must be
    measured (`measure` returned True); it is not changed. `ceiling_mm` (default
    `limit_mm`): what no sample may pass even by rounding (the request).

    Rounding: meshoptimizer may list a kept triangle's corners in another order, which
    changes its samples and angles in the last bits; a face at its limit would then fail
    on its own unchanged triangles, and a part moved far from the origin would simplify
    otherwise than at it (tests/test_tessellate.py's translation test). So the checks
    allow that rounding: deviation by 1e-9 of the face's size plus a few ulps of its
    coordinates (never past `ceiling_mm`), angles by 1e-9 degree. Where the part sits
    does not change meshoptimizer's input either: the face is renumbered canonically,
    its (u, v) Delaunay ties re-broken by that numbering, its positions put on a grid
    relative to its own centre.

    Cost: samples are measured once per triangle and edge (`_Measured`): the original
    triangles keep `measure`'s values, and a repair round measures only what it made new.

    Repair: meshoptimizer's quadric error is a distance at the vertices, to the original
    facets; the chord error peaks inside the new, larger triangles (measured on rim.step's
    tori: a collapse meshoptimizer prices near 0 leaves a triangle 2-3x over the limit).
    So the triangles a check rejects are not accepted but mended: the removed vertices
    under them (in (u, v)) are locked and the face simplified again, up to REPAIR_ROUNDS
    times; what still fails then keeps its original mesh.

    Second pass: where the failures of a round lie under most of what it removed, the
    collapses went too far all over rather than in a few places, and locking leaves
    little to collapse (cornetta.stp at 1 mm: a 1,218-triangle B-spline strip taken to 30,
    16 of them over, whose boxes cover 594 of the removed vertices). Where the first pass
    met that and removed less than PASS2_BELOW of its first candidate's triangles (on
    faces under PASS2_MAX_TRIANGLES), the face is simplified again from that round on,
    halving the error target at such rounds instead of locking; the pass that removes
    more wins. Measured over the 14 trade-off files, against the stage before this pass
    and before BRepMesh's own folds were kept (below): 42,885 to 33,717 triangles at 1 mm,
    83,087 to 72,905 at 0.1 mm, 568,743 to 553,039 at 0.01 mm, every file still within
    tolerance."""
    tris = fm.tris
    n = len(fm.positions)
    if len(tris) < 4 or len(fm.cent_err) != len(tris):
        return fm, 0
    if n >= 2 ** 20:
        return fm, 0  # the sample keys (`_Measured`) would overflow int64
    if locked_vertices(tris, n).all():
        # Nothing to collapse (a plane's or a cylinder strip's mesh: every vertex on the
        # boundary), whatever the numbering below: flipping ties moves no boundary edge.
        # Half the faces of the trade-off files at 0.1 mm, 15% of the stage's time.
        return fm, 0
    p, nor, uv = fm.positions, fm.normals, fm.uv
    # meshoptimizer sees the face in a canonical numbering (`canonical_order`): `order`
    # maps it to fm's, `rank` back; with its pole copies chosen and its (u, v) ties broken
    # by that numbering (`canonical_mesh`). Together: the same input wherever the part
    # sits. The locks and open edges are those of that input.
    local, order, rank, tris = canonical_mesh(p, uv, tris)
    unique0 = unique_edges(tris)
    lock = locked_vertices(tris, n, unique0)
    if lock.all():
        return fm, 0
    open_before, nm_before = _open_edges(tris, n, unique0)
    if nm_before:
        return fm, 0
    # BRepMesh's own folds (triangles facing against the exact normals: measured on
    # wrenchnut.stp's thread B-splines, 16 to 25 a face, slivers under 0.2 degree) stay as
    # they are: their corners are locked, so no collapse touches them, and the checks below
    # judge every other triangle. Refusing such a face instead kept 8,400 of wrenchnut's
    # 11,214 triangles out of the stage, about half of which it removes.
    checks0 = triangle_checks(p, nor, uv, tris)
    fold0 = ~(checks0[:, 0] > 0)
    if fold0.all():
        return fm, 0
    sound = ~fold0
    folds = np.sort(_tri_keys(tris[fold0], n))
    if fold0.any():
        lock[tris[fold0].ravel()] = True
        if lock.all():
            return fm, 0
    uv_sign0 = np.sign(checks0[sound, 1])
    uv_ok = bool((uv_sign0 == uv_sign0[0]).all() and uv_sign0[0] != 0)
    min_angle = min(SLIVER_DEG, float(checks0[sound, 2].min())) - 1e-9
    spread = max(SPREAD_FACTOR * angle_deg, float(checks0[sound, 3].max())) + 1e-9
    ceiling = limit_mm if ceiling_mm is None else max(ceiling_mm, limit_mm)
    # Rounding allowance: of the face's size, not of its distance to the origin (which
    # would let a translated copy accept what the original rejects), plus a few ulps of
    # its coordinates.
    extent = float((p.max(axis=0) - p.min(axis=0)).max())
    bound = min(limit_mm + 1e-9 * max(1.0, extent) + 8 * np.finfo(float).eps * float(np.abs(p).max()), ceiling)
    local_c = np.ascontiguousarray(local[order])
    tris_c = canonical_tris(rank[tris])
    used0 = np.unique(tris)
    e0 = unique0[0]
    ring = np.concatenate([e0, e0[:, ::-1]])  # (2e, 2) directed original edges
    measured = _Measured(n, fm)
    best: tuple[_FaceMesh, int] = (fm, 0)
    # The second pass would repeat the first round for round up to the first round whose
    # failures spread out, and halve the target there: it resumes from that round's locks.
    resume, potential = None, None
    for spread_out in (False, True):
        if spread_out:
            if resume is None or best[1] >= PASS2_BELOW * potential or len(tris) >= PASS2_MAX_TRIANGLES:
                break
            lock, target, rounds = resume
        else:
            lock, target, rounds = lock.copy(), OPTIMIZE_FRACTION * limit_mm, REPAIR_ROUNDS
        for k in range(rounds):
            cand = order[_simplify(local_c, tris_c, lock[order], target)]
            if potential is None:
                potential = len(tris) - len(cand)
            if len(cand) >= len(tris) or len(cand) == 0:
                break
            edges, tri_edge = unique_edges(cand)
            bad = _topology_changed(cand, n, edges, tri_edge, open_before)
            chk = triangle_checks(p, nor, uv, cand)
            bad |= ~(chk[:, 0] > 0)
            if uv_ok:
                bad |= np.sign(chk[:, 1]) != uv_sign0[0]
            bad |= chk[:, 2] < min_angle
            bad |= chk[:, 3] > spread
            if len(folds):
                bad &= ~_find_sorted(folds, _tri_keys(cand, n))[0]  # a fold kept as BRepMesh made it
            if max_edge_mm:
                long = np.linalg.norm(p[edges[:, 0]] - p[edges[:, 1]], axis=1) > max_edge_mm
                bad |= long[tri_edge].any(axis=1)
            got = measured.lookup(face, fm, cand, edges)
            if got is None:
                return best
            cent, inner, mid = got
            t = len(cand)
            ok = lambda x: np.isfinite(x) & (x <= bound)  # noqa: E731
            bad |= ~ok(cent) | (inner > bound) | (~ok(mid))[tri_edge].any(axis=1)
            if not bad.any():
                used = np.unique(cand)
                remap = np.full(n, -1, dtype=np.int64)
                remap[used] = np.arange(len(used))
                if len(tris) - t > best[1]:
                    best = (_FaceMesh(p[used], nor[used], uv[used], remap[cand], fm.fingerprint,
                                      cent_err=cent, edges=remap[edges], edge_err=mid), len(tris) - t)
                break
            removed = np.zeros(n, dtype=bool)
            removed[used0] = True
            removed[cand.ravel()] = False
            # The removed vertices under the failing triangles, and those next (in the
            # original mesh) to their corners: a failing triangle over kept vertices only
            # has them.
            near = np.zeros(n, dtype=bool)
            near[np.flatnonzero(removed)[_covered(uv, cand[bad], uv[removed])]] = True
            corner = np.zeros(n, dtype=bool)
            corner[cand[bad].ravel()] = True
            near[ring[:, 1][corner[ring[:, 0]]]] = True
            hit = np.flatnonzero(near & removed)
            if len(hit) == 0:
                break  # nothing left to lock there: not mendable this way
            if len(hit) > SPREAD_OUT * int(removed.sum()):
                if not spread_out and resume is None:
                    resume = (lock.copy(), 0.5 * target, rounds - k - 1)
                if spread_out:
                    target *= 0.5
                    continue
            lock[hit] = True
    return best
