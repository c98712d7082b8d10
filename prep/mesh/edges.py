"""Coincident vertices and edge statistics of a triangle mesh.

In:  positions (n, 3) float64 mm and triangles (m, 3) int64.
Out: a vertex label per position (vertices within a distance share one, `merge_coincident`),
     the part's coincidence distance (`coincidence_eps`), and the open and non-manifold
     edges after merging (`edge_stats`: counts; `edge_segments`: where they are).
Units: mm.

Coincidence is found by distance (`prep.mesh.proximity`, or scipy's k-d tree for large
parts), not by rounding to a grid: two points 1e-9 mm apart on either side of a rounding
boundary would round apart. Used by the tessellation (conforming splits), by mesh healing
and by the reports.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prep.mesh.proximity import close_pairs, components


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
    return components(n, close_pairs(positions, tol_mm))  # numbered by first appearance


def edge_stats(positions: np.ndarray, triangles: np.ndarray, tol_mm: float) -> EdgeStats:
    """Open and non-manifold edges after merging vertices within tol_mm. Triangles that
    collapse under the merge are ignored."""
    if len(triangles) == 0:
        return EdgeStats(0, 0.0, 0)
    return label_stats(positions, triangles, merge_coincident(positions, tol_mm))


def coincidence_eps(positions: np.ndarray) -> float:
    """The distance below which two vertices of a part are one point, mm."""
    return 1e-9 * max(1.0, float(np.abs(positions).max(initial=0.0)))


def edge_keys(labels: np.ndarray, triangles: np.ndarray):
    """Per half-edge (3m, triangle-major, edge k from corner k to k+1): the undirected
    label key, whether it is collapsed (both ends one label), and its use count."""
    t = labels[triangles]
    a = t.reshape(-1)
    b = t[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    n = int(hi.max()) + 1 if len(hi) else 1
    key = lo * n + hi
    return key, lo == hi


def label_stats(positions: np.ndarray, triangles: np.ndarray, labels: np.ndarray) -> EdgeStats:
    """Open and non-manifold edges for labels already computed (`edge_stats` merges
    the vertices first and calls this)."""
    if len(triangles) == 0:
        return EdgeStats(0, 0.0, 0)
    t = labels[triangles]
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])
    tri = triangles[keep]
    if len(tri) == 0:
        return EdgeStats(0, 0.0, 0)
    key, _ = edge_keys(labels, tri)
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    open_ = counts == 1
    e = first[open_]
    a = tri.reshape(-1)[e]
    b = tri[:, [1, 2, 0]].reshape(-1)[e]
    length = float(np.linalg.norm(positions[a] - positions[b], axis=1).sum())
    return EdgeStats(int(open_.sum()), length, int((counts > 2).sum()))


def edge_segments(positions: np.ndarray, triangles: np.ndarray,
                  tol_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the open and the non-manifold edges are, after merging vertices within tol_mm:
    (open (k, 2) int64, non_manifold (j, 2) int64), each row the two vertices (indices into
    positions) of one edge's first half-edge in triangle order, rows in edge-key order.
    Triangles that collapse under the merge are ignored, so k and j are `edge_stats`'s
    counts for the same tol_mm."""
    none = np.zeros((0, 2), dtype=np.int64)
    if len(triangles) == 0:
        return none, none.copy()
    labels = merge_coincident(positions, tol_mm)
    t = labels[triangles]
    tri = np.asarray(triangles, dtype=np.int64)[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])]
    if len(tri) == 0:
        return none, none.copy()
    key, _ = edge_keys(labels, tri)
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    a = tri.reshape(-1)
    b = tri[:, [1, 2, 0]].reshape(-1)
    open_, non_manifold = first[counts == 1], first[counts > 2]
    return (np.column_stack([a[open_], b[open_]]).astype(np.int64),
            np.column_stack([a[non_manifold], b[non_manifold]]).astype(np.int64))
