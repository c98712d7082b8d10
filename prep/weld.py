"""Find coincident vertices and count the open and non-manifold edges of a part's mesh.

In:  positions (n, 3) float64 mm and triangles (m, 3) int64 (per-face vertices, as the
     tessellation stage writes them).
Out: a vertex label per position (coincident vertices share one) and edge statistics.
Units: mm.

Coincidence is found with a k-d tree (scipy's cKDTree), not by rounding to a grid: two
points 1e-9 mm apart on either side of a rounding boundary would round apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class EdgeStats:
    """open_edges: edges used by one triangle; open_length_mm: their total length;
    non_manifold_edges: edges used by three or more triangles."""

    open_edges: int
    open_length_mm: float
    non_manifold_edges: int


def merge_coincident(positions: np.ndarray, tol_mm: float) -> np.ndarray:
    """(n,) int64 labels: vertices closer than tol_mm (transitively) share a label;
    labels are 0..k-1 in order of first appearance."""
    n = len(positions)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(positions).query_pairs(tol_mm, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    # Renumber by first appearance so the labels do not depend on scipy's ordering.
    _, first = np.unique(comp, return_index=True)
    order = np.argsort(first)
    remap = np.empty(len(order), dtype=np.int64)
    remap[order] = np.arange(len(order))
    return remap[comp]


def edge_stats(positions: np.ndarray, triangles: np.ndarray, tol_mm: float) -> EdgeStats:
    """Open and non-manifold edges after merging vertices within tol_mm. Triangles that
    collapse under the merge are ignored."""
    if len(triangles) == 0:
        return EdgeStats(0, 0.0, 0)
    labels = merge_coincident(positions, tol_mm)
    t = labels[triangles]
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])
    t = t[keep]
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    n = int(e.max()) + 1 if len(e) else 1
    uniq, inverse, counts = np.unique(e[:, 0] * n + e[:, 1], return_inverse=True, return_counts=True)
    open_mask = counts == 1
    # Length of an open edge: take any original triangle edge that maps to it.
    orig = np.concatenate([triangles[keep][:, [0, 1]], triangles[keep][:, [1, 2]], triangles[keep][:, [2, 0]]])
    first = np.full(len(uniq), -1, dtype=np.int64)
    first[inverse[::-1]] = np.arange(len(inverse))[::-1]
    ends = orig[first[open_mask]]
    length = float(np.linalg.norm(positions[ends[:, 0]] - positions[ends[:, 1]], axis=1).sum())
    return EdgeStats(int(open_mask.sum()), length, int((counts > 2).sum()))
