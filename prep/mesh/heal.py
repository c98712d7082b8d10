"""Heal a part's mesh: zip T-junctions, weld cracks, fill thin holes, keep hard edges
(`heal_mesh`).

In:  positions (n, 3) float64 mm and triangles (m, 3) int64 (per-face vertices, as the
     tessellation stage writes them); for healing a `prep.mesh.part.Part`, a tolerance and
     optionally samples of the B-rep's free boundary (`prep.kernel.sew.free_edge_points`).
Out: the healed Part and a `WeldReport`.
Units: mm.

Coincident vertices and edge counts come from `prep.mesh.edges`.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np

from prep.mesh.edges import (coincidence_eps, edge_keys, label_stats,
                             merge_coincident)
from prep.mesh.part import Part
from prep.mesh.proximity import NearestPoints


# =========================================================================== mesh healing
#
# The stages below take a `prep.mesh.part.Part` and return a new one; they import no OCP.
# Vocabulary:
#   eps        the part's coincidence distance, 1e-9 of its largest coordinate (at least
#              1e-9 mm): vertices within eps are one point. OCCT writes a node of a shared
#              edge, a seam or a pole into each face's triangulation with the same
#              coordinates, so merging at eps changes nothing geometrically.
#   label      a cluster of vertices within eps (`merge_coincident`).
#   open edge  an edge between two labels used by one triangle only: a true boundary or a
#              crack. (`edge_stats` counts exactly these.)
#   tolerance  the caller's healing tolerance, mm (the sewing tolerance): vertices on
#              open edges closer than this are one point the B-rep did not share.
#   protect    optional (n,) bool: vertices on the B-rep's true free boundary. They are
#              never moved or merged beyond eps, so a panel's outer edge stays open even
#              where it passes within the tolerance of other geometry.


@dataclass(frozen=True)
class WeldReport:
    """What healing a part's mesh did; lengths in mm. Open and non-manifold edges are
    counted as `edge_stats` counts them, at the part's coincidence eps.

    Attributes:
        open_edges_before, open_length_before_mm: open edges of the input mesh.
        open_edges_after, open_length_after_mm: open edges of the output mesh.
        non_manifold_before, non_manifold_after: edges used by three or more triangles.
        tjunctions_fixed: vertices inserted into an open edge of another face (zip_cracks).
        degenerate_removed: triangles removed because two corners coincide.
        flipped_triangles: triangles whose geometric normal turned against the one they
            had, or stopped agreeing with their vertex normals (merges and splits that would
            flip one are refused, so this is 0; the tests check).
        vertices_before, vertices_after: vertex counts.
        merged_points: crack merges made: points beyond eps apart that became one.
        refused_merges: candidate merges refused (two vertices of one face, or a flip).
        crease_splits: welded points that keep more than one normal (hard edges).
        holes_filled: triangles added to close holes of three or four crack edges.
        boundary_length_after_mm: of the output's open length, the part along the B-rep's
            free edges (its true boundary), when those were given; else None.
        seconds: wall time, s.
        max_moved_mm: how far healing moved the surface at most: the largest distance of
            a vertex from where it was (a weld moves copies to their mean), or of a vertex
            zip_cracks inserted from the edge it split, plus its weld move. Every point of
            the healed mesh is within this of the unhealed mesh's surface. At most the
            tolerance where only welding moved vertices, twice it where an inserted vertex
            was welded again (in practice it stays under the tolerance: the tests measure).
    """

    open_edges_before: int
    open_length_before_mm: float
    open_edges_after: int
    open_length_after_mm: float
    non_manifold_before: int
    non_manifold_after: int
    tjunctions_fixed: int = 0
    degenerate_removed: int = 0
    flipped_triangles: int = 0
    vertices_before: int = 0
    vertices_after: int = 0
    merged_points: int = 0
    refused_merges: int = 0
    crease_splits: int = 0
    holes_filled: int = 0
    boundary_length_after_mm: float | None = None
    seconds: float = 0.0
    max_moved_mm: float = 0.0

    @property
    def crack_length_after_mm(self) -> float | None:
        """Open length off the B-rep's free boundary: what is left of the cracks, mm."""
        if self.boundary_length_after_mm is None:
            return None
        return max(0.0, self.open_length_after_mm - self.boundary_length_after_mm)


def _replace(part: Part, **arrays) -> Part:
    fields = dict(name=part.name, positions=part.positions, normals=part.normals,
                  surface_uv=part.surface_uv, vertex_face=part.vertex_face,
                  triangles=part.triangles, triangle_face=part.triangle_face,
                  face_colors=part.face_colors, color=part.color)
    fields.update(arrays)
    return Part(**fields)


def _labels(part: Part) -> np.ndarray:
    return merge_coincident(part.positions, coincidence_eps(part.positions))


