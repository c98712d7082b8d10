"""Close pairs of points and connected components, in numpy.

In:  points (n, d) float64 (d = 1 to 3, one unit: mm, or (u, v) parameters) and a distance
     r in that unit, or query points (k, d); or a node count and pairs (k, 2) int64.
Out: `close_pairs`: the pairs (k, 2) int64, i < j, of points within r of each other (the
     Euclidean distance <= r, as scipy's cKDTree.query_pairs gives them), sorted;
     `nearest` / `nearest_within`: each query's nearest point(s) and distances, as
     cKDTree.query gives them (index n where there is none within the bound);
     `components`: (n,) int64 labels, one per connected component, numbered in order of
     each component's first node (as scipy.sparse.csgraph.connected_components numbers
     them).

Why by hand: scipy's k-d tree and graph search did this, but importing scipy costs every
worker process 0.3 s (measured on the one-box `prep batch`: a fifth of the command), and
the vertex weld and the healing's re-measure that need them run on every part. The tree
is faster at every size (pairs of 5 k points: 11 ms against numpy's 16; 50 k: 0.11 s
against 0.16 s; 100 k: 0.12 s against 0.33 s), so numpy stands in only while scipy is not
loaded yet and the input is small (TREE_MIN_POINTS, BRUTE_MAX_PAIRS): a small part's
process then never imports it, and a process that has it loses nothing. Both ways give
the same arrays: the pairs sorted, the nearest point the lowest index of equally near ones.

The pairs come from hashed grids, not from rounding to one grid: two points 1e-9 mm apart
on either side of a cell boundary would fall apart in one grid. With cells of side
2w (w > r) shifted by 0 or w along each axis, any two points closer than w in every
coordinate share a cell of at least one of the 2^d grids; the cells' integer coordinates
are hashed to one int64 key, and a collision only adds candidates, which the distance
test removes.
"""

from __future__ import annotations

import sys

import numpy as np

# From this many points on, `close_pairs` and `nearest_within` use scipy's k-d tree
# (about 0.1 s of numpy's extra time per call there, against the import's 0.3 s once).
TREE_MIN_POINTS = 20_000
# Up to this many point-query pairs `nearest` measures every pair (3 ms; beyond it the
# tree: measured 5 s more healing over the trade-off sweep with 2^24, when open parts'
# boundary tests measured millions of pairs per call), in chunks of CHUNK_PAIRS.
BRUTE_MAX_PAIRS = 1 << 18
CHUNK_PAIRS = 1 << 16


def _tree(large: bool):
    """scipy's cKDTree where it is the one to use, else None (numpy): the input is `large`,
    or scipy is loaded already (its import paid)."""
    if not (large or "scipy.spatial" in sys.modules):
        return None
    from scipy.spatial import cKDTree

    return cKDTree

# Odd 64-bit multipliers for the cell hash (any odd constants that mix the bits).
_HASH = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)


def close_pairs(points: np.ndarray, r: float) -> np.ndarray:
    """(k, 2) int64 pairs i < j with |points[i] - points[j]| <= r, in ascending order of
    (i, j). `points` (n, d) with d <= 3; r >= 0 (r = 0: coincident points only)."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    p = p.reshape(len(p), -1)
    n, d = p.shape
    if d > 3:
        raise ValueError(f"close_pairs: {d}-dimensional points (3 at most)")
    finite = np.isfinite(p).all(axis=1)
    if not finite.all():  # no distance to a NaN or an infinity is <= r
        keep = np.flatnonzero(finite)
        sub = close_pairs(p[keep], r)
        return keep[sub]
    tree = _tree(n >= TREE_MIN_POINTS)
    if tree is not None:
        pairs = tree(p).query_pairs(r, output_type="ndarray").astype(np.int64).reshape(-1, 2)
        return pairs[np.argsort(pairs[:, 0] * n + pairs[:, 1])]
    lo = p.min(axis=0)
    q = p - lo
    extent = float(q.max(initial=0.0))
    # The cell side: 2w with w just above r, and at least 2^-52 of the extent, so that
    # the integer cell coordinates stay far inside int64 (q / side < 2^53).
    w = max(float(r) * (1.0 + 1e-9), extent * 2.0 ** -52, np.finfo(np.float64).tiny)
    side = 2.0 * w
    # Per axis, the cell coordinates in the unshifted and the shifted grid, and their
    # terms of the hash.
    cells = [[np.floor((q[:, k] + o) / side).astype(np.int64) for o in (0.0, w)] for k in range(d)]
    terms = [[c.view(np.uint64) * _HASH[k] for c in cells[k]] for k in range(d)]
    r2 = float(r) * float(r)
    found = []
    for grid in range(1 << d):
        pick = [grid >> k & 1 for k in range(d)]
        key = terms[0][pick[0]].copy()
        for k in range(1, d):
            key += terms[k][pick[k]]  # wraps: a hash
        i, j = _same_key_pairs(key.view(np.int64))
        near = ((p[i] - p[j]) ** 2).sum(axis=1) <= r2
        i, j = i[near], j[near]
        if grid:
            # Each pair once: from the first grid in which the two share a cell.
            same = [[cells[k][s][i] == cells[k][s][j] for s in (0, 1)] for k in range(d)]
            first = np.ones(len(i), dtype=bool)
            for earlier in range(grid):
                shared = same[0][earlier & 1].copy()
                for k in range(1, d):
                    shared &= same[k][earlier >> k & 1]
                first &= ~shared
            i, j = i[first], j[first]
        found.append((i, j))
    i = np.concatenate([f[0] for f in found])
    j = np.concatenate([f[1] for f in found])
    order = np.argsort(i * n + j)
    return np.stack([i[order], j[order]], axis=1)


def _same_key_pairs(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) int64 arrays: the pairs i < j of positions with equal keys."""
    order = np.argsort(key)  # the order within a group does not matter: the pairs are sorted after
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    sizes = np.diff(np.r_[starts, len(ks)])
    multi = sizes > 1
    starts, sizes = starts[multi], sizes[multi]
    if len(starts) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    # Every (a, b) of each group's size x size square, then a < b.
    sq = sizes * sizes
    group = np.repeat(np.arange(len(sizes)), sq)
    local = np.arange(int(sq.sum())) - np.repeat(np.cumsum(sq) - sq, sq)
    a, b = local // sizes[group], local % sizes[group]
    upper = a < b
    ia = order[starts[group[upper]] + a[upper]]
    ib = order[starts[group[upper]] + b[upper]]
    return np.minimum(ia, ib), np.maximum(ia, ib)


