"""The compiled kernels for the exact surfaces that have no closed form: B-spline (and Bezier)
surfaces, surfaces of revolution and of linear extrusion, evaluated and projected point by
point inside one compiled loop (C, `prep/kernel/_surfaces.c`, built by the package's install).

In:  a packed surface (`prep.kernel.geometry` builds it from OCCT's data): `ints`
     (kind, u degree, v degree, curve kind, curve degree), `knots_u`, `knots_v` (flat,
     clamped), homogeneous poles `poles` (n_u, n_v, 4) (a curve's in [:, 0]), `vecs` (5, 3)
     (axis origin, axis or extrusion direction, a line's direction or a conic's x, a conic's
     y, the line's or conic's origin), `reals` (conic radii, u and v periods, 0 where not
     periodic, and the start of each period); then (u, v) (k, 2), or points (k, 3) mm with
     (u, v) guesses (k, 2).
Out: (k, 6, 3): S, Su, Sv, Suu, Suv, Svv; or distances (k,) mm, feet (k, 2), converged (k,).
Units: mm, the surface's own parameters (OCCT's parametrisation).

Why compiled: measured on the samples and five corpus files, 1.0 M sample points on 233
B-spline faces, OCCT's projector called per point from Python took 17 s and the same de Boor
vectorised in numpy 50 s (a Newton iteration over k points costs some 60 array passes, and
most faces are small); over the whole corpus's 455 k measuring samples the compiled kernel is
6.6x faster than OCCT per point (bench/geometry.py). Why C rather than numba, which it
replaced with the same arithmetic: see `_surfaces.c` (numba cost every worker 0.9 s to load).

`AVAILABLE` is False where the extension was not built (an install without a C compiler):
`prep.kernel.geometry` then gives these kinds no evaluator, and OCCT's per-point path
measures them, counted in the report's `faces_occt_geometry`.
"""

from __future__ import annotations

import numpy as np

try:
    from prep.kernel import _surfaces
except ImportError:  # not built: the callers fall back to OCCT's per-point path
    _surfaces = None

AVAILABLE = _surfaces is not None

BSPLINE, REVOLUTION, EXTRUSION = 0, 1, 2          # ints[0]
CURVE_BSPLINE, CURVE_LINE, CURVE_CONIC = 0, 1, 2  # ints[3]


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _surface_args(ints, ku, kv, pw, vecs, reals) -> tuple:
    pw = _f64(pw)
    if pw.ndim != 3 or pw.shape[2] != 4:
        raise ValueError(f"poles: shape {pw.shape}, (n_u, n_v, 4) expected")
    return (np.ascontiguousarray(ints, dtype=np.int64), _f64(ku), _f64(kv), pw, pw.shape[0], pw.shape[1],
            _f64(vecs), _f64(reals))


def d2_many(ints, ku, kv, pw, vecs, reals, uv) -> np.ndarray:
    """(k, 6, 3) derivatives S, Su, Sv, Suu, Suv, Svv at (u, v) (k, 2)."""
    uv = _f64(uv).reshape(-1, 2)
    out = np.empty((len(uv), 6, 3))
    _surfaces.d2_many(*_surface_args(ints, ku, kv, pw, vecs, reals), uv, out)
    return out


def project_many(ints, ku, kv, pw, vecs, reals, bounds, points, guess, tol, max_iter, bound_ok):
    """The closest point on the surface to each point, by Newton's method from its guess,
    within the bounds (2, 2) [[u0, u1], [v0, v1]] (-inf/inf where periodic).

    Newton (where the Hessian is positive definite), then Gauss-Newton, then steepest
    descent, each step halved until it descends and cut to the ball of 2 |r| the foot lies
    in. A foot is where r is normal to the surface within 1e-7 rad, or where a step
    shorter than `tol` (mm) was all that was left, except where the metric is degenerate
    (a pole). A bound that blocks the descent fixes its parameter: a foot on one bound is
    the closest point of the bounded surface (Newton goes on along that boundary curve),
    so it counts as converged where `bound_ok` (the guesses lie near the feet); one in a
    corner never does. Returns (distance (k,) mm, foot (k, 2), converged (k,) bool)."""
    points = _f64(points).reshape(-1, 3)
    guess = _f64(guess).reshape(-1, 2)
    if len(guess) != len(points):
        raise ValueError(f"project_many: {len(points)} points, {len(guess)} guesses")
    k = len(points)
    dist, foot, ok = np.empty(k), np.empty((k, 2)), np.zeros(k, dtype=np.bool_)
    _surfaces.project_many(*_surface_args(ints, ku, kv, pw, vecs, reals), _f64(bounds).reshape(2, 2), points, guess,
                           float(tol), int(max_iter), bool(bound_ok), dist, foot, ok)
    return dist, foot, ok