def _open_half_edges(labels: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Open edges at the label level: (tri (k,), side (k,)), edge `side` of triangle `tri`
    (corner side to corner side+1) used by no other triangle."""
    if len(triangles) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    key, collapsed = edge_keys(labels, triangles)
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    idx = np.flatnonzero((counts[inverse] == 1) & ~collapsed)
    return idx // 3, idx % 3


def _geometric_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    p0 = positions[triangles[:, 0]]
    u = positions[triangles[:, 1]] - p0
    v = positions[triangles[:, 2]] - p0
    # np.cross written out: a third of its time on (m, 3) arrays.
    return np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1],
                     u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                     u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], axis=1)


def _orientation_ok(g: np.ndarray, normals, triangles) -> np.ndarray:
    """(m,) bool: the geometric normals `g` agree with the sum of the triangles' vertex
    normals (False for zero-area triangles)."""
    vn = np.asarray(normals, dtype=np.float64)[triangles].sum(axis=1)
    return np.einsum("ij,ij->i", g, vn) > 0


class _FlipCheck:
    """Flip test of re-built triangles against `before`'s triangles of the same index."""

    def __init__(self, before: Part):
        self.g_old = _geometric_normals(before.positions, before.triangles)
        self.had_area = np.einsum("ij,ij->i", self.g_old, self.g_old) > 0
        self.ok_old = _orientation_ok(self.g_old, before.normals, before.triangles)

    def __call__(self, positions, normals, triangles) -> np.ndarray:
        """(m,) bool: the geometric normal turned (dot <= 0 against the old one, which had
        area), or it agreed with its vertex normals before and does not now."""
        g_new = _geometric_normals(positions, triangles)
        turned = self.had_area & (np.einsum("ij,ij->i", self.g_old, g_new) <= 0)
        return turned | (self.ok_old & ~_orientation_ok(g_new, normals, triangles))


def _label_face_keys(labels: np.ndarray, vertex_face: np.ndarray, n_faces: int) -> np.ndarray:
    """Sorted unique keys label * n_faces + face of every (label, face of one of its
    copies): `key in keys` says whether a label has a vertex of that face."""
    return np.unique(labels.astype(np.int64) * n_faces + vertex_face)


def _label_faces(labels: np.ndarray, vertex_face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR of the faces of each label: (offsets (k+1,), faces sorted per label)."""
    k = int(labels.max()) + 1 if len(labels) else 0
    nf = int(vertex_face.max(initial=0)) + 1
    key = _label_face_keys(labels, vertex_face, nf)
    return np.searchsorted(key // nf, np.arange(k + 1)), key % nf


def _contains(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    i = np.minimum(np.searchsorted(sorted_keys, keys), max(len(sorted_keys) - 1, 0))
    return (sorted_keys[i] == keys) if len(sorted_keys) else np.zeros(len(keys), dtype=bool)


# Chord sag allowed at an open edge's midpoint when testing that it follows a B-rep free
# edge, as a fraction of the edge length: tan(angle / 4) / 2 for a chord turning by the
# mesher's angular deflection (0.044 at prep's default 20 degrees).
BOUNDARY_SAG = 0.05


class _Boundary:
    """The B-rep's true free boundary, as samples along its free edges: a mesh edge lies
    on it when both its ends are within `dist` of the samples and its midpoint within
    `dist` plus the chord sag (`BOUNDARY_SAG` of its length)."""

    def __init__(self, points: np.ndarray, dist: float):
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self._nearest = NearestPoints(self.points)  # its tree, where one is built, serves every call
        self.dist = float(dist)

    def near(self, q: np.ndarray, dist) -> np.ndarray:
        """(k,) bool: points q within `dist` (scalar or (k,)) of the samples."""
        dist = np.broadcast_to(np.asarray(dist, dtype=np.float64), (len(q),))
        if len(self.points) == 0 or len(q) == 0:
            return np.zeros(len(q), dtype=bool)
        d, _ = self._nearest.query(q, upper=float(dist.max()) * (1 + 1e-12))
        return d <= dist

    def edges(self, positions: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(k,) bool: the edges (a[i], b[i]) lie along the free boundary."""
        pa, pb = positions[a], positions[b]
        length = np.linalg.norm(pb - pa, axis=1)
        return (self.near(pa, self.dist) & self.near(pb, self.dist)
                & self.near(0.5 * (pa + pb), self.dist + BOUNDARY_SAG * length))


def _crack_half_edges(positions, triangles, labels, boundary: _Boundary | None):
    """Open half-edges off the free boundary: (tri, side, a, b) with a -> b the edge's
    vertices, corner side to side + 1 of triangle tri."""
    tri, side = _open_half_edges(labels, triangles)
    a = triangles[tri, side]
    b = triangles[tri, (side + 1) % 3]
    if boundary is not None and len(tri):
        crack = ~boundary.edges(positions, a, b)
        tri, side, a, b = tri[crack], side[crack], a[crack], b[crack]
    return tri, side, a, b


# --------------------------------------------------------------------------- degenerate

def remove_degenerate(part: Part, *, labels: np.ndarray | None = None) -> tuple[Part, int]:
    """Remove the triangles two of whose corners are one point (the same vertex, or
    vertices within the part's coincidence eps). They cover no area, and removing one
    opens nothing: its two other edges coincide, so their neighbours meet each other.
    Needles (three distinct, collinear corners) are kept: removing one would open a
    zero-width crack beside it. Returns (part, number removed)."""
    t = part.triangles
    if len(t) == 0:
        return part, 0
    labels = _labels(part) if labels is None else labels
    lt = labels[t]
    bad = (lt[:, 0] == lt[:, 1]) | (lt[:, 1] == lt[:, 2]) | (lt[:, 2] == lt[:, 0])
    n = int(bad.sum())
    if n == 0:
        return part, 0
    return _replace(part, triangles=t[~bad].copy(), triangle_face=part.triangle_face[~bad].copy()), n


# --------------------------------------------------------------------------- T-junctions

def zip_cracks(part: Part, tolerance_mm: float, *, protect: np.ndarray | None = None,
               boundary_points: np.ndarray | None = None, boundary_distance_mm: float | None = None,
               max_passes: int = 4) -> tuple[Part, int]:
    """Close T-junctions and small gaps between the boundary chains of neighbouring faces.

    Where a vertex on an open edge of one face lies within `tolerance_mm` of the interior of
    an open edge of another face (and farther than the tolerance from both its ends: nearer,
    `weld` merges it with the end vertex instead), the receiving edge's triangle is split
    there by a new vertex of the receiving face placed exactly at the vertex (normal and
    (u, v) interpolated along the edge). Both chains then carry the same points and `weld`
    joins them. A split that would flip a child triangle is skipped; a face's own vertices
    never split its own edges. Open edges along the B-rep's free boundary (`boundary_points`
    within `boundary_distance_mm`, default the tolerance: see `heal_mesh`) neither receive
    a vertex nor give one; `protect`ed vertices neither split an edge nor receive one (an
    edge with a protected end is not split). New vertices are appended after the old ones.
    Returns (part, number of vertices inserted).
    """
    boundary = _make_boundary(boundary_points, boundary_distance_mm, tolerance_mm, part.positions)
    out, n, _, _ = _zip_cracks(part, tolerance_mm, protect, boundary, None, max_passes)
    return out, n


def _make_boundary(points, distance_mm, tolerance_mm, positions) -> _Boundary | None:
    if points is None:
        return None
    dist = distance_mm if distance_mm is not None else tolerance_mm
    return _Boundary(points, max(float(dist), coincidence_eps(positions)))


def _zip_cracks(part: Part, tolerance_mm: float, protect, boundary, labels, max_passes: int = 4):
    """`zip_cracks` on known labels; returns (part, inserted, labels of the output, a
    bound per output vertex on its distance from the input mesh's surface: 0 for the
    input's vertices, for a new one its distance from the edge it split, plus what that
    edge's ends had)."""
    assert tolerance_mm >= 0
    total = 0
    eps = coincidence_eps(part.positions)
    prot = np.zeros(len(part.positions), dtype=bool) if protect is None else np.asarray(protect, dtype=bool)
    assert prot.shape == (len(part.positions),)
    labels = _labels(part) if labels is None else labels
    dev = np.zeros(len(part.positions))
    for _ in range(max_passes):
        part, src, dev = _zip_pass(part, float(tolerance_mm), eps, prot, labels, boundary, dev)
        if len(src) == 0:
            break
        # A new vertex sits exactly on the T-vertex it came from: it takes its label.
        labels = np.concatenate([labels, labels[src]])
        prot = np.concatenate([prot, np.zeros(len(src), dtype=bool)])
        total += len(src)
    return part, total, labels, dev


def _zip_pass(part: Part, tol: float, eps: float, prot: np.ndarray, labels: np.ndarray,
              boundary: _Boundary | None, dev: np.ndarray) -> tuple[Part, np.ndarray, np.ndarray]:
    """One pass of `zip_cracks`. Returns (part, (k,) the T-vertex each new vertex copies,
    `dev` extended to the new vertices)."""
    none = np.zeros(0, dtype=np.int64)
    P, T = part.positions, part.triangles
    if len(T) == 0 or tol <= eps:
        return part, none, dev
    tri, side, a, b = _crack_half_edges(P, T, labels, boundary)
    recv = ~(prot[a] | prot[b])
    tri, side, a, b = tri[recv], side[recv], a[recv], b[recv]
    if len(tri) == 0:
        return part, none, dev
    # T-vertex candidates: one vertex per label on a receiving edge.
    ends = np.concatenate([a, b])
    cand_labels, first = np.unique(labels[ends], return_index=True)
    cand = ends[first]
    pa, pb = P[a], P[b]
    length = np.linalg.norm(pb - pa, axis=1)
    long_enough = np.flatnonzero(length > tol)
    if len(long_enough) == 0:
        return part, none, dev
    from scipy.spatial import cKDTree  # here: a part without cracks never needs scipy

    hits = cKDTree(P[cand]).query_ball_point(0.5 * (pa[long_enough] + pb[long_enough]),
                                              length[long_enough] / 2 + tol)
    count = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
    if count.sum() == 0:
        return part, none, dev
    e = np.repeat(long_enough, count)                         # receiving edge
    j = np.fromiter(itertools.chain.from_iterable(hits), dtype=np.int64, count=int(count.sum()))
    lv = cand_labels[j]
    n_faces = int(max(part.vertex_face.max(initial=0), part.triangle_face.max(initial=0))) + 1
    face_keys = _label_face_keys(labels, part.vertex_face, n_faces)
    f = part.triangle_face[tri[e]].astype(np.int64)
    ok = (lv != labels[a[e]]) & (lv != labels[b[e]]) & ~_contains(face_keys, lv * n_faces + f)
    e, j = e[ok], j[ok]
    d = (pb[e] - pa[e]) / length[e, None]
    q = P[cand[j]] - pa[e]
    s = np.einsum("ij,ij->i", q, d)
    perp = np.linalg.norm(q - s[:, None] * d, axis=1)
    # Beyond the tolerance of both ends (nearer, `weld` merges the T-vertex with the end),
    # within it of the edge, and between its ends.
    far = (np.einsum("ij,ij->i", q, q) > tol * tol) & (np.linalg.norm(P[cand[j]] - pb[e], axis=1) > tol)
    ok = far & (s > 0) & (s < length[e]) & (perp <= tol)
    e, v, s = e[ok], cand[j[ok]], s[ok] / length[e[ok]]
    if len(e) == 0:
        return part, none, dev
    # One split edge per triangle per pass (a triangle with two open edges waits a pass):
    # the one with the most T-vertices, then the lowest edge index.
    per_edge = np.bincount(e, minlength=len(tri))
    edges = np.unique(e)
    order = np.lexsort((edges, -per_edge[edges], tri[edges]))
    edges = edges[order]
    chosen = edges[np.r_[True, tri[edges][1:] != tri[edges][:-1]]]
    keep = np.isin(e, chosen)
    e, v, s = e[keep], v[keep], s[keep]
    order = np.lexsort((s, e))
    e, v, s = e[order], v[order], s[order]
    starts = np.flatnonzero(np.r_[True, e[1:] != e[:-1]])
    stops = np.r_[starts[1:], len(e)]

    new_src, new_s, new_ab, new_tris, new_tf = [], [], [], [], []
    drop = np.zeros(len(T), dtype=bool)
    n_vert = len(P)
    for lo, hi in zip(starts.tolist(), stops.tolist()):
        edge = int(e[lo])
        t, k = int(tri[edge]), int(side[edge])
        pts, last = [], -1.0
        for sv, vv in zip(s[lo:hi].tolist(), v[lo:hi].tolist()):
            if sv - last > 1e-12:  # two T-vertices at one place on the edge: keep one
                pts.append((sv, vv))
                last = sv
        va, vb, vc = int(T[t, k]), int(T[t, (k + 1) % 3]), int(T[t, (k + 2) % 3])
        chain = np.concatenate([P[va][None], P[[vv for _, vv in pts]], P[vb][None]])
        g0 = np.cross(P[vb] - P[va], P[vc] - P[va])
        child = np.cross(chain[1:] - chain[:-1], P[vc] - chain[:-1])
        if np.any(child @ g0 <= 0):
            continue  # a child would flip (or vanish): leave this crack to weld
        ids = [va] + list(range(n_vert, n_vert + len(pts))) + [vb]
        new_tris.extend((ids[i], ids[i + 1], vc) for i in range(len(ids) - 1))
        new_tf.extend([part.triangle_face[t]] * (len(ids) - 1))
        new_src.extend(vv for _, vv in pts)
        new_s.extend(sv for sv, _ in pts)
        new_ab.extend((va, vb) for _ in pts)
        n_vert += len(pts)
        drop[t] = True
    if not new_src:
        return part, none, dev
    src = np.array(new_src, dtype=np.int64)
    sp = np.array(new_s)[:, None]
    ab = np.array(new_ab, dtype=np.int64).reshape(-1, 2)
    N = np.asarray(part.normals, dtype=np.float64)
    nrm = (1 - sp) * N[ab[:, 0]] + sp * N[ab[:, 1]]
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    uv = (1 - sp) * part.surface_uv[ab[:, 0]] + sp * part.surface_uv[ab[:, 1]]
    vf = part.vertex_face[ab[:, 0]]  # the receiving face (both ends are its vertices)
    out = _replace(
        part,
        positions=np.concatenate([P, P[src]]),
        normals=np.concatenate([part.normals, nrm.astype(np.float32)]),
        surface_uv=np.concatenate([part.surface_uv, uv]),
        vertex_face=np.concatenate([part.vertex_face, vf]),
        triangles=np.concatenate([T[~drop], np.array(new_tris, dtype=np.int64)]),
        triangle_face=np.concatenate([part.triangle_face[~drop],
                                      np.array(new_tf, dtype=part.triangle_face.dtype)]),
    )
    u = P[ab[:, 1]] - P[ab[:, 0]]
    off = np.linalg.norm(np.cross(P[src] - P[ab[:, 0]], u), axis=1) / np.linalg.norm(u, axis=1)
    return out, src, np.concatenate([dev, off + np.maximum(dev[ab[:, 0]], dev[ab[:, 1]])])


# --------------------------------------------------------------------------- welding

def weld(part: Part, *, tolerance_mm: float, crease_deg: float = 30.0, keep_uv_seams: bool = False,
         protect: np.ndarray | None = None, boundary_points: np.ndarray | None = None,
         boundary_distance_mm: float | None = None) -> tuple[Part, WeldReport]:
    """Merge coincident vertices across faces, keeping hard edges where the CAD has them.

    1. Vertices within the coincidence eps are one point (shared edges, seams, poles).
    2. Vertices on open edges (cracks) within `tolerance_mm` of each other become one point
       too (k-d tree, closest pairs first), never two points of the same B-rep face: a face
       keeps every vertex it has, so no feature of its own collapses. A merge is refused
       too where it could put a copy farther than `tolerance_mm` from the merged point
       (a chain of copies each within the tolerance of the next), so no vertex moves
       farther than the tolerance. Vertices inside faces, on closed edges,
       on open edges only along the B-rep's free boundary (`boundary_points`, see
       `heal_mesh`) or `protect`ed never move. A merged point sits at the mean of its
       copies' positions.
    3. The copies at one point are grouped by their exact surface normals: copies within
       `crease_deg` of the group's mean share one vertex with the renormalised mean normal
       (tangent, G1 joins: seams of cylinders and fillets shade smoothly); the others keep
       their own vertex at the same position (hard edges stay hard).
    4. Merges that would flip a triangle are undone (the report counts them as refused).

    The output has one vertex per (point, normal group), and with `keep_uv_seams` one per
    (point, normal group, face, (u, v)), so that a seam keeps both parameter values for
    texturing. Where copies of several faces share a vertex, `vertex_face` is the lowest of
    their face indices and `surface_uv` that face's (u, v); `triangle_face` keeps each
    triangle's own face. Returns (part, report).
    """
    t0 = time.perf_counter()
    labels = _labels(part)
    before = label_stats(part.positions, part.triangles, labels)
    boundary = _make_boundary(boundary_points, boundary_distance_mm, tolerance_mm, part.positions)
    out, out_labels, c = _weld(part, tolerance_mm, crease_deg, keep_uv_seams, protect, boundary, labels)
    after = label_stats(out.positions, out.triangles, out_labels)
    return out, WeldReport(
        open_edges_before=before.open_edges, open_length_before_mm=before.open_length_mm,
        open_edges_after=after.open_edges, open_length_after_mm=after.open_length_mm,
        non_manifold_before=before.non_manifold_edges, non_manifold_after=after.non_manifold_edges,
        vertices_before=len(part.positions), vertices_after=len(out.positions),
        seconds=time.perf_counter() - t0, **c)


def _weld(part: Part, tolerance_mm: float, crease_deg: float, keep_uv_seams: bool, protect,
          boundary: _Boundary | None, labels: np.ndarray,
          dev: np.ndarray | None = None) -> tuple[Part, np.ndarray, dict]:
    """`weld` on known labels. Returns (part, a point label per output vertex, the
    report's counters). `dev` (n,): how far each vertex already is from the surface it
    came from (zip_cracks' insertions), added to its weld move for max_moved_mm."""
    assert tolerance_mm >= 0 and 0 <= crease_deg <= 180
    P = part.positions
    n = len(P)
    counters = dict(flipped_triangles=0, merged_points=0, refused_merges=0, crease_splits=0, max_moved_mm=0.0)
    if n == 0 or len(part.triangles) == 0:
        return part, labels, counters
    prot = np.zeros(n, dtype=bool) if protect is None else np.asarray(protect, dtype=bool)
    assert prot.shape == (n,)
    eps = coincidence_eps(P)
    n_labels = int(labels.max()) + 1
    count = np.bincount(labels, minlength=n_labels).astype(np.float64)
    lab_pos = np.stack([np.bincount(labels, weights=P[:, k], minlength=n_labels) for k in range(3)], axis=1)
    lab_pos /= count[:, None]
    lab_prot = np.zeros(n_labels, dtype=bool)
    lab_prot[labels[prot]] = True

    # Crack merges: pairs of unprotected labels on cracks within the tolerance.
    _, _, a, b = _crack_half_edges(P, part.triangles, labels, boundary)
    cand = np.unique(labels[np.concatenate([a, b])])
    cand = cand[~lab_prot[cand]]
    pairs = np.zeros((0, 2), dtype=np.int64)
    if len(cand) > 1 and tolerance_mm > eps:
        from scipy.spatial import cKDTree  # here: a part without cracks never needs scipy

        found = cKDTree(lab_pos[cand]).query_pairs(tolerance_mm, output_type="ndarray")
        if len(found):
            pairs = cand[found]
            d = np.linalg.norm(lab_pos[pairs[:, 0]] - lab_pos[pairs[:, 1]], axis=1)
            pairs = pairs[np.argsort(d, kind="stable")]
    offsets, lab_faces = _label_faces(labels, part.vertex_face) if len(pairs) else (None, None)

    flip_check = _FlipCheck(part)
    blocked: set[tuple[int, int]] = set()
    solo = np.zeros(n, dtype=bool)   # vertices that keep their own exact normal
    for _attempt in range(8):
        cluster, refused = _constrained_union(pairs, n_labels, offsets, lab_faces, blocked,
                                              lab_pos, tolerance_mm)
        out, point, image, splits = _build_welded(part, labels, lab_pos, cluster, crease_deg,
                                                  keep_uv_seams, solo)
        flipped = flip_check(out.positions, out.normals, out.triangles)
        if not flipped.any():
            break
        # Undo what flipped them: the crack merges at their corners, else the shared
        # normals there (a sliver nearly edge-on to the surface can disagree with an
        # averaged normal that is within the crease angle of its own).
        size = np.bincount(cluster, minlength=n_labels)
        bad = np.unique(labels[part.triangles[flipped].reshape(-1)])
        moved = set(bad[size[cluster[bad]] > 1].tolist())
        new_blocks = {(i, j) for i, j in pairs.tolist() if i in moved or j in moved} - blocked
        if new_blocks:
            blocked |= new_blocks
            continue
        corners = part.triangles[flipped].reshape(-1)
        if solo[corners].all():
            break  # nothing left to undo; reported as flipped
        solo[corners] = True
    moved = np.linalg.norm(out.positions[image] - P, axis=1)
    moved = float((moved if dev is None else moved + dev).max())
    counters.update(flipped_triangles=int(flipped.sum()), merged_points=int(n_labels - len(np.unique(cluster))),
                    refused_merges=int(refused + len(blocked)), crease_splits=int(splits), max_moved_mm=moved)
    return out, point, counters


def _constrained_union(pairs: np.ndarray, n_labels: int, offsets, lab_faces, blocked,
                       lab_pos: np.ndarray, max_move: float) -> tuple[np.ndarray, int]:
    """Union labels along `pairs` (in order: closest first), refusing every union that
    would put two labels with a common face into one point, that could leave one of the
    point's labels farther than `max_move` from the point (the mean of its labels; bounded
    by the farthest corner of their box), and the pairs in `blocked`.
    Returns (root label per label, number refused)."""
    parent = np.arange(n_labels)
    faces: dict[int, set] = {}
    # root -> (sum of its labels' positions, their count, box low corner, box high corner)
    spread: dict[int, tuple[np.ndarray, int, np.ndarray, np.ndarray]] = {}
    limit = max_move * max_move * (1 + 1e-9)

    def find(x: int) -> int:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    def faces_of(root: int) -> set:
        if root not in faces:
            faces[root] = set(lab_faces[offsets[root]:offsets[root + 1]].tolist())
        return faces[root]

    def spread_of(root: int):
        if root not in spread:
            spread[root] = (lab_pos[root], 1, lab_pos[root], lab_pos[root])
        return spread[root]

    refused = 0
    for i, j in pairs.tolist():
        if (i, j) in blocked:
            continue
        ri, rj = find(i), find(j)
        if ri == rj:
            continue
        fi, fj = faces_of(ri), faces_of(rj)
        if fi & fj:
            refused += 1
            continue
        (s_i, c_i, lo_i, hi_i), (s_j, c_j, lo_j, hi_j) = spread_of(ri), spread_of(rj)
        total, count = s_i + s_j, c_i + c_j
        lo, hi = np.minimum(lo_i, lo_j), np.maximum(hi_i, hi_j)
        mean = total / count
        far = np.maximum(mean - lo, hi - mean)
        if float(far @ far) > limit:
            refused += 1
            continue
        parent[rj] = ri
        faces[ri] = fi | fj
        spread[ri] = (total, count, lo, hi)
        faces.pop(rj, None)
        spread.pop(rj, None)
    roots = parent.copy()
    for x in np.unique(pairs).tolist():
        roots[x] = find(x)
    return roots, refused


def _build_welded(part: Part, labels, lab_pos, cluster, crease_deg, keep_uv_seams,
                  solo) -> tuple[Part, np.ndarray, np.ndarray, int]:
    """The welded part for one clustering of labels into points; `solo` vertices keep a
    vertex and normal of their own. Returns (part, the point index of each output vertex,
    the output vertex of each input vertex, number of points that keep more than one
    normal)."""
    n = len(part.positions)
    roots, root_inv = np.unique(cluster, return_inverse=True)
    npts = len(roots)
    w = np.bincount(root_inv, minlength=npts).astype(np.float64)
    pt_pos = np.stack([np.bincount(root_inv, weights=lab_pos[:, k], minlength=npts) for k in range(3)], axis=1)
    pt_pos /= w[:, None]
    point = root_inv[labels]
    N = np.asarray(part.normals, dtype=np.float64)
    finite = np.all(np.isfinite(N), axis=1)
    cos_crease = math.cos(math.radians(crease_deg))
    group = np.zeros(n, dtype=np.int64)
    order = np.argsort(point, kind="stable")
    sp = point[order]
    starts = np.flatnonzero(np.r_[True, sp[1:] != sp[:-1]])
    sizes = np.diff(np.r_[starts, n])
    # Points of two copies, vectorised: the common case (a node of a shared edge, a seam).
    two = starts[sizes == 2]
    i0, i1 = order[two], order[two + 1]
    same = finite[i0] & finite[i1] & (np.einsum("ij,ij->i", N[i0], N[i1]) >= cos_crease)
    group[i1] = np.where(same, 0, 1)
    splits = int(np.count_nonzero(~same))
    for s, size in zip(starts[sizes > 2].tolist(), sizes[sizes > 2].tolist()):
        reps: list[np.ndarray] = []
        for v in order[s:s + size].tolist():
            g = -1
            if finite[v]:
                for gi, r in enumerate(reps):
                    if np.all(np.isfinite(r)) and float(N[v] @ r) >= cos_crease * float(np.linalg.norm(r)):
                        g = gi
                        break
            if g < 0:
                reps.append(N[v].copy() if finite[v] else np.full(3, np.nan))
                g = len(reps) - 1
            else:
                reps[g] = reps[g] + N[v]  # the group's direction so far (sum of its normals)
            group[v] = g
        splits += int(len(reps) > 1)
    # A solo vertex gets a group of its own: n + its index cannot clash with a greedy group.
    group = np.where(solo, n + np.arange(n), group)
    cols = [point, group]
    if keep_uv_seams:
        uv_lab = merge_coincident(np.column_stack([part.surface_uv, np.zeros(n)]), 1e-12)
        cols += [part.vertex_face.astype(np.int64), uv_lab]
    _, first, inverse = np.unique(np.stack(cols, axis=1), axis=0, return_index=True, return_inverse=True)
    # Renumber by first appearance: the output keeps the input's vertex order.
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    new = rank[inverse.reshape(-1)]
    rep_vertex = np.sort(first)
    m = len(first)
    nsum = np.zeros((m, 3))
    np.add.at(nsum, new, np.where(finite[:, None], N, 0.0))
    length = np.linalg.norm(nsum, axis=1, keepdims=True)
    nrm = np.where(length > 0, nsum / np.where(length > 0, length, 1.0), N[rep_vertex])
    # vertex_face: the lowest face among the copies; surface_uv: that face's copy's.
    vf_in = part.vertex_face.astype(np.int64)
    vf = np.full(m, np.iinfo(np.int64).max)
    np.minimum.at(vf, new, vf_in)
    low = np.flatnonzero(vf_in == vf[new])
    uv_src = np.full(m, n, dtype=np.int64)
    np.minimum.at(uv_src, new[low], low)
    out = _replace(
        part,
        positions=pt_pos[point[rep_vertex]],
        normals=nrm.astype(np.float32),
        surface_uv=part.surface_uv[uv_src].copy(),
        vertex_face=vf.astype(part.vertex_face.dtype),
        triangles=new[part.triangles],
        triangle_face=part.triangle_face.copy(),
    )
    return out, point[rep_vertex], new, splits


# --------------------------------------------------------------------------- the stage

# --------------------------------------------------------------------------- small holes

def _fill_small_holes(part: Part, labels: np.ndarray, boundary: _Boundary | None,
                      width_mm: float, max_edges: int = 16) -> tuple[Part, int]:
    """Close thin holes of 3 to `max_edges` open crack edges (never B-rep boundary edges).

    Why: OCCT's mesh of a closed solid can still leave such holes where two faces
    discretise their shared edge differently (measured: nist_ctc_02, a 0.4 um edge in one
    face against a single node in the other; bug32596, a 2.05 mm chord in one face against
    an 8-segment arc in the other, 0.05 mm apart at most). Weld refuses the merges (the
    nodes belong to one face) and zip finds the arc farther than the sewing tolerance from
    the chord. A hole qualifies when every loop vertex lies within `width_mm` of its
    longest edge's line: a sliver between two discretisations of one curve, which a fan
    closes without leaving the surface by more than the chord error already allowed
    (the caller measures the new triangles against the exact surface). Wider or longer
    loops stay open. The loop is triangulated by ear clipping in the plane of its vertex
    normals (`_ear_clip`); the new triangles take the face of the triangle across the
    longest edge and are oriented to agree with the neighbours (each open half-edge
    a -> b gets a partner b -> a). A loop that cannot be clipped (its chain crosses its
    longest edge) is closed by re-fanning that edge's triangle over the chain, where no
    child flips; else it stays open. Returns (part, net triangles added).

    Why not zip_cracks at the fill width: it would also pull a vertex across a genuine
    hole of that width onto the opposite edge, folding the surface; here only closed
    loops qualify.""" 
    tri, side, a, b = _crack_half_edges(part.positions, part.triangles, labels, boundary)
    if len(tri) < 3:
        return part, 0
    la, lb = labels[a], labels[b]
    # A loop is followed head to tail; a label starting two open half-edges is ambiguous.
    starts, counts = np.unique(la, return_counts=True)
    by_start = {int(la[i]): int(i) for i in np.flatnonzero(np.isin(la, starts[counts == 1]))}
    used = np.zeros(len(tri), dtype=bool)
    new_tris, new_faces = [], []
    dropped: dict[int, bool] = {}  # triangles replaced by a fan over a crossing chain
    P, N = part.positions, np.asarray(part.normals, dtype=np.float64)
    for i0 in range(len(tri)):
        if used[i0] or int(la[i0]) not in by_start:
            continue
        loop = [i0]
        while len(loop) <= max_edges:
            nxt = by_start.get(int(lb[loop[-1]]))
            if nxt is None or nxt == i0 or used[nxt]:
                break
            loop.append(nxt)
        if by_start.get(int(lb[loop[-1]])) != i0 or not 3 <= len(loop) <= max_edges:
            continue
        verts = [int(a[i]) for i in loop]  # verts[j] -> verts[j + 1] is open half-edge loop[j]
        if len({int(labels[v]) for v in verts}) != len(verts):
            continue
        lengths = np.linalg.norm(P[b[loop]] - P[a[loop]], axis=1)
        k = int(np.argmax(lengths))
        pa = P[verts[k]]
        d = (P[verts[(k + 1) % len(verts)]] - pa) / max(float(lengths[k]), 1e-300)
        q = P[verts] - pa
        if float(np.linalg.norm(q - np.outer(q @ d, d), axis=1).max()) > width_mm:
            continue
        fill = _ear_clip(P, N, verts[::-1])  # the fill runs against the open half-edges
        if fill is not None:
            new_tris.append(fill)
            new_faces.extend([int(part.triangle_face[tri[loop[k]]])] * len(fill))
            used[loop] = True
            continue
        # A sliver whose chain crosses its chord (an S between two polylines of one
        # curve) has no fill that keeps to one side: give the chord's triangle the chain
        # instead, a fan from its third corner over the chain's vertices, which closes
        # the hole with no new vertex (as zip_cracks would, farther than it reaches).
        t = int(tri[loop[k]])
        vc = int(part.triangles[t, (int(side[loop[k]]) + 2) % 3])
        n = len(verts)
        # The chord runs verts[k] -> verts[k + 1]; the chain back from verts[k] reaches
        # verts[k + 1] last: its reversed half-edges replace the chord in the triangle.
        seq = [verts[(k - i) % n] for i in range(n)]
        if vc in seq:
            continue
        cand = np.array([(seq[i], seq[i + 1], vc) for i in range(len(seq) - 1)], dtype=np.int64)
        g0 = np.cross(P[part.triangles[t, 1]] - P[part.triangles[t, 0]], P[part.triangles[t, 2]] - P[part.triangles[t, 0]])
        g = np.cross(P[cand[:, 1]] - P[cand[:, 0]], P[cand[:, 2]] - P[cand[:, 0]])
        if np.any(g @ g0 <= 0) or dropped.get(t):
            continue
        dropped[t] = True
        new_tris.append(cand)
        new_faces.extend([int(part.triangle_face[t])] * len(cand))
        used[loop] = True
    if not new_tris:
        return part, 0
    added = np.concatenate(new_tris).astype(part.triangles.dtype)
    keep = np.ones(len(part.triangles), dtype=bool)
    keep[list(dropped)] = False
    out = _replace(part, triangles=np.concatenate([part.triangles[keep], added]),
                   triangle_face=np.concatenate([part.triangle_face[keep],
                                                 np.array(new_faces, dtype=part.triangle_face.dtype)]))
    return out, len(added) - len(dropped)


def _ear_clip(P: np.ndarray, N: np.ndarray, ring: list[int]) -> np.ndarray | None:
    """Triangulate the small polygon `ring` (vertex indices, counter-clockwise seen from
    the side its vertex normals N point to) by ear clipping in the plane normal to their
    sum. Returns (len(ring) - 2, 3) triangles, or None where the ring winds the other way
    or no ear can be cut (self-overlapping in projection). Why by hand: the holes are
    3 to 16 vertices, and neither trimesh nor pymeshlab fills one given loop without
    rebuilding the whole mesh."""
    n = N[ring].sum(axis=0)
    if not np.linalg.norm(n) > 0:
        return None
    n = n / np.linalg.norm(n)
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    q = P[ring] - P[ring].mean(axis=0)
    xy = np.column_stack([q @ u, q @ v])
    x, y = xy[:, 0], xy[:, 1]
    if 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)) <= 0:
        return None

    def cross(o, a, b):
        return (xy[a, 0] - xy[o, 0]) * (xy[b, 1] - xy[o, 1]) - (xy[a, 1] - xy[o, 1]) * (xy[b, 0] - xy[o, 0])

    idx = list(range(len(ring)))
    out = []
    while len(idx) > 3:
        for j in range(len(idx)):
            i0, i1, i2 = idx[j - 1], idx[j], idx[(j + 1) % len(idx)]
            if cross(i0, i1, i2) <= 0:
                continue
            if any(cross(i0, i1, k) >= 0 and cross(i1, i2, k) >= 0 and cross(i2, i0, k) >= 0
                   for k in idx if k not in (i0, i1, i2)):
                continue
            out.append((i0, i1, i2))
            del idx[j]
            break
        else:
            return None
    if cross(*idx) <= 0:
        return None
    out.append(tuple(idx))
    return np.array([[ring[i] for i in t] for t in out], dtype=np.int64)


