"""Compiled passes over one face's triangle mesh, for large meshes: its unique edges
(`prep.mesh.subdivide.unique_edges`) and its Delaunay ties flipped canonically
(`prep.mesh.canonical.canonical_diagonals`), in C (`prep/mesh/_edges.c`, built by the
package's install).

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
`AVAILABLE` is False where the extension was not built: the callers keep their numpy paths.
"""

from __future__ import annotations

import numpy as np

try:
    from prep.mesh import _edges
except ImportError:  # not built: the numpy paths of the callers serve
    _edges = None

AVAILABLE = _edges is not None


def unique_edges_compiled(tris) -> tuple[np.ndarray, np.ndarray]:
    """(edges (k, 2) int64, inverse (3m,) int64) of triangles (m, 3) int64: see the module."""
    tris = np.ascontiguousarray(tris, dtype=np.int64).reshape(-1, 3)
    edges = np.empty((3 * len(tris), 2), dtype=np.int64)
    inverse = np.empty(3 * len(tris), dtype=np.int64)
    count = _edges.unique_edges(tris, edges, inverse)
    return edges[:count].copy(), inverse


def flip_ties_compiled(uv, tris, rank, q, passes, cocircular, length_tie) -> np.ndarray:
    """`prep.mesh.canonical.canonical_diagonals` in one compiled loop (see there for what
    and why): uv (n, 2) float64, tris (t, 3) int64 (changed in place and returned), rank
    (n,) int64, q (n, 3) float64 local positions. The in-circle determinant is expanded
    by cofactors here (numpy's goes through LU), so a pair within rounding of the
    COCIRCULAR bound may decide otherwise; both are functions of placement-free inputs.
    The independent set of each pass takes the candidates in order of (rank a, rank b),
    ties by position (a stable sort)."""
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
    if not (isinstance(tris, np.ndarray) and tris.dtype == np.int64 and tris.flags.c_contiguous
            and tris.flags.writeable):
        raise ValueError("flip_ties_compiled: tris must be a writeable C-contiguous int64 array")
    _edges.flip_ties(uv, tris, np.ascontiguousarray(rank, dtype=np.int64),
                     np.ascontiguousarray(q, dtype=np.float64).reshape(-1, 3), int(passes), float(cocircular),
                     float(length_tie))
    return tris
