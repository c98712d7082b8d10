"""Conforming edge splits of one face's triangle mesh, in the face's (u, v) domain.

In:  one face's mesh as arrays (positions (n, 3) float64 mm, normals (n, 3), uv (n, 2),
     triangles (m, 3) int64) and a mask of which unique edges to split.
Out: the same arrays with a vertex inserted on every marked edge and each touched triangle
     replaced by 2, 3 or 4 children, keeping its winding.
Units: as given (mm).

Why by hand: OCCT cannot refine part of a face, and trimesh/pymeshlab subdivision works in
3D without the exact surface (new points would stay on the flat triangles, the very chord
error being removed) and without knowing which edges lie on B-rep boundaries. Splitting by
edge, not by triangle, keeps the mesh conforming: both triangles of an edge see the same
mark, so no T-junction appears.
"""

from __future__ import annotations

import numpy as np

from prep.mesh import edge_kernel

# Rotation that brings a triangle's marked edges to canonical places, by mark mask
# (bit k = edge k, edge 0 = (v0, v1), edge 1 = (v1, v2), edge 2 = (v2, v0)).
_ROTATION = np.array([0, 0, 1, 0, 2, 2, 1, 0])


# From this many triangles on, the edges come from a compiled bucket pass
# (`prep.mesh.edge_kernel`), where it was built: np.unique sorts 3m keys (0.9 s of a 7 s
# conversion, wrenchnut.stp at 0.01 mm, 373 calls), and on small meshes its call overhead
# is what costs: compiled / numpy measured 9.5 / 92 us at 72 triangles, 50 / 294 at 882,
# 102 / 532 at 2,048, the same edges. So every size takes it (the optimize stage calls this
# on thousands of small faces: 6.5 s to 5.5 s over the 14 trade-off files at 1 and 0.1 mm).
COMPILED_MIN_TRIANGLES = 0


def unique_edges(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges of a triangle mesh.

    Returns (edges (k, 2) int64, sorted pairs; tri_edge (m, 3) int64, the index of edge j of
    triangle i, edge j running from vertex j to vertex j+1).
    """
    if len(tris) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros((0, 3), dtype=np.int64)
    if len(tris) >= COMPILED_MIN_TRIANGLES and edge_kernel.AVAILABLE:
        edges, inverse = edge_kernel.unique_edges_compiled(np.ascontiguousarray(tris, dtype=np.int64))
        return edges, inverse.reshape(-1, 3)
    e = np.stack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]], axis=1).reshape(-1, 2)
    lo, hi = e.min(axis=1).astype(np.int64), e.max(axis=1).astype(np.int64)
    # One int64 key per edge: np.unique on a 1-D key is far faster than with axis=0.
    n = int(hi.max()) + 1
    keys, inverse = np.unique(lo * n + hi, return_inverse=True)
    edges = np.stack([keys // n, keys % n], axis=1)
    return edges, inverse.reshape(-1, 3)


def boundary_edges(tri_edge: np.ndarray, n_edges: int) -> np.ndarray:
    """(k,) bool: edges used by exactly one triangle of the face (B-rep edges, seams)."""
    return np.bincount(tri_edge.ravel(), minlength=n_edges) == 1


def split_edges(tris: np.ndarray, tri_edge: np.ndarray, marked: np.ndarray,
                first_new: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split every marked edge at a new vertex.

    Args:
        tris: (m, 3) int64 triangles.
        tri_edge: (m, 3) int64 from `unique_edges`.
        marked: (k,) bool over the unique edges.
        first_new: index the first new vertex gets; new vertices follow in edge order.

    Returns:
        (new_tris (m', 3) int64, split (s,) int64 indices of the split edges, whose new
        vertices are first_new + arange(s), kept (m,) bool: triangles left untouched, which
        come first in new_tris in their original order).
    """
    split = np.nonzero(marked)[0]
    new_id = np.full(len(marked), -1, dtype=np.int64)
    new_id[split] = first_new + np.arange(len(split))
    m = marked[tri_edge]
    mask = m[:, 0] * 1 + m[:, 1] * 2 + m[:, 2] * 4
    kept = mask == 0
    out = [tris[kept]]
    for value in range(1, 8):
        sel = np.nonzero(mask == value)[0]
        if len(sel) == 0:
            continue
        r = _ROTATION[value]
        idx = (np.arange(3) + r) % 3
        t = tris[sel][:, idx]
        mid = new_id[tri_edge[sel][:, idx]]
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        m0, m1, m2 = mid[:, 0], mid[:, 1], mid[:, 2]
        count = bin(value).count("1")
        if count == 1:
            kids = [(a, m0, c), (m0, b, c)]
        elif count == 2:
            kids = [(m0, b, m1), (a, m0, m1), (a, m1, c)]
        else:
            kids = [(a, m0, m2), (m0, b, m1), (m2, m1, c), (m0, m1, m2)]
        out.extend(np.stack(k, axis=1) for k in kids)
    return np.concatenate(out).astype(np.int64), split, kept
