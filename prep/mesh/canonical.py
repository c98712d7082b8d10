"""One face's mesh in a form that does not depend on where the part sits. BRepMesh numbers
the same nodes otherwise, breaks its Delaunay ties (four nodes on one circle in (u, v), as
on every cell of a cylinder's or a torus's regular grid) by rounding, and picks among a
pole's copies by rounding, so a part and its copy moved 4 m out get other triangles; the
refinement and the optimize stage, which decide by the triangles, would then make other
meshes of them (tests/test_tessellate.py's and tests/test_optimize.py's translation tests).

In:  one face's positions (n, 3) float64 mm, (u, v) (n, 2) float64, triangles (t, 3) int64.
Out: a canonical vertex order, canonical triangle rows, the pole copies and the ties chosen
     by 3D length and that order, and positions on a grid relative to the face's centre
     (float32, for meshoptimizer).
Units: mm.
"""

from __future__ import annotations

import math

import numpy as np

from prep.mesh import edge_kernel


def local_positions(p: np.ndarray) -> np.ndarray:
    """(n, 3) float32: positions relative to the face's centre on a power-of-two grid of
    about 2^-20 of its extent. float32 because meshoptimizer takes it; the grid so that a
    part moved far from the origin (whose float64 coordinates then differ in the last
    bits) simplifies the same (tests/test_tessellate.py's translation test)."""
    lo, hi = p.min(axis=0), p.max(axis=0)
    extent = float((hi - lo).max()) or 1.0
    step = 2.0 ** math.floor(math.log2(extent * 2.0 ** -20))
    centre = np.round((lo + hi) / 2 / step) * step
    return np.ascontiguousarray((np.round((p - centre) / step) * step).astype(np.float32))


