"""prep.mesh.proximity (close pairs, nearest points, connected components in numpy) against
scipy's k-d tree and graph search, which it stands in for below TREE_MIN_POINTS and
BRUTE_MAX_PAIRS; and the compiled kernels' extensions (built by the package's install).

In:  random point sets (clusters of near-coincident points, far-from-origin offsets, 1 to
     3 dimensions, NaN rows) and random graphs, seeded.
Out: assertions that the pairs, indices and labels are the same arrays scipy gives.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from prep.mesh import proximity
from prep.mesh.proximity import close_pairs, components, nearest, nearest_within


@pytest.fixture(params=["numpy", "tree"])
def path(request, monkeypatch):
    """Both ways through prep.mesh.proximity: numpy (scipy not loaded, small inputs; the
    test process has scipy loaded, so that is simulated) and scipy's tree (scipy loaded)."""
    if request.param == "numpy":
        monkeypatch.setattr(proximity, "_tree", lambda large: None)
    else:
        monkeypatch.setattr(proximity, "_tree", lambda large: cKDTree)
    return request.param


def _scipy_pairs(p, r):
    pairs = cKDTree(p).query_pairs(r, output_type="ndarray").reshape(-1, 2)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


@pytest.mark.parametrize("seed", range(8))
def test_close_pairs_are_the_k_d_trees(seed, path):
    rng = np.random.default_rng(seed)
    for _ in range(12):
        n, d = int(rng.integers(2, 3000)), int(rng.integers(1, 4))
        scale = float(rng.choice([1e-3, 1.0, 1e5]))
        p = rng.normal(0, scale, (n, d))
        # Coincident copies, some a hair apart (the weld's case), some exactly.
        copies = rng.integers(0, n, n // 3)
        p[rng.integers(0, n, n // 3)] = p[copies] + rng.normal(0, 1e-9 * scale, (n // 3, d)) * rng.integers(0, 2)
        p += float(rng.choice([0.0, 1e6]))  # far from the origin
        r = float(rng.choice([0.0, 1e-9, 1e-4, 0.05])) * scale
        assert np.array_equal(close_pairs(p, r), _scipy_pairs(p, r)), (n, d, r)


def test_close_pairs_across_cell_boundaries(path):
    # Pairs that straddle a cell boundary along one, two or three axes at once: the
    # shifted grids must find each.
    r = 1e-3
    side = 2.0 * r * (1.0 + 1e-9)
    base = np.array([[side * 10, side * 7, side * 3]])
    rng = np.random.default_rng(1)
    offsets = rng.uniform(-0.5, 0.5, (500, 3)) * r
    p = np.vstack([base, base + offsets])
    assert np.array_equal(close_pairs(p, r), _scipy_pairs(p, r))


def test_close_pairs_ignore_non_finite_points(path):
    p = np.array([[0.0, 0, 0], [np.nan, 0, 0], [1e-12, 0, 0], [np.inf, 1, 1], [np.inf, 1, 1]])
    assert close_pairs(p, 1e-9).tolist() == [[0, 2]]


@pytest.mark.parametrize("seed", range(4))
def test_nearest_is_the_k_d_trees(seed, path):
    rng = np.random.default_rng(seed)
    for _ in range(10):
        n, q = int(rng.integers(1, 2000)), int(rng.integers(1, 1500))
        pts, queries = rng.normal(0, 10, (n, 3)), rng.normal(0, 10, (q, 3))
        queries[:q // 2] = pts[rng.integers(0, n, q // 2)] + rng.normal(0, 1e-6, (q // 2, 3))
        tree = cKDTree(pts)
        for upper in (np.inf, 0.5, 1e-5):
            d, i = nearest(pts, queries, upper=upper)
            d_ref, i_ref = tree.query(queries, distance_upper_bound=upper)
            assert np.array_equal(i, i_ref)
            assert np.allclose(d, d_ref, rtol=1e-12, atol=0.0)
        for r, k in ((1e-5, 1), (0.3, 4), (2.0, 8)):
            _, ref = tree.query(queries, k=k, distance_upper_bound=r)
            assert np.array_equal(nearest_within(pts, queries, r, k), np.asarray(ref).reshape(q, k)), (r, k)


def test_nearest_breaks_ties_by_index_both_ways(path):
    # Equally near points (an edge's midpoint and its two ends, a grid's cell centre and
    # its four corners): the lowest index, whichever way the search went, so that a part's
    # output does not depend on whether scipy happened to be loaded.
    grid = np.array([[x, y, 0.0] for x in range(5) for y in range(5)])[::-1].copy()
    centres = np.array([[x + 0.5, y + 0.5, 0.0] for x in range(4) for y in range(4)])
    d, i = nearest(grid, centres)
    dist = np.linalg.norm(centres[:, None] - grid[None], axis=2)
    want = np.array([np.flatnonzero(row == row.min()).min() for row in dist])
    assert np.array_equal(i, want) and np.allclose(d, dist.min(axis=1))
    within = nearest_within(grid, centres, 0.8, 4)
    assert np.array_equal(within, np.sort(np.argsort(dist, axis=1, kind="stable")[:, :4], axis=1))


def test_large_inputs_go_to_the_tree_and_give_the_same():
    rng = np.random.default_rng(5)
    p = rng.normal(0, 100, (proximity.TREE_MIN_POINTS, 3))
    p = np.vstack([p, p[:20000] + 1e-10])  # past TREE_MIN_POINTS
    assert len(p) >= proximity.TREE_MIN_POINTS
    pairs = close_pairs(p, 1e-8)
    assert np.array_equal(pairs, _scipy_pairs(p, 1e-8)) and len(pairs) == 20000


@pytest.mark.parametrize("seed", range(6))
def test_components_are_scipys(seed):
    rng = np.random.default_rng(seed)
    for _ in range(10):
        n = int(rng.integers(1, 5000))
        pairs = rng.integers(0, n, (int(rng.integers(0, 2 * n)), 2))
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        assert np.array_equal(components(n, pairs), connected_components(graph, directed=False)[1])
    # A long path in random order: hooking and pointer jumping still end in one label.
    n = 100_000
    path = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)[rng.permutation(n - 1)]
    assert components(n, path).max() == 0


def test_compiled_kernels_are_built():
    # The install builds the C kernels (pyproject's ext-modules): without them the
    # B-spline faces fall back to OCCT's per-point path, 6x slower, and nothing would say
    # so but the report's faces_occt_geometry.
    from prep.kernel import nurbs
    from prep.mesh import edge_kernel

    assert nurbs.AVAILABLE and edge_kernel.AVAILABLE


def test_compiled_kernels_refuse_bad_arrays():
    # Sizes the packed surface does not have are a ValueError, never a read past an array.
    from prep.kernel import nurbs
    from prep.mesh import edge_kernel

    ints = np.array([nurbs.BSPLINE, 3, 3, 0, 0])
    knots = np.array([0.0] * 4 + [1.0] * 4)
    poles = np.ones((4, 4, 4))
    good = nurbs.d2_many(ints, knots, knots, poles, np.zeros((5, 3)), np.zeros(6), np.array([[0.5, 0.5]]))
    assert np.allclose(good[0, 0], 1.0)
    with pytest.raises(ValueError):
        nurbs.d2_many(ints, knots[:5], knots, poles, np.zeros((5, 3)), np.zeros(6), np.array([[0.5, 0.5]]))
    with pytest.raises(ValueError):
        nurbs.d2_many(np.array([nurbs.BSPLINE, 5, 3, 0, 0]), knots, knots, poles, np.zeros((5, 3)), np.zeros(6),
                      np.array([[0.5, 0.5]]))
    with pytest.raises(ValueError):
        edge_kernel.flip_ties_compiled(np.zeros((3, 2)), np.array([[0, 1, 7]], dtype=np.int64), np.arange(3),
                                       np.zeros((3, 3)), 1, 1e-9, 1e-5)
    with pytest.raises(ValueError):
        edge_kernel.unique_edges_compiled(np.array([[0, -1, 2]]))


def test_without_the_compiled_kernels_occt_measures_and_the_guarantee_holds(monkeypatch):
    # An install without a C compiler (the extensions are optional): the B-spline faces
    # go to OCCT's per-point path, counted in the report, and the tolerance still holds.
    from pathlib import Path

    import prep
    from prep.kernel import geometry, nurbs
    from prep.mesh import edge_kernel

    sample = Path(__file__).resolve().parent.parent / "sample_cad" / "patches.igs"
    with_c = prep.convert(sample, chord_tolerance_mm=0.2).report
    geometry.forget_evaluators()
    monkeypatch.setattr(nurbs, "AVAILABLE", False)
    monkeypatch.setattr(edge_kernel, "AVAILABLE", False)
    try:
        without = prep.convert(sample, chord_tolerance_mm=0.2).report
    finally:
        geometry.forget_evaluators()
    occt = [sum(m.faces_occt_geometry for m in r.meshes) for r in (with_c, without)]
    assert occt[0] == 0 < occt[1], occt
    assert without.max_deviation_mm <= 0.2 and with_c.max_deviation_mm <= 0.2
    assert abs(without.max_deviation_mm - with_c.max_deviation_mm) < 1e-6
