"""The unique edges of a triangle mesh in one compiled pass: `prep.mesh.subdivide.unique_edges`
for large meshes.

In:  triangles (m, 3) int64 over vertices 0..n-1.
Out: edges (k, 2) int64, sorted (lo, hi) pairs in ascending order of lo * n + hi, and the
     inverse (3m,) int64: for half-edge 3i + j (vertex j to vertex j+1 of triangle i) the
     index of its edge. The same arrays as np.unique on the keys lo * n + hi gives.
Units: indices.

Why by hand: np.unique sorts all 3m keys (O(m log m)); bucketing the half-edges by their
lower vertex (a counting sort) leaves only each vertex's few higher neighbours to order,
O(m) in all.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def unique_edges_compiled(tris):
    """(edges (k, 2) int64, inverse (3m,) int64) of triangles (m, 3) int64: see the module."""
    m = tris.shape[0]
    h = 3 * m
    lo = np.empty(h, dtype=np.int64)
    hi = np.empty(h, dtype=np.int64)
    n = 0
    for i in range(m):
        for j in range(3):
            a, b = tris[i, j], tris[i, (j + 1) % 3]
            k = 3 * i + j
            if a < b:
                lo[k], hi[k] = a, b
            else:
                lo[k], hi[k] = b, a
            if hi[k] + 1 > n:
                n = hi[k] + 1
    start = np.zeros(n + 1, dtype=np.int64)
    for k in range(h):
        start[lo[k] + 1] += 1
    for v in range(n):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    bucket = np.empty(h, dtype=np.int64)  # half-edge indices, grouped by lower vertex
    for k in range(h):
        bucket[fill[lo[k]]] = k
        fill[lo[k]] += 1
    inverse = np.empty(h, dtype=np.int64)
    edges = np.empty((h, 2), dtype=np.int64)
    count = 0
    for v in range(n):
        a, b = start[v], start[v + 1]
        # Insertion sort of this vertex's half-edges by their higher vertex: a few each,
        # a pole's fan the most.
        for x in range(a + 1, b):
            key = bucket[x]
            y = x - 1
            while y >= a and hi[bucket[y]] > hi[key]:
                bucket[y + 1] = bucket[y]
                y -= 1
            bucket[y + 1] = key
        last = -1
        for x in range(a, b):
            k = bucket[x]
            if hi[k] != last:
                last = hi[k]
                edges[count, 0] = v
                edges[count, 1] = last
                count += 1
            inverse[k] = count - 1
    return edges[:count].copy(), inverse