def canonical_order(local: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(n,) the vertices sorted by their grid positions (`local_positions`), then by (u, v)
    (a seam's two copies of a node share the position): an order that does not depend on
    the order BRepMesh numbered them in, which differs between a part and its translated
    copy (the same nodes and triangles, numbered otherwise)."""
    uvr = np.round(uv, 9)
    return np.lexsort((uvr[:, 1], uvr[:, 0], local[:, 2], local[:, 1], local[:, 0]))


def canonical_tris(tris: np.ndarray) -> np.ndarray:
    """(t, 3) the triangles with their smallest index first (orientation kept), sorted
    row by row: meshoptimizer's result depends on the order of its index buffer."""
    r = np.argmin(tris, axis=1)
    cols = (r[:, None] + np.arange(3)[None, :]) % 3
    t = np.take_along_axis(tris, cols, axis=1)
    return t[np.lexsort((t[:, 2], t[:, 1], t[:, 0]))]


# Two triangles whose four corners lie on one circle in (u, v), to this fraction of their
# size to the fourth (the in-circle determinant's scale), are a tie for a Delaunay mesher:
# BRepMesh breaks it by rounding, so on a face's regular (u, v) grid (a torus, a cylinder)
# a part and its translated copy get other diagonals in a third of the cells.
COCIRCULAR = 1e-7

# Two diagonals whose squared 3D lengths differ by less than this fraction are a tie too:
# float32 grid positions (`local_positions`) hold about 1e-7 of the face's extent.
LENGTH_TIE = 1e-5


# From this many triangles on, the ties are flipped in one compiled loop
# (`prep.mesh.edge_kernel.flip_ties_compiled`), where it was built: the passes below cost
# some 0.5 ms a face in numpy calls, 8% of a conversion at 0.01 mm (body_panel, wrenchnut,
# 917_fusee and the rim: 1.14 s over 251 faces). Small faces too: with the
# loop from 256 triangles on, the optimize stage over the 14 trade-off files at 1 and 0.1 mm
# took 3.43 s, with it on every face 3.07 s (two runs each), the same triangles and
# deviations on every file.
COMPILED_MIN_TRIANGLES = 0


def canonical_diagonals(uv: np.ndarray, tris: np.ndarray, rank: np.ndarray, local: np.ndarray,
                        passes: int = 8) -> np.ndarray:
    """(t, 3) `tris` with the diagonal of every (u, v)-cocircular pair of triangles (a tie,
    COCIRCULAR) chosen by its 3D length (the shorter, by more than LENGTH_TIE), else by
    `rank` (the lower pair of ranks), where the other diagonal keeps both triangles' (u, v)
    orientation: the ties BRepMesh broke by rounding, broken the same way wherever the
    part sits. Interior edges only: vertices and open edges stay. `local`: the vertices'
    `local_positions`, whose lengths do not depend on where the part sits.

    Why length first: on a regular (u, v) grid every cell is a tie, but in 3D the two
    diagonals of a cell of a twisted surface (a thread's helicoid) are not alike: the
    longer cuts across the twist, with many times the chord error (measured on
    as1_motor.step, whose thread refined from 13,705 to 857,656 triangles when ties went
    by rank alone). The shorter is the one a mesher of the 3D surface would draw."""
    tris = tris.copy()
    n = len(uv)
    q = local.astype(np.float64)
    if len(tris) >= COMPILED_MIN_TRIANGLES and edge_kernel.AVAILABLE:
        return edge_kernel.flip_ties_compiled(uv, np.ascontiguousarray(tris, dtype=np.int64), rank, q, passes,
                                              COCIRCULAR, LENGTH_TIE)
    for _ in range(passes):
        t = len(tris)
        a_all, b_all, c_all = tris.ravel(), tris[:, [1, 2, 0]].ravel(), tris[:, [2, 0, 1]].ravel()
        key = a_all * n + b_all
        srt = np.argsort(key)
        # Each interior edge once: its half-edge from the lower rank, matched to its twin.
        half = np.flatnonzero(rank[a_all] < rank[b_all])
        tw = key[srt][np.minimum(np.searchsorted(key[srt], b_all[half] * n + a_all[half]), len(key) - 1)]
        ok = tw == b_all[half] * n + a_all[half]
        half = half[ok]
        twin = srt[np.searchsorted(key[srt], b_all[half] * n + a_all[half])]
        a, b, c, d = a_all[half], b_all[half], c_all[half], c_all[twin]
        lo, hi = np.minimum(rank[c], rank[d]), np.maximum(rank[c], rank[d])
        l_ab = np.einsum("ij,ij->i", q[a] - q[b], q[a] - q[b])
        l_cd = np.einsum("ij,ij->i", q[c] - q[d], q[c] - q[d])
        shorter = l_cd < l_ab * (1 - LENGTH_TIE)
        longer = l_cd > l_ab * (1 + LENGTH_TIE)
        want = shorter | (~longer & ((lo < rank[a]) | ((lo == rank[a]) & (hi < rank[b]))))
        want &= c != d
        if not want.any():
            break
        half, twin, a, b, c, d = half[want], twin[want], a[want], b[want], c[want], d[want]
        # Cocircular in (u, v), relative to the pair's size.
        pa, pb, pc = uv[a] - uv[d], uv[b] - uv[d], uv[c] - uv[d]
        rows = np.stack([np.concatenate([q, (q * q).sum(axis=1, keepdims=True)], axis=1) for q in (pa, pb, pc)], axis=1)
        det = np.linalg.det(rows)
        size = np.maximum.reduce([(q * q).sum(axis=1) for q in (pa, pb, pc)])
        # The ties only (few) go on to the other tests.
        tt = np.flatnonzero(np.abs(det) <= COCIRCULAR * size * size)
        ta, tb, tc, td = a[tt], b[tt], c[tt], d[tt]
        # (c, d) not already an edge: looked up in the sorted directed keys, both ways
        # round (as np.isin on undirected keys, without its sort).
        sk = key[srt]
        def present(q):
            return sk[np.minimum(np.searchsorted(sk, q), len(sk) - 1)] == q
        have = present(tc * n + td) | present(td * n + tc)
        # The flipped pair (a, d, c), (d, b, c) keeps the orientation of (a, b, c).
        def area(x, y, z):
            u1, u2 = uv[y] - uv[x], uv[z] - uv[x]
            return u1[:, 0] * u2[:, 1] - u1[:, 1] * u2[:, 0]
        s0 = np.sign(area(ta, tb, tc))
        keep = (np.sign(area(ta, td, tc)) == s0) & (np.sign(area(td, tb, tc)) == s0) & (s0 != 0)
        keep &= np.sign(area(tb, ta, td)) == s0
        sel = tt[keep & ~have]
        if len(sel) == 0:
            break
        t1, t2 = half[sel] // 3, twin[sel] // 3
        # An independent set: per triangle, only its candidate of lowest (rank a, rank b).
        prio = np.empty(len(sel), dtype=np.int64)
        prio[np.lexsort((rank[b[sel]], rank[a[sel]]))] = np.arange(len(sel))
        best = np.full(t, len(sel), dtype=np.int64)
        np.minimum.at(best, t1, prio)
        np.minimum.at(best, t2, prio)
        go = (best[t1] == prio) & (best[t2] == prio)
        s = sel[go]
        tris[t1[go]] = np.stack([a[s], d[s], c[s]], axis=1)
        tris[t2[go]] = np.stack([d[s], b[s], c[s]], axis=1)
    return tris


def canonical_copies(local: np.ndarray, uv: np.ndarray, tris: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """(t, 3) `tris` with each corner that sits on a node of several copies (a pole, where
    BRepMesh puts one node per (u, v) of the degenerate edge, or a seam) taken from the
    copy nearest in (u, v) to the triangle's other two corners, the lowest `rank` on a
    tie (to 1e-9 of the face's (u, v) extent). BRepMesh picks among the copies of a pole by
    rounding, so on a symmetric corner patch a part and its moved copy fan a pole
    triangle from different copies. `local`: `local_positions` (copies are equal there)."""
    n = len(local)
    key = np.unique(np.ascontiguousarray(local).view(np.dtype((np.void, 12))).ravel(), return_inverse=True)[1].ravel()
    count = np.bincount(key)
    multi = count[key] > 1
    if not multi[tris].any():
        return tris
    # Copies of each position, by key: CSR.
    srt = np.argsort(key, kind="stable")
    ptr = np.concatenate([[0], np.cumsum(count)])
    scale = float(np.ptp(uv, axis=0).max()) or 1.0
    rows, cols = np.nonzero(multi[tris])
    o1, o2 = tris[rows, (cols + 1) % 3], tris[rows, (cols + 2) % 3]
    # Two corners on copied nodes: no clean reference, BRepMesh's choice is kept.
    clean = ~(multi[o1] | multi[o2])
    rows, cols, o1, o2 = rows[clean], cols[clean], o1[clean], o2[clean]
    out = tris.copy()
    if len(rows) == 0:
        return out
    ref = (uv[o1] + uv[o2]) / 2
    g = key[tris[rows, cols]]
    cnt = count[g]
    rep = np.repeat(np.arange(len(rows)), cnt)
    offs = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    cand = srt[ptr[g][rep] + offs]
    d = np.round(np.linalg.norm(uv[cand] - ref[rep], axis=1) / scale * 1e9)
    order = np.lexsort((rank[cand], d, rep))
    first = order[np.searchsorted(rep[order], np.arange(len(rows)))]
    out[rows, cols] = cand[first]
    # A corner moved to a copy that another corner of its triangle already is, or that
    # turns the triangle over in (u, v), keeps BRepMesh's.
    def area(t):
        d1, d2 = uv[t[:, 1]] - uv[t[:, 0]], uv[t[:, 2]] - uv[t[:, 0]]
        return d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    bad = (np.sign(area(out)) != np.sign(area(tris))) | (out[:, 0] == out[:, 1]) | (out[:, 1] == out[:, 2]) \
        | (out[:, 0] == out[:, 2])
    out[bad] = tris[bad]
    return out


def canonical_mesh(p: np.ndarray, uv: np.ndarray, tris: np.ndarray):
    """All of the above for one face: (local (n, 3) float32 `local_positions`, order (n,)
    `canonical_order`, rank (n,) its inverse, triangles (t, 3) with the pole copies and
    the ties chosen canonically)."""
    local = local_positions(p)
    order = canonical_order(local, uv)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return local, order, rank, canonical_diagonals(uv, canonical_copies(local, uv, tris, rank), rank, local)