def _boundary_length(part: Part, labels: np.ndarray, boundary: _Boundary) -> float:
    if len(part.triangles) == 0 or len(boundary.points) == 0:
        return 0.0
    tri, side = _open_half_edges(labels, part.triangles)
    a = part.triangles[tri, side]
    b = part.triangles[tri, (side + 1) % 3]
    on = boundary.edges(part.positions, a, b)
    return float(np.linalg.norm(part.positions[b[on]] - part.positions[a[on]], axis=1).sum())


def heal_mesh(part: Part, *, tolerance_mm: float, crease_deg: float = 30.0,
              boundary_points: np.ndarray | None = None, boundary_distance_mm: float | None = None,
              keep_uv_seams: bool = False, fill_width_mm: float | None = None) -> tuple[Part, WeldReport]:
    """The mesh-level healing stage: `remove_degenerate`, `zip_cracks`, `weld`,
    `remove_degenerate`, then closing thin holes of at most 16 crack edges whose vertices
    lie within `fill_width_mm` (default the tolerance; the batch passes the chord
    tolerance when larger) of the hole's longest edge, with one report against the input.

    `boundary_points` are samples of the sewn B-rep's free edges, at most about half the
    tolerance apart (`prep.kernel.sew.free_edge_points(shape, tolerance_mm / 2)`). An open mesh
    edge along them (both ends within `boundary_distance_mm`, default the tolerance, the
    midpoint within that plus the chord sag) is the true boundary: it is never closed, and
    a vertex only on such edges never moves, so only what the B-rep says is shared gets
    closed. A crack ending on the boundary (two patches' corners there) still closes: its
    end vertices are on a crack edge too. The report then also splits the remaining open
    length into boundary and crack. Without them every open edge is a crack candidate;
    pass None too when sewing was skipped for a bound (`SewResult.bound_hit`), or every
    patch edge of the unsewn shape counts as true boundary and nothing closes.

    Measured (2-core development machine, shared): the sample rim meshed at 0.01 mm
    (222k triangles, 137k vertices, closed) heals in 0.5-0.7 s (0.9 s before the stages
    shared one labelling); the wheel assembly's body at 0.05 mm (362k triangles) in 0.67 s.
    """
    t0 = time.perf_counter()
    labels = _labels(part)
    before = label_stats(part.positions, part.triangles, labels)
    boundary = _make_boundary(boundary_points, boundary_distance_mm, tolerance_mm, part.positions)
    p1, deg1 = remove_degenerate(part, labels=labels)
    p2, tjunctions, labels2, dev = _zip_cracks(p1, tolerance_mm, None, boundary, labels)
    p3, labels3, c = _weld(p2, tolerance_mm, crease_deg, keep_uv_seams, None, boundary, labels2, dev)
    p4, deg2 = remove_degenerate(p3, labels=labels3)
    width = tolerance_mm if fill_width_mm is None else max(float(fill_width_mm), tolerance_mm)
    p4, filled = _fill_small_holes(p4, labels3, boundary, width)
    after = label_stats(p4.positions, p4.triangles, labels3)
    report = WeldReport(
        open_edges_before=before.open_edges, open_length_before_mm=before.open_length_mm,
        open_edges_after=after.open_edges, open_length_after_mm=after.open_length_mm,
        non_manifold_before=before.non_manifold_edges, non_manifold_after=after.non_manifold_edges,
        tjunctions_fixed=tjunctions, degenerate_removed=deg1 + deg2, holes_filled=filled,
        vertices_before=len(part.positions), vertices_after=len(p4.positions),
        boundary_length_after_mm=None if boundary is None else _boundary_length(p4, labels3, boundary),
        seconds=time.perf_counter() - t0, **c)
    return p4, report
