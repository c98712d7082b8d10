"""Instancing found after the fact: parts that are one shape under a rigid motion.

In:  a sequence of `prep.mesh.part.Part` (each mesh in its own frame, mm) and per part its
     chord tolerance (mm), the largest distance a replacement may move its surface.
Out: `Match`es, sorted by member: member part j is prototype part i placed by a (4, 4)
     rigid matrix (p_member_frame = matrix @ p_prototype_frame; orthonormal, det +1, or -1
     where mirroring is allowed and needed), with the measured two-sided Hausdorff distance
     between the placed prototype mesh and the member mesh.
Units: mm throughout.

CAD exports often write every screw of an assembly as its own solid, its geometry already
moved into place, so the file carries no instancing. Three stages, cheapest first:
  1. invariants of each surface (area, enclosed volume where closed, the principal moments
     of the area-weighted surface inertia, extents in the principal frame, the farthest
     point from the centroid), compared all against all as arrays, with a slack that grows
     with the chord tolerance relative to the part's size: independently meshed copies
     differ, by triangle count too, so nothing here is compared exactly;
  2. alignment: the principal axes give candidate rotations (the four sign choices, eight
     with mirroring); where two or three moments are equal (a bolt, a gear, a cube), the
     axes are undetermined and rotations about the free axis (or all of SO(3)) are sampled
     instead; the best candidates are refined by ICP against the member's surface;
  3. the check that decides: the symmetric Hausdorff distance, measured from vertices,
     triangle centroids and edge midpoints of each mesh to the other mesh's triangles
     (point to triangle, not point to vertex: exact closest points through a box
     hierarchy, compiled: `_closest.c`), must be within the smaller of the two tolerances,
     and every member triangle must have the colour and material of the prototype
     triangle nearest to it.
Measured (tests/test_instances.py, a hex bolt at 0.05 mm): copies BRepMesh meshed alike
match to round-off, others 0.002-0.016 mm apart. 50 moved copies of a 2.5 k-triangle bolt
(0.008 mm) match in 2.8-4.6 s on a shared two-core machine, ~40 % of it closest-point
queries, ~20 % building their trees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from prep.mesh.edges import edge_stats

try:
    from prep.scene import _closest
except ImportError:  # not built: no geometric instancing (find_matches finds none)
    _closest = None

AVAILABLE = _closest is not None

# Relative eigenvalue gap ((l[i+1] - l[i]) / l_max) below which two principal axes count as
# undetermined and the rotation between them is searched instead of read off the axes.
# Meshing moves the covariance by well under 1 % on parts seen so far; 5 % leaves axis
# errors of a few degrees in the non-degenerate branch, which ICP absorbs.
DEGENERATE_GAP = 0.05
ANGLE_SAMPLES = 48        # turns about a free axis: 7.5 degrees apart, well inside ICP's reach
SO3_SAMPLES = 1500        # rotations tried when all three moments are equal (~13 deg to the nearest)
SCORE_POINTS = 120        # prototype points that rank the candidate rotations
ICP_POINTS = 400          # prototype points that ICP refines with
ICP_ITERATIONS = 20
CANDIDATES_TRIED = 4      # candidates refined and checked exactly before giving up on a pair
COLOUR_CANDIDATES_TRIED = 24  # ... once one fitted in shape but not in colour
CANDIDATE_SEPARATION = math.radians(12.0)  # candidates closer than this count as one turn
_BATCH = 2048             # points per closest-point batch: bounds memory, lets a check stop early


@dataclass(frozen=True)
class Match:
    """One part found to be another placed rigidly.

    Attributes:
        prototype: index (into the parts given) of the part whose mesh is kept.
        member: index of the part it replaces (member != prototype).
        matrix: (4, 4) float64, mm: p_member_frame = matrix @ p_prototype_frame; rigid
            (orthonormal rotation block, det +1, or -1 when mirrored).
        distance_mm: measured two-sided Hausdorff distance between the placed prototype
            mesh and the member's mesh (vertices, centroids and edge midpoints of each to
            the other's triangles), mm.
        mirrored: the matrix has det -1.
    """

    prototype: int
    member: int
    matrix: np.ndarray
    distance_mm: float
    mirrored: bool


# --------------------------------------------------------------------------- closest points
# Exact closest points on a triangle mesh through a bounding-volume hierarchy, the queries in
# C (`prep/scene/_closest.c`, as prep.kernel.nurbs's are). Not trimesh.proximity.closest_point: the trimesh in
# .venv needs rtree for its candidate search (not installed) and loops in Python per query
# point. Not numpy over k-d tree candidates either (tried first): cylinder sides mesh into
# long slivers whose centroids lie far from most of their points, so exact candidate sets
# held tens of triangles per point and a check cost ~50 us a point; the tree's own
# branch-and-bound needs no such bound and costs ~1-2 us a point. Only the queries are
# compiled: the tree is built in numpy, a level at a time.

_LEAF = 2          # triangles (pieces) per leaf of the hierarchy: measured ~20 % faster than 4


def _build_tree(verts: np.ndarray):
    """Bounding-box hierarchy over triangles verts ((m, 3, 3) mm), built a level at a time
    in numpy (compiled with numba, it cost 7 s of compilation a process): every node of more than _LEAF triangles is
    split at its median centroid along its longest centroid extent. Returns per node box
    lo, hi ((N, 3) mm), first child (N,) (the second is first + 1; -1 for a leaf), start
    and count (N,) into `order`, and `order` (m,), the triangle permutation."""
    m = len(verts)
    cent = verts.mean(axis=1)
    order = np.arange(m)
    cap = 2 * m + 1
    child = np.full(cap, -1, np.int64)
    start = np.zeros(cap, np.int64)
    count = np.zeros(cap, np.int64)
    count[0], n_nodes = m, 1
    # The current level as a partition of `order` into segments (node, start, count);
    # leaves stay in it unsplit, so that the segments stay contiguous for reduceat.
    seg_node, seg_start, seg_count = np.zeros(1, np.int64), np.zeros(1, np.int64), np.array([m])
    levels = []
    while True:
        levels.append((seg_node, seg_start))
        c = cent[order]
        ext = np.maximum.reduceat(c, seg_start, axis=0) - np.minimum.reduceat(c, seg_start, axis=0)
        split = (seg_count > _LEAF) & (ext.max(axis=1) > 0.0)
        if not split.any():
            break
        seg = np.repeat(np.arange(len(seg_start)), seg_count)
        key = np.where(split[seg], c[np.arange(m), np.argmax(ext, axis=1)[seg]], 0.0)
        order = order[np.lexsort((key, seg))]     # sorted within each segment that splits
        # Each splitting segment becomes its two halves, new nodes numbered in order.
        k = np.flatnonzero(split)
        first = n_nodes + 2 * np.arange(len(k))
        child[seg_node[k]] = first
        half = seg_count[k] // 2
        start[first], count[first] = seg_start[k], half
        start[first + 1], count[first + 1] = seg_start[k] + half, seg_count[k] - half
        n_nodes += 2 * len(k)
        reps = np.where(split, 2, 1)
        pos = np.cumsum(reps) - reps                  # where each old segment's output starts
        seg_node = np.repeat(seg_node, reps)
        seg_node[pos[k]], seg_node[pos[k] + 1] = first, first + 1
        seg_start, seg_count = start[seg_node], count[seg_node]
    # Boxes over the final order: a node's triangles are the same set at every level.
    lo, hi = np.empty((n_nodes, 3)), np.empty((n_nodes, 3))
    tri_lo, tri_hi = verts.min(axis=1)[order], verts.max(axis=1)[order]
    for nodes, starts in levels:
        lo[nodes] = np.minimum.reduceat(tri_lo, starts, axis=0)
        hi[nodes] = np.maximum.reduceat(tri_hi, starts, axis=0)
    return lo, hi, child[:n_nodes].copy(), start[:n_nodes].copy(), count[:n_nodes].copy(), order


class _Triangles:
    """A triangle set (positions (n, 3) mm, triangles (m, 3) int, m >= 1) prepared for
    exact closest-point queries.

    The hierarchy is built over pieces: a triangle much longer than the mesh's typical
    size (the slivers along a cylinder) is cut into strips across its length, since one
    long sliver's box, tilted, spans a cube that every query nearby must open. The
    closest point on a triangle is the closest over its pieces, so nothing is lost."""

    def __init__(self, positions: np.ndarray, triangles: np.ndarray):
        verts = np.ascontiguousarray(positions[triangles], dtype=np.float64)   # (m, 3, 3)
        self.verts = verts
        self.centroid = verts.mean(axis=1)
        normal = np.cross(verts[:, 1] - verts[:, 0], verts[:, 2] - verts[:, 0])
        length = np.linalg.norm(normal, axis=1)
        self.normal = normal / np.where(length > 0.0, length, 1.0)[:, None]   # (m, 3), unit or 0
        m = len(verts)
        # Strips from the corner opposite the shortest edge: n cuts parallel to that edge.
        edge = np.stack([np.linalg.norm(verts[:, (k + 2) % 3] - verts[:, (k + 1) % 3], axis=1)
                         for k in range(3)], axis=1)      # the edge opposite each corner
        apex = np.argmin(edge, axis=1)
        rows = np.arange(m)
        top, b, c = verts[rows, apex], verts[rows, (apex + 1) % 3], verts[rows, (apex + 2) % 3]
        ray = np.maximum(np.linalg.norm(b - top, axis=1), np.linalg.norm(c - top, axis=1))
        step = 2.0 * math.sqrt(0.5 * float(length.sum()) / m)
        while True:
            n = np.maximum(np.ceil(ray / max(step, 1e-300)).astype(np.int64), 1)
            if (2 * n - 1).sum() <= 2 * m or step <= 0.0:
                break
            step *= 1.25
        # Strip j of a triangle lies between fractions f0 = j / n and f1 = (j + 1) / n of the
        # way from the apex: two pieces (the first strip is one triangle).
        own = np.repeat(rows, n)
        j = np.arange(len(own)) - np.repeat(np.cumsum(n) - n, n)
        f0, f1 = (j / n[own])[:, None], ((j + 1) / n[own])[:, None]
        t, bb, cc = top[own], b[own] - top[own], c[own] - top[own]
        b0, c0, b1, c1 = t + f0 * bb, t + f0 * cc, t + f1 * bb, t + f1 * cc
        first = j == 0
        pieces = [np.stack([t[first], b1[first], c1[first]], axis=1)]
        rest = ~first
        pieces.append(np.stack([b0[rest], b1[rest], c1[rest]], axis=1))
        pieces.append(np.stack([b0[rest], c1[rest], c0[rest]], axis=1))
        self.pieces = np.ascontiguousarray(np.concatenate(pieces))
        self.piece_parent = np.concatenate([own[first], own[rest], own[rest]])
        # Whole triangles stay whole where they need no cut: exactly their own corners.
        whole = n[self.piece_parent] == 1
        self.pieces[whole] = verts[self.piece_parent[whole]]
        self.tree = _build_tree(self.pieces)

    def __len__(self) -> int:
        return len(self.verts)

    def closest(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact closest points to p ((k, 3) float64, mm): (distance (k,) mm, triangle (k,)
        int64, closest point (k, 3) mm)."""
        p = np.ascontiguousarray(p, dtype=np.float64).reshape(-1, 3)
        d, piece, foot = np.empty(len(p)), np.empty(len(p), dtype=np.int64), np.empty((len(p), 3))
        lo, hi, child, start, count, order = self.tree
        _closest.closest(p, self.pieces, lo, hi, child, start, count, order, d, piece, foot)
        return d, self.piece_parent[piece], foot


