"""Compiled passes over one face's triangle mesh, for large meshes: its unique edges
(`prep.mesh.subdivide.unique_edges`) and its Delaunay ties flipped canonically
(`prep.mesh.canonical.canonical_diagonals`).

In:  triangles (m, 3) int64 over vertices 0..n-1; for the flips also (u, v) (n, 2),
     ranks (n,) and local positions (n, 3) mm.
Out: edges (k, 2) int64, sorted (lo, hi) pairs in ascending order of lo * n + hi, and the
     inverse (3m,) int64: for half-edge 3i + j (vertex j to vertex j+1 of triangle i) the
     index of its edge, the same arrays as np.unique on the keys lo * n + hi gives; or the
     triangles with their ties flipped, as canonical_diagonals flips them.
Units: indices; mm.

Why by hand: np.unique sorts all 3m keys (O(m log m)); bucketing the half-edges by their
lower vertex (a counting sort) leaves only each vertex's few higher neighbours to order,
O(m) in all. The flips' numpy passes cost some 0.5 ms a face in array calls; here twins
are found the same way, by bucket (measured 8x faster, the same triangles on 427 faces).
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


@njit(cache=True, nogil=True)
def _sign(x):
    return (x > 0.0) - (x < 0.0)


@njit(cache=True, nogil=True)
def _uv_area(uv, x, y, z):
    u1 = uv[y, 0] - uv[x, 0]
    v1 = uv[y, 1] - uv[x, 1]
    u2 = uv[z, 0] - uv[x, 0]
    v2 = uv[z, 1] - uv[x, 1]
    return u1 * v2 - v1 * u2


@njit(cache=True, nogil=True)
def _find(tris, start, bucket, a, b):
    """The half-edge a -> b (its index 3i + j), or -1: a scan of a's few half-edges."""
    for x in range(start[a], start[a + 1]):
        e = bucket[x]
        if tris[e // 3, (e % 3 + 1) % 3] == b:
            return e
    return -1


@njit(cache=True, nogil=True)
def flip_ties_compiled(uv, tris, rank, q, passes, cocircular, length_tie):
    """`prep.mesh.canonical.canonical_diagonals` in one compiled loop (see there for what
    and why): uv (n, 2) float64, tris (t, 3) int64 (changed in place and returned), rank
    (n,) int64, q (n, 3) float64 local positions. The in-circle determinant is expanded
    by cofactors here (numpy's goes through LU), so a pair within rounding of the
    COCIRCULAR bound may decide otherwise; both are functions of placement-free inputs."""
    n = uv.shape[0]
    t = tris.shape[0]
    h = 3 * t
    start = np.zeros(n + 1, dtype=np.int64)
    bucket = np.empty(h, dtype=np.int64)
    for _ in range(passes):
        # Half-edges by their origin vertex (a counting sort), for the twin look-ups.
        start[:] = 0
        for e in range(h):
            start[tris[e // 3, e % 3] + 1] += 1
        for v in range(n):
            start[v + 1] += start[v]
        fill = start[:-1].copy()
        for e in range(h):
            a = tris[e // 3, e % 3]
            bucket[fill[a]] = e
            fill[a] += 1
        # Candidates: (half-edge, twin) of interior edges, half from the lower rank.
        cand_h = np.empty(h, dtype=np.int64)
        cand_t = np.empty(h, dtype=np.int64)
        m = 0
        for e in range(h):
            i, j = e // 3, e % 3
            a, b, c = tris[i, j], tris[i, (j + 1) % 3], tris[i, (j + 2) % 3]
            if not rank[a] < rank[b]:
                continue
            tw = _find(tris, start, bucket, b, a)
            if tw < 0:
                continue
            d = tris[tw // 3, (tw % 3 + 2) % 3]
            if c == d:
                continue
            lo, hi = min(rank[c], rank[d]), max(rank[c], rank[d])
            l_ab = 0.0
            l_cd = 0.0
            for x in range(3):
                l_ab += (q[a, x] - q[b, x]) ** 2
                l_cd += (q[c, x] - q[d, x]) ** 2
            shorter = l_cd < l_ab * (1 - length_tie)
            longer = l_cd > l_ab * (1 + length_tie)
            if not (shorter or (not longer and (lo < rank[a] or (lo == rank[a] and hi < rank[b])))):
                continue
            # Cocircular in (u, v), relative to the pair's size.
            ax, ay = uv[a, 0] - uv[d, 0], uv[a, 1] - uv[d, 1]
            bx, by = uv[b, 0] - uv[d, 0], uv[b, 1] - uv[d, 1]
            cx, cy = uv[c, 0] - uv[d, 0], uv[c, 1] - uv[d, 1]
            a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
            det = ax * (by * c2 - b2 * cy) - ay * (bx * c2 - b2 * cx) + a2 * (bx * cy - by * cx)
            size = max(a2, b2, c2)
            if not abs(det) <= cocircular * size * size:
                continue
            if _find(tris, start, bucket, c, d) >= 0 or _find(tris, start, bucket, d, c) >= 0:
                continue
            s0 = _sign(_uv_area(uv, a, b, c))
            if s0 == 0 or _sign(_uv_area(uv, a, d, c)) != s0 or _sign(_uv_area(uv, d, b, c)) != s0 \
                    or _sign(_uv_area(uv, b, a, d)) != s0:
                continue
            cand_h[m] = e
            cand_t[m] = tw
            m += 1
        if m == 0:
            break
        # An independent set: per triangle, only its candidate of lowest (rank a, rank b).
        ra = np.empty(m, dtype=np.int64)
        rb = np.empty(m, dtype=np.int64)
        for s in range(m):
            e = cand_h[s]
            ra[s] = rank[tris[e // 3, e % 3]]
            rb[s] = rank[tris[e // 3, (e % 3 + 1) % 3]]
        order = np.argsort(ra * (n + 1) + rb, kind="mergesort")
        prio = np.empty(m, dtype=np.int64)
        for s in range(m):
            prio[order[s]] = s
        best = np.full(t, m, dtype=np.int64)
        for s in range(m):
            t1, t2 = cand_h[s] // 3, cand_t[s] // 3
            best[t1] = min(best[t1], prio[s])
            best[t2] = min(best[t2], prio[s])
        flips = np.empty((m, 6), dtype=np.int64)
        f = 0
        for s in range(m):
            e, tw = cand_h[s], cand_t[s]
            t1, t2 = e // 3, tw // 3
            if best[t1] != prio[s] or best[t2] != prio[s]:
                continue
            a, b, c = tris[t1, e % 3], tris[t1, (e % 3 + 1) % 3], tris[t1, (e % 3 + 2) % 3]
            d = tris[t2, (tw % 3 + 2) % 3]
            flips[f, 0], flips[f, 1], flips[f, 2] = t1, t2, a
            flips[f, 3], flips[f, 4], flips[f, 5] = b, c, d
            f += 1
        for s in range(f):
            t1, t2, a, b, c, d = flips[s, 0], flips[s, 1], flips[s, 2], flips[s, 3], flips[s, 4], flips[s, 5]
            tris[t1, 0], tris[t1, 1], tris[t1, 2] = a, d, c
            tris[t2, 0], tris[t2, 1], tris[t2, 2] = d, b, c
    return tris