def nearest(points: np.ndarray, queries: np.ndarray, upper: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Each query's nearest point: (distance (k,), index (k,) int64), or (inf, n) where none
    lies within `upper` (strictly nearer than it, as cKDTree.query's distance_upper_bound).
    Of points at the same distance the one of the lowest index."""
    return NearestPoints(points).query(queries, upper)


class NearestPoints:
    """`nearest` over one point set (n, d) for many calls: a k-d tree, where a call takes
    one, is built at the first such call and kept."""

    def __init__(self, points: np.ndarray):
        points = np.asarray(points, dtype=np.float64)
        self.points = points.reshape(len(points), -1) if len(points) else points.reshape(0, 3)
        self._tree = None

    def query(self, queries: np.ndarray, upper: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """`nearest(self.points, queries, upper)`."""
        points = self.points
        queries = np.asarray(queries, dtype=np.float64)
        n, k = len(points), len(queries)
        if n == 0 or k == 0:
            return np.full(k, np.inf), np.full(k, n, dtype=np.int64)
        queries = queries.reshape(k, -1)
        tree = self._tree
        if tree is None:
            kind = _tree(n * k > BRUTE_MAX_PAIRS)
            tree = self._tree = kind(points) if kind is not None else None
        if tree is not None:
            # The few nearest, so that of equally near points the lowest index is taken
            # (the tree's own order among them is its traversal's), as below.
            m = min(4, n)
            d, i = tree.query(queries, k=m, distance_upper_bound=upper)
            d, i = d.reshape(k, m), i.reshape(k, m)
            tie = d == d[:, :1]
            best = np.where(tie, i, n + 1).min(axis=1)
            best[~np.isfinite(d[:, 0])] = n
            return d[:, 0].copy(), best.astype(np.int64)
        step = max(1, CHUNK_PAIRS // n)
        d = np.empty(k)
        idx = np.empty(k, dtype=np.int64)
        for s in range(0, k, step):
            d2 = ((queries[s:s + step, None, :] - points[None]) ** 2).sum(axis=2)
            j = d2.argmin(axis=1)
            idx[s:s + step] = j
            d[s:s + step] = np.sqrt(d2[np.arange(len(j)), j])
        far = ~(d < upper)
        d[far], idx[far] = np.inf, n
        return d, idx


def nearest_within(points: np.ndarray, queries: np.ndarray, r: float, k: int) -> np.ndarray:
    """(q, k) int64: each query's k nearest points within r (distance <= r), nearest first
    (ties by index), padded with n, as cKDTree.query(queries, k, distance_upper_bound)
    gives them."""
    points = np.asarray(points, dtype=np.float64).reshape(len(points), -1)
    queries = np.asarray(queries, dtype=np.float64).reshape(len(queries), -1)
    n, q = len(points), len(queries)
    tree = _tree(n + q >= TREE_MIN_POINTS)
    if tree is not None:
        # All within r (not just the tree's k nearest, whose order among equally near
        # ones is its own), then ordered as below.
        found = tree(points).query_ball_point(queries, r, return_sorted=False)
        counts = np.fromiter((len(f) for f in found), dtype=np.int64, count=q)
        a = np.repeat(np.arange(q), counts)
        b = np.fromiter((j for f in found for j in f), dtype=np.int64, count=int(counts.sum()))
    else:
        pairs = close_pairs(np.concatenate([points, queries]), r)
        cross = (pairs[:, 0] < n) & (pairs[:, 1] >= n)
        b, a = pairs[cross, 0], pairs[cross, 1] - n
    out = np.full((q, k), n, dtype=np.int64)
    d2 = ((points[b] - queries[a]) ** 2).sum(axis=1)
    order = np.lexsort((b, d2, a))
    a, b = a[order], b[order]
    first = np.searchsorted(a, a)            # each query's first row
    rank = np.arange(len(a)) - first
    keep = rank < k
    out[a[keep], rank[keep]] = b[keep]
    return out


def components(n: int, pairs: np.ndarray) -> np.ndarray:
    """(n,) int64 component labels of the undirected graph on n nodes with edges `pairs`
    (k, 2), numbered 0, 1, ... in order of each component's smallest node."""
    labels = np.arange(n, dtype=np.int64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    a, b = pairs[:, 0], pairs[:, 1]
    # Hook each root to the smallest root it meets, then jump every node to its root:
    # parents only ever point to smaller nodes, so the forest has no cycle, and a root is
    # its component's smallest node.
    while len(a):
        la, lb = labels[a], labels[b]
        apart = la != lb
        if not apart.any():
            break
        a, b, la, lb = a[apart], b[apart], la[apart], lb[apart]
        np.minimum.at(labels, np.maximum(la, lb), np.minimum(la, lb))
        while True:
            up = labels[labels]
            if np.array_equal(up, labels):
                break
            labels = up
    return np.unique(labels, return_inverse=True)[1].astype(np.int64)