# --------------------------------------------------------------------------- per-part data


class _Shape:
    """What matching needs of one part, in its own frame (mm), built on first use."""

    def __init__(self, part, tolerance_mm: float):
        self.part = part
        self.tol = float(tolerance_mm)
        pos = np.asarray(part.positions, dtype=np.float64)
        tris = np.asarray(part.triangles, dtype=np.int64)
        a, b, c = pos[tris[:, 0]], pos[tris[:, 1]], pos[tris[:, 2]]
        area_t = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        self.area = float(area_t.sum())
        self.valid = self.area > 0.0
        if not self.valid:
            return
        self.centroid = (area_t[:, None] * (a + b + c)).sum(axis=0) / (3.0 * self.area)
        va, vb, vc = a - self.centroid, b - self.centroid, c - self.centroid
        s = va + vb + vc
        # Exact second moment of each triangle about the centroid: A/12 (sum v v^T + s s^T).
        second = np.einsum("t,tij->ij", area_t / 12.0,
                           np.einsum("ti,tj->tij", va, va) + np.einsum("ti,tj->tij", vb, vb)
                           + np.einsum("ti,tj->tij", vc, vc) + np.einsum("ti,tj->tij", s, s))
        lam, axes = np.linalg.eigh(second / self.area)
        self.moments = np.maximum(lam, 0.0)          # (3,) mm^2, ascending
        self.axes = axes                             # (3, 3) columns: principal axes
        used = np.unique(tris)
        local = (pos[used] - self.centroid) @ axes   # vertices in the principal frame
        self.reach = float(np.sqrt(np.einsum("ij,ij->i", local, local).max()))
        self.extent = np.abs(local).max(axis=0)      # (3,) mm, half-extents along the axes
        self.closed = edge_stats(pos, tris, max(1e-6, 1e-3 * self.tol)).open_edges == 0
        self.volume = abs(float(np.einsum("ij,ij->i", va, np.cross(vb, vc)).sum()) / 6.0)
        self._tris = None
        self._samples = None
        self._sample_tree = None
        self.appearance = _appearance(part)
        # Area per look: (colour keys, sorted) and their areas (mm^2), and the set of
        # (colour, material) keys where the part has materials.
        rgba, material = self.appearance
        keys = [tuple(k) for k in np.round(np.nan_to_num(rgba, nan=-1.0), 4).tolist()]
        looks = sorted(set(keys))
        where = {k: i for i, k in enumerate(looks)}
        self.looks = tuple(looks)
        self.look_area = np.bincount([where[k] for k in keys], weights=area_t, minlength=len(looks))
        self.look_materials = None if material is None else tuple(sorted(set(zip(keys, material.tolist()))))

    @property
    def tris(self) -> _Triangles:
        if self._tris is None:
            self._tris = _Triangles(np.asarray(self.part.positions, dtype=np.float64),
                                    np.asarray(self.part.triangles, dtype=np.int64))
        return self._tris

    @property
    def samples(self) -> np.ndarray:
        """(k, 3) float64 mm: triangle centroids (first, one per triangle, in order), used
        vertices, then unique edge midpoints."""
        if self._samples is None:
            pos = np.asarray(self.part.positions, dtype=np.float64)
            tris = np.asarray(self.part.triangles, dtype=np.int64)
            pairs = np.sort(tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
            key = np.unique(pairs[:, 0] * len(pos) + pairs[:, 1])
            edges = np.stack([key // len(pos), key % len(pos)], axis=1)
            used = np.unique(tris)
            self.n_near = len(tris) + len(used)
            self._samples = np.concatenate([self.tris.centroid, pos[used],
                                            0.5 * (pos[edges[:, 0]] + pos[edges[:, 1]])])
        return self._samples

    @property
    def sample_tree(self) -> cKDTree:
        """k-d tree of the triangle centroids and vertices (candidate ranking only)."""
        if self._sample_tree is None:
            self._sample_tree = cKDTree(self.samples[:self.n_near])
        return self._sample_tree

    def subsample(self, count: int) -> np.ndarray:
        """About `count` of the samples, evenly strided (deterministic), (k, 3) mm."""
        s = self.samples
        return s[:: max(1, len(s) // count)]


def _appearance(part) -> tuple[np.ndarray, np.ndarray | None]:
    """Per triangle: (m, 4) float32 linear RGBA as drawn (the face's colour, else the part's,
    NaN for none) and (m,) int material index or None."""
    face = np.asarray(part.triangle_face, dtype=np.int64)
    rgba = np.array(part.face_colors, dtype=np.float32)
    own = ~np.isnan(rgba).any(axis=1)
    part_color = (np.full(4, np.nan, np.float32) if part.color is None
                  else np.asarray(part.color, dtype=np.float32))
    rgba[~own] = part_color
    material = None if part.face_material is None else np.asarray(part.face_material)[face]
    return rgba[face], material


def _same_look(rgba_a: np.ndarray, rgba_b: np.ndarray) -> np.ndarray:
    """(k,) bool: colours equal (to float32 rounding of a linearised sRGB), NaN equal NaN."""
    nan_a, nan_b = np.isnan(rgba_a).any(axis=1), np.isnan(rgba_b).any(axis=1)
    close = np.abs(np.nan_to_num(rgba_a) - np.nan_to_num(rgba_b)).max(axis=1) <= 1e-4
    return np.where(nan_a | nan_b, nan_a & nan_b, close)


# --------------------------------------------------------------------------- stage 1: invariants


def _compatible(shapes: list[_Shape]) -> np.ndarray:
    """(n, n) bool: pairs whose invariants agree within a slack for independent meshing."""
    n = len(shapes)
    ok = np.array([s.valid for s in shapes])
    out = np.zeros((n, n), dtype=bool)
    if not ok.any():
        return out
    idx = np.flatnonzero(ok)
    sh = [shapes[i] for i in idx]
    tol = np.array([s.tol for s in sh])
    area = np.array([s.area for s in sh])
    reach = np.array([s.reach for s in sh])
    sigma = np.sqrt(np.array([s.moments for s in sh]))
    ext = np.sort(np.array([s.extent for s in sh]), axis=1)
    closed = np.array([s.closed for s in sh])
    volume = np.array([s.volume for s in sh])
    eps = np.maximum(tol[:, None], tol[None, :])          # the looser: this stage only prunes
    size = np.maximum(reach[:, None], reach[None, :])
    # Chords cut curved surfaces short by up to the tolerance: area and moments of two
    # meshings drift apart in proportion to tolerance over size (more where features are
    # thin: a wire of radius r loses ~eps / r of its area). Measured on the test bolt at
    # 0.05 mm, 896 against 19892 triangles: area 0.075 %, moments' root 0.0034 mm, reach
    # 0.0035 mm, volume 6.4 mm^3, some 30x inside these slacks. Too loose costs exact
    # checks of look-alikes; too tight loses instancing, never correctness.
    rel = 0.002 + 10.0 * eps / size
    amax = np.maximum(area[:, None], area[None, :])
    good = np.abs(area[:, None] - area[None, :]) <= rel * amax
    good &= np.abs(reach[:, None] - reach[None, :]) <= 2.0 * eps + rel * size
    smax = np.maximum(sigma[:, None, :], sigma[None, :, :]).max(axis=2)
    good &= (np.abs(sigma[:, None, :] - sigma[None, :, :]) <= (2.0 * eps + rel * smax)[:, :, None]).all(axis=2)
    # Half-extents along the axes, sorted: an undetermined axis may turn within its plane,
    # which moves an extent by up to the radius it sweeps, so these get the reach as slack
    # where the moments are close, and only the tolerance otherwise.
    gap = _min_gap(np.array([s.moments for s in sh]))
    loose = (gap[:, None] < 2 * DEGENERATE_GAP) | (gap[None, :] < 2 * DEGENERATE_GAP)
    ext_slack = np.where(loose, size, 2.0 * eps + rel * size)
    good &= (np.abs(ext[:, None, :] - ext[None, :, :]) <= ext_slack[:, :, None]).all(axis=2)
    shut = closed[:, None] & closed[None, :]
    dv = np.abs(volume[:, None] - volume[None, :])
    # Two closed meshes each within eps of one surface enclose volumes at most 2 eps A apart.
    good &= ~shut | (dv <= 2.0 * eps * amax + rel * np.maximum(volume[:, None], volume[None, :]))
    # Looks: the same colours (and materials, where both parts have them) over the same
    # areas, up to the boundary shifts of another meshing; a recoloured copy stops here.
    groups: dict = {}
    for k, s in enumerate(sh):
        groups.setdefault(s.looks, []).append(k)
    same_look = np.zeros_like(good)
    for members in groups.values():
        pair = np.ix_(members, members)
        areas = np.array([sh[k].look_area for k in members])          # (g, looks) mm^2
        big = np.maximum(areas[:, None, :], areas[None, :, :])
        # A look's area moves with the chords (rel) and with its boundary, by up to the
        # tolerance along a perimeter of about 4 sqrt(area).
        slack = rel[pair][:, :, None] * big + 4.0 * eps[pair][:, :, None] * np.sqrt(big)
        same_look[pair] = (np.abs(areas[:, None, :] - areas[None, :, :]) <= slack).all(axis=2)
    ids: dict = {}
    mat = np.array([-1 if s.look_materials is None else ids.setdefault(s.look_materials, len(ids)) for s in sh])
    both = (mat[:, None] >= 0) & (mat[None, :] >= 0)
    good &= same_look & (~both | (mat[:, None] == mat[None, :]))
    out[np.ix_(idx, idx)] = good
    return out


def _min_gap(moments: np.ndarray) -> np.ndarray:
    """(n,) smallest relative gap between successive principal moments ((n, 3) ascending)."""
    top = np.maximum(moments[:, 2], 1e-300)
    return np.minimum(moments[:, 1] - moments[:, 0], moments[:, 2] - moments[:, 1]) / top


# --------------------------------------------------------------------------- stage 2: alignment


def _inner_candidates(p: _Shape, q: _Shape) -> list[np.ndarray]:
    """Orthogonal (3, 3) maps from p's principal coordinates to q's: sign choices where the
    moments are distinct, sampled turns about the free axis where two agree, sampled
    rotations of SO(3) where all three do (both signs of determinant)."""
    top = max(p.moments[2], q.moments[2], 1e-300)
    gaps = [min(p.moments[i + 1] - p.moments[i], q.moments[i + 1] - q.moments[i]) / top for i in (0, 1)]
    low, high = gaps[0] < DEGENERATE_GAP, gaps[1] < DEGENERATE_GAP
    if low and high:
        rot = Rotation.random(SO3_SAMPLES, random_state=12345).as_matrix()
        return list(rot) + list(rot * np.array([1.0, 1.0, -1.0]))
    if not (low or high):
        return [np.diag([sx, sy, sz]) for sx in (1.0, -1.0) for sy in (1.0, -1.0) for sz in (1.0, -1.0)]
    i, j, u = (0, 1, 2) if low else (1, 2, 0)
    out = []
    for theta in np.arange(ANGLE_SAMPLES) * (2.0 * math.pi / ANGLE_SAMPLES):
        cs, sn = math.cos(theta), math.sin(theta)
        for flip in (1.0, -1.0):          # a reflection within the plane
            for su in (1.0, -1.0):        # the free axis reversed
                m = np.zeros((3, 3))
                m[i, i], m[i, j], m[j, i], m[j, j] = cs, -sn * flip, sn, cs * flip
                m[u, u] = su
                out.append(m)
    return out


def _kabsch(src: np.ndarray, dst: np.ndarray, det_sign: float) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares (R (3, 3), t (3,)) with dst ~ R src + t and det R = det_sign."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.ones(3)
    d[2] = det_sign * np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ (d[:, None] * u.T)
    return r, cd - r @ cs


def _angle(r: np.ndarray, others: np.ndarray) -> np.ndarray:
    """(k,) radians between rotation r ((3, 3)) and each of others ((k, 3, 3))."""
    cos = (np.einsum("ij,kij->k", r, others) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def _icp(src: np.ndarray, target: _Triangles, r: np.ndarray, t: np.ndarray, det_sign: float,
         settle_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Refine (R (3, 3), t (3,)) so that src ((k, 3) mm) lies on the target's surface.

    Two point-to-point steps (Kabsch to the closest points on the triangles) pull a coarse
    candidate in; then Gauss-Newton on the point-to-plane residuals, which unlike
    point-to-point does not crawl where the fit is a slide along the surface (a hex head
    turned a few degrees: point-to-point gains ~4 % a step there). Stops once a step moves
    no point by settle_mm."""
    for step in range(ICP_ITERATIONS):
        moved = src @ r.T + t
        _, tri, cp = target.closest(moved)
        if step < 2:
            r_new, t_new = _kabsch(src, cp, det_sign)
            shift = float(np.abs(src @ r_new.T + t_new - moved).max())
            r, t = r_new, t_new
        else:
            n = target.normal[tri]
            res = np.einsum("ij,ij->i", moved - cp, n)
            c = moved.mean(axis=0)
            jac = np.concatenate([np.cross(moved - c, n), n], axis=1)   # d res / d (turn, shift)
            h = jac.T @ jac
            # Damping: a turn about a round part's axis changes nothing and is left alone.
            h += (1e-9 * np.trace(h) + 1e-300) * np.eye(6)
            x = -np.linalg.solve(h, jac.T @ res)
            turn = Rotation.from_rotvec(x[:3]).as_matrix()
            r, t = turn @ r, turn @ (t - c) + c + x[3:]
            shift = float(np.linalg.norm(x[:3]) * np.sqrt(np.einsum("ij,ij->i", moved - c, moved - c).max())
                          + np.linalg.norm(x[3:]))
        if shift < settle_mm:
            break
    return r, t


# --------------------------------------------------------------------------- stage 3: the check


def _directed(points: np.ndarray, target: _Triangles, limit: float) -> tuple[float, np.ndarray | None]:
    """Largest distance (mm) from points ((k, 3) mm) to the target's triangles and the
    nearest triangle of each point ((k,) int); (a distance > limit, None) as soon as a
    batch has a point farther than limit."""
    worst = 0.0
    tri = np.empty(len(points), dtype=np.int64)
    for s in range(0, len(points), _BATCH):
        d, t, _ = target.closest(points[s:s + _BATCH])
        worst = max(worst, float(d.max(initial=0.0)))
        if worst > limit:
            return worst, None
        tri[s:s + _BATCH] = t
    return worst, tri


def _looks_same(p: _Shape, q: _Shape, nearest: np.ndarray, r: np.ndarray, t: np.ndarray, tol: float) -> bool:
    """Each q triangle takes the colour and material of the p triangle nearest its centroid
    (`nearest`, (m_q,) int). Where those differ, the triangle may sit at a boundary between
    two faces, which independent meshings draw up to a tolerance apart: it still passes
    when a p triangle of its own look lies within the tolerance."""
    p_rgba, p_mat = p.appearance
    q_rgba, q_mat = q.appearance
    same = _same_look(q_rgba, p_rgba[nearest])
    if p_mat is not None and q_mat is not None:
        same &= q_mat == p_mat[nearest]
    if same.all():
        return True
    bad = np.flatnonzero(~same)
    centroids = (q.tris.centroid[bad] - t) @ r      # into p's frame (r orthogonal)
    # Group the offending triangles by their own look and search only p triangles of it.
    keys = np.concatenate([np.nan_to_num(q_rgba[bad], nan=-1.0),
                           (q_mat[bad, None] if (q_mat is not None and p_mat is not None)
                            else np.zeros((len(bad), 1)))], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    for g in range(len(uniq)):
        rows = np.flatnonzero(inverse.ravel() == g)
        like = _same_look(p_rgba, np.repeat(q_rgba[bad[rows[:1]]], len(p_rgba), axis=0))
        if p_mat is not None and q_mat is not None:
            like &= p_mat == q_mat[bad[rows[0]]]
        if not like.any():
            return False
        sub = _Triangles(np.asarray(p.part.positions, dtype=np.float64),
                         np.asarray(p.part.triangles, dtype=np.int64)[like])
        if _directed(centroids[rows], sub, tol)[1] is None:
            return False
    return True


def _try(p: _Shape, q: _Shape, mirrored: bool) -> tuple[np.ndarray, float] | None:
    """(matrix (4, 4), Hausdorff mm) placing p onto q within tolerance, proper rotations only
    or mirrored ones only, or None."""
    tol = min(p.tol, q.tol)
    det_sign = -1.0 if mirrored else 1.0
    base = np.linalg.det(q.axes) * np.linalg.det(p.axes)
    inner = [m for m in _inner_candidates(p, q) if np.sign(np.linalg.det(m) * base) == det_sign]
    if not inner:
        return None
    rots = np.einsum("ij,cjk,lk->cil", q.axes, np.array(inner), p.axes)   # R = Eq M Ep^T
    shifts = q.centroid[None, :] - np.einsum("cij,j->ci", rots, p.centroid)
    # Rank the candidates by the mean distance of a few prototype points to the member's
    # samples: a cheap k-d query over all candidates at once.
    pts = p.subsample(SCORE_POINTS)
    moved = np.einsum("cij,kj->cki", rots, pts) + shifts[:, None, :]
    d, _ = q.sample_tree.query(moved.reshape(-1, 3))
    score = d.reshape(len(rots), -1).mean(axis=1)
    src = p.subsample(ICP_POINTS)
    tried: list[int] = []
    fits: list[np.ndarray] = []
    budget = CANDIDATES_TRIED
    for c in np.argsort(score, kind="stable"):
        if len(tried) >= budget:
            break
        # Neighbouring samples of one turn converge to one fit: try distinct turns only.
        if tried and _angle(rots[c], rots[tried]).min() < CANDIDATE_SEPARATION:
            continue
        tried.append(c)
        r, t = _icp(src, q.tris, rots[c], shifts[c], det_sign, settle_mm=1e-3 * tol)
        # Two starts that converged to one fit need one check.
        if fits and _angle(r, np.array(fits)).min() < math.radians(0.5):
            continue
        fits.append(r)
        if _directed(src @ r.T + t, q.tris, tol)[1] is None:   # a few points fail the check first
            continue
        there, _ = _directed(p.samples @ r.T + t, q.tris, tol)
        if there > tol:
            continue
        back, nearest = _directed((q.samples - t) @ r, p.tris, tol)   # q into p's frame
        if nearest is None:
            continue
        if not _looks_same(p, q, nearest[: len(q.tris)], r, t, tol):
            # The shape fits but the colours do not: a symmetric shape may fit in other
            # turns too (a hex head six ways), of which one may carry the colours over.
            budget = COLOUR_CANDIDATES_TRIED
            continue
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, t
        return m, max(there, back)
    return None


# --------------------------------------------------------------------------- entry point


def find_matches(parts, tolerances_mm, *, allow_mirror: bool = False, min_triangles: int = 1) -> list[Match]:
    """Parts that are another part placed rigidly, within tolerance.

    Args:
        parts: sequence of `Part`, each in its own frame, mm.
        tolerances_mm: per part, the largest distance (mm) a replacement may be from it (the
            part's chord tolerance); a pair is held to the smaller of its two.
        allow_mirror: also accept mirror images (det -1); a proper rotation is preferred
            wherever one fits.
        min_triangles: parts with fewer triangles are neither prototypes nor members.

    Returns:
        Matches sorted by member. Each member has one prototype, the lowest-index part that
        fits it and is not itself a member; no prototype is a member. Deterministic.
    """
    tolerances = np.asarray(tolerances_mm, dtype=np.float64).reshape(-1)
    if len(tolerances) != len(parts):
        raise ValueError(f"{len(parts)} parts but {len(tolerances)} tolerances")
    if (tolerances <= 0.0).any() or not np.isfinite(tolerances).all():
        raise ValueError("tolerances_mm must be finite and > 0")
    if not AVAILABLE:  # the C extension was not built: no exact check, so no match
        return []
    shapes = [_Shape(part, tol) if part.n_triangles >= max(1, min_triangles) else None
              for part, tol in zip(parts, tolerances)]
    active = [i for i, s in enumerate(shapes) if s is not None and s.valid]
    compat = _compatible([shapes[i] for i in active])
    prototypes: list[int] = []        # positions in `active`
    matches = []
    for jj, j in enumerate(active):
        found = None
        for mirrored in ((False, True) if allow_mirror else (False,)):
            for ii in prototypes:
                if not compat[ii, jj]:
                    continue
                i = active[ii]
                got = _try(shapes[i], shapes[j], mirrored)
                if got is not None:
                    found = Match(prototype=i, member=j, matrix=got[0], distance_mm=got[1], mirrored=mirrored)
                    break
            if found is not None:
                break
        if found is None:
            prototypes.append(jj)
        else:
            matches.append(found)
    return sorted(matches, key=lambda m: m.member)
