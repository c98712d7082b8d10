"""Compiled kernels for the exact surfaces that have no closed form: B-spline (and Bezier)
surfaces, surfaces of revolution and of linear extrusion, evaluated and projected point by
point inside one compiled loop.

In:  a packed surface (`prep.kernel.geometry` builds it from OCCT's data): `ints`
     (kind, u degree, v degree, curve kind, curve degree), `knots_u`, `knots_v` (flat,
     clamped), homogeneous poles `poles` (n_u, n_v, 4) (a curve's in [:, 0]), `vecs` (5, 3)
     (axis origin, axis or extrusion direction, a line's direction or a conic's x, a conic's
     y, the line's or conic's origin), `reals` (conic radii, u and v periods, 0 where not
     periodic, and the start of each period); then (u, v) (k, 2), or points (k, 3) mm with
     (u, v) guesses (k, 2).
Out: (k, 6, 3): S, Su, Sv, Suu, Suv, Svv; or distances (k,) mm, feet (k, 2), converged (k,).
Units: mm, the surface's own parameters (OCCT's parametrisation).

Why compiled (numba): measured on the samples and five corpus files, 1.0 M sample points on
233 B-spline faces, OCCT's projector called per point from Python took 17 s and the same de
Boor vectorised in numpy 50 s (a Newton iteration over k points costs some 60 array passes,
and most faces are small); over the whole corpus's 455 k measuring samples this kernel is
6.6x faster than OCCT per point (bench/geometry.py). `cache=True` keeps the compiled code
beside this file, so a worker pays the compilation (about 10 s) once per installation.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

BSPLINE, REVOLUTION, EXTRUSION = 0, 1, 2          # ints[0]
CURVE_BSPLINE, CURVE_LINE, CURVE_CONIC = 0, 1, 2  # ints[3]


_Work = namedtuple("_Work", "ndu left right a bu bv h c q")


@njit(cache=True, nogil=True)
def _work(ints):
    """Scratch arrays for one evaluation, sized for the larger degree."""
    m = max(ints[1], ints[2], ints[4]) + 1
    return _Work(np.zeros((m, m)), np.zeros(m), np.zeros(m), np.zeros((2, m)), np.zeros((3, m)),
                 np.zeros((3, m)), np.zeros((3, 3, 4)), np.zeros((3, 3)), np.zeros(3))


@njit(cache=True, nogil=True)
def _span(knots, p, n, t):
    """i with knots[i] <= t < knots[i+1], in [p, n-1] (n poles): the end spans beyond the
    ends, where OCCT evaluates the end polynomial too."""
    if t >= knots[n]:
        return n - 1
    if t <= knots[p]:
        return p
    lo, hi = p, n
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if t < knots[mid]:
            hi = mid
        else:
            lo = mid
    return lo


@njit(cache=True, nogil=True)
def _basis(knots, p, span, t, ders, ndu, left, right, a, nder=2):
    """The non-zero basis functions and their first two derivatives at t into ders (3, p+1):
    the NURBS Book's algorithm A2.3. Denominators are knot differences across a non-empty
    span, never zero. ders (3, m), ndu (m, m), left, right (m,), a (2, m), m > p: scratch
    passed in, since allocating it per call cost as much as the evaluation."""
    ndu[0, 0] = 1.0
    for j in range(1, p + 1):
        left[j] = t - knots[span + 1 - j]
        right[j] = knots[span + j] - t
        saved = 0.0
        for r in range(j):
            ndu[j, r] = right[r + 1] + left[j - r]
            temp = ndu[r, j - 1] / ndu[j, r]
            ndu[r, j] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        ndu[j, j] = saved
    for j in range(p + 1):
        ders[0, j] = ndu[j, p]
        ders[1, j] = 0.0
        ders[2, j] = 0.0
    n = min(nder, p)
    for r in range(p + 1):
        s1, s2 = 0, 1
        a[0, 0] = 1.0
        for kk in range(1, n + 1):
            d = 0.0
            rk, pk = r - kk, p - kk
            if r >= kk:
                a[s2, 0] = a[s1, 0] / ndu[pk + 1, rk]
                d = a[s2, 0] * ndu[rk, pk]
            j1 = 1 if rk >= -1 else -rk
            j2 = kk - 1 if r - 1 <= pk else p - r
            for j in range(j1, j2 + 1):
                a[s2, j] = (a[s1, j] - a[s1, j - 1]) / ndu[pk + 1, rk + j]
                d += a[s2, j] * ndu[rk + j, pk]
            if r <= pk:
                a[s2, kk] = -a[s1, kk - 1] / ndu[pk + 1, r]
                d += a[s2, kk] * ndu[r, pk]
            ders[kk, r] = d
            s1, s2 = s2, s1
    factor = p
    for kk in range(1, n + 1):
        for j in range(p + 1):
            ders[kk, j] *= factor
        factor *= p - kk


@njit(cache=True, nogil=True)
def _home(t, lo, period):
    if period > 0.0:
        return lo + (t - lo) % period
    return t


@njit(cache=True, nogil=True)
def _bspline_surface(p, q, ku, kv, pw, u, v, out, work):
    nu, nv = pw.shape[0], pw.shape[1]
    su = _span(ku, p, nu, u)
    sv = _span(kv, q, nv, v)
    bu, bv = work.bu, work.bv
    _basis(ku, p, su, u, bu, work.ndu, work.left, work.right, work.a)
    _basis(kv, q, sv, v, bv, work.ndu, work.left, work.right, work.a)
    # h[a, b]: d^a/du^a d^b/dv^b of the homogeneous surface, a + b <= 2.
    h = work.h
    h[:, :, :] = 0.0
    for i in range(p + 1):
        row = su - p + i
        for j in range(q + 1):
            col = sv - q + j
            for a in range(3):
                for b in range(3 - a):
                    f = bu[a, i] * bv[b, j]
                    for c in range(4):
                        h[a, b, c] += f * pw[row, col, c]
    w0, wu, wv = h[0, 0, 3], h[1, 0, 3], h[0, 1, 3]
    wuu, wuv, wvv = h[2, 0, 3], h[1, 1, 3], h[0, 2, 3]
    for c in range(3):
        s = h[0, 0, c] / w0
        s_u = (h[1, 0, c] - wu * s) / w0
        s_v = (h[0, 1, c] - wv * s) / w0
        out[0, c] = s
        out[1, c] = s_u
        out[2, c] = s_v
        out[3, c] = (h[2, 0, c] - 2.0 * wu * s_u - wuu * s) / w0
        out[4, c] = (h[1, 1, c] - wu * s_v - wv * s_u - wuv * s) / w0
        out[5, c] = (h[0, 2, c] - 2.0 * wv * s_v - wvv * s) / w0


@njit(cache=True, nogil=True)
def _bspline_point(p, q, ku, kv, pw, u, v, out, work):
    """out[0] = S(u, v) alone: the line search needs no derivatives, and they cost most."""
    su = _span(ku, p, pw.shape[0], u)
    sv = _span(kv, q, pw.shape[1], v)
    bu, bv = work.bu, work.bv
    _basis(ku, p, su, u, bu, work.ndu, work.left, work.right, work.a, 0)
    _basis(kv, q, sv, v, bv, work.ndu, work.left, work.right, work.a, 0)
    x = y = z = w = 0.0
    for i in range(p + 1):
        row = su - p + i
        for j in range(q + 1):
            f = bu[0, i] * bv[0, j]
            col = sv - q + j
            x += f * pw[row, col, 0]
            y += f * pw[row, col, 1]
            z += f * pw[row, col, 2]
            w += f * pw[row, col, 3]
    out[0, 0] = x / w
    out[0, 1] = y / w
    out[0, 2] = z / w


@njit(cache=True, nogil=True)
def _curve(ckind, deg, knots, pw, vecs, reals, t, out, work):
    """out (3, 3): C, C', C'' of the basis curve at t."""
    if ckind == CURVE_LINE:
        for c in range(3):
            out[0, c] = vecs[4, c] + t * vecs[2, c]
            out[1, c] = vecs[2, c]
            out[2, c] = 0.0
        return
    if ckind == CURVE_CONIC:
        co, si = math.cos(t), math.sin(t)
        ra, rb = reals[0], reals[1]
        for c in range(3):
            x, y = ra * vecs[2, c], rb * vecs[3, c]
            out[0, c] = vecs[4, c] + co * x + si * y
            out[1, c] = -si * x + co * y
            out[2, c] = -co * x - si * y
        return
    n = pw.shape[0]
    sp = _span(knots, deg, n, t)
    b = work.bu
    _basis(knots, deg, sp, t, b, work.ndu, work.left, work.right, work.a)
    h = work.h[0]
    h[:, :] = 0.0
    for i in range(deg + 1):
        for d in range(3):
            for c in range(4):
                h[d, c] += b[d, i] * pw[sp - deg + i, 0, c]
    for c in range(3):
        x = h[0, c] / h[0, 3]
        x1 = (h[1, c] - h[1, 3] * x) / h[0, 3]
        out[0, c] = x
        out[1, c] = x1
        out[2, c] = (h[2, c] - 2.0 * h[1, 3] * x1 - h[2, 3] * x) / h[0, 3]


@njit(cache=True, nogil=True)
def _turn(q, axis, co, si, out, row):
    """out[row] = q turned by the angle (co, si) about the unit axis (Rodrigues)."""
    along = q[0] * axis[0] + q[1] * axis[1] + q[2] * axis[2]
    cx = axis[1] * q[2] - axis[2] * q[1]
    cy = axis[2] * q[0] - axis[0] * q[2]
    cz = axis[0] * q[1] - axis[1] * q[0]
    out[row, 0] = along * axis[0] + co * (q[0] - along * axis[0]) + si * cx
    out[row, 1] = along * axis[1] + co * (q[1] - along * axis[1]) + si * cy
    out[row, 2] = along * axis[2] + co * (q[2] - along * axis[2]) + si * cz


@njit(cache=True, nogil=True)
def d2_at(ints, ku, kv, pw, vecs, reals, u, v, out, work):
    """out (6, 3): S, Su, Sv, Suu, Suv, Svv at (u, v)."""
    kind = ints[0]
    # Knot vectors hold one period of a periodic direction (made non-periodic): wrap into it.
    u = _home(u, reals[4], reals[2])
    v = _home(v, reals[5], reals[3])
    if kind == BSPLINE:
        _bspline_surface(ints[1], ints[2], ku, kv, pw, u, v, out, work)
        return
    c = work.c
    if kind == EXTRUSION:  # S = C(u) + v d
        _curve(ints[3], ints[4], ku, pw, vecs, reals, u, c, work)
        for k in range(3):
            out[0, k] = c[0, k] + v * vecs[1, k]
            out[1, k] = c[1, k]
            out[2, k] = vecs[1, k]
            out[3, k] = c[2, k]
            out[4, k] = 0.0
            out[5, k] = 0.0
        return
    # Revolution: the basis curve's point at v turned by the angle u about the axis.
    _curve(ints[3], ints[4], ku, pw, vecs, reals, v, c, work)
    axis = vecs[1]
    co, si = math.cos(u), math.sin(u)
    q = work.q
    for k in range(3):
        q[k] = c[0, k] - vecs[0, k]
    _turn(q, axis, co, si, out, 0)
    for k in range(3):
        out[0, k] += vecs[0, k]
    # d/du turns the radial part a quarter further: angle + pi/2, then + pi.
    _turn(q, axis, -si, co, out, 1)
    _turn(q, axis, -co, -si, out, 3)
    along = q[0] * axis[0] + q[1] * axis[1] + q[2] * axis[2]
    for k in range(3):
        out[1, k] -= along * axis[k]
        out[3, k] -= along * axis[k]
    _turn(c[1], axis, co, si, out, 2)
    _turn(c[1], axis, -si, co, out, 4)
    along1 = c[1, 0] * axis[0] + c[1, 1] * axis[1] + c[1, 2] * axis[2]
    for k in range(3):
        out[4, k] -= along1 * axis[k]
    _turn(c[2], axis, co, si, out, 5)


@njit(cache=True, nogil=True)
def point_at(ints, ku, kv, pw, vecs, reals, u, v, out, work):
    """out[0] = S(u, v); the other rows are left as they are for B-spline surfaces."""
    if ints[0] == BSPLINE:
        _bspline_point(ints[1], ints[2], ku, kv, pw, _home(u, reals[4], reals[2]),
                       _home(v, reals[5], reals[3]), out, work)
    else:
        d2_at(ints, ku, kv, pw, vecs, reals, u, v, out, work)


@njit(cache=True, nogil=True)
def d2_many(ints, ku, kv, pw, vecs, reals, uv):
    """(k, 6, 3) derivatives at (u, v) (k, 2)."""
    out = np.empty((uv.shape[0], 6, 3))
    work = _work(ints)
    for i in range(uv.shape[0]):
        d2_at(ints, ku, kv, pw, vecs, reals, uv[i, 0], uv[i, 1], out[i], work)
    return out


@njit(cache=True, nogil=True)
def _sq(out, px, py, pz):
    return (out[0, 0] - px) ** 2 + (out[0, 1] - py) ** 2 + (out[0, 2] - pz) ** 2


@njit(cache=True, nogil=True)
def _newton(ints, ku, kv, pw, vecs, reals, lo_u, hi_u, lo_v, hi_v, span_u, span_v,
            px, py, pz, u, v, tol, max_iter, cur, trial, work):
    """Newton's method on the squared distance from (px, py, pz), from (u, v), within the
    bounds. A bound that blocks the descent fixes its parameter and Newton goes on in the
    other (the foot lies on that boundary curve). Steps are halved until they descend.
    Returns (u, v, squared distance, converged): r normal to the surface, or the last
    step moved the foot less than tol (mm)."""
    u = min(max(u, lo_u), hi_u)
    v = min(max(v, lo_v), hi_v)
    d2_at(ints, ku, kv, pw, vecs, reals, u, v, cur, work)
    f = _sq(cur, px, py, pz)
    for _ in range(max_iter):
        r0, r1, r2 = cur[0, 0] - px, cur[0, 1] - py, cur[0, 2] - pz
        gu = r0 * cur[1, 0] + r1 * cur[1, 1] + r2 * cur[1, 2]
        gv = r0 * cur[2, 0] + r1 * cur[2, 1] + r2 * cur[2, 2]
        e = cur[1, 0] ** 2 + cur[1, 1] ** 2 + cur[1, 2] ** 2
        ff = cur[1, 0] * cur[2, 0] + cur[1, 1] * cur[2, 1] + cur[1, 2] * cur[2, 2]
        g = cur[2, 0] ** 2 + cur[2, 1] ** 2 + cur[2, 2] ** 2
        h11 = e + r0 * cur[3, 0] + r1 * cur[3, 1] + r2 * cur[3, 2]
        h12 = ff + r0 * cur[4, 0] + r1 * cur[4, 1] + r2 * cur[4, 2]
        h22 = g + r0 * cur[5, 0] + r1 * cur[5, 1] + r2 * cur[5, 2]
        fix_u = (u <= lo_u and gu > 0.0) or (u >= hi_u and gu < 0.0)
        fix_v = (v <= lo_v and gv > 0.0) or (v >= hi_v and gv < 0.0)
        # At the foot r is normal to the surface (or the blocked parameter's bound holds
        # it): the angle between r and the tangent plane is below 1e-7 rad. That leaves
        # the foot within 1e-7 |r| along the surface and the distance within 5e-15 |r|;
        # tighter is below what f resolves in double precision (measured: a 20 mm sphere
        # patch, |r| 0.85 mm, where Newton stalled at 1.3e-8 rad).
        # A degenerate derivative (a pole, a collapsed edge) makes the gradient vanish
        # without a foot there: never flat.
        rn = math.sqrt(f)
        flat_u = fix_u or (e > 0.0 and abs(gu) <= 1e-7 * math.sqrt(e) * rn)
        flat_v = fix_v or (g > 0.0 and abs(gv) <= 1e-7 * math.sqrt(g) * rn)
        if (flat_u and flat_v) or rn <= tol:
            return u, v, f, True
        accepted = False
        moved = 0.0
        clipped = False
        nu, nv, fn = u, v, f
        # Newton (where the Hessian is positive definite), then Gauss-Newton (the metric
        # alone, a descent direction), then steepest descent: the first that descends.
        for mode in range(3):
            du = dv = 0.0
            if mode == 2:
                if not fix_u and e > 0.0:
                    du = -gu / e
                if not fix_v and g > 0.0:
                    dv = -gv / g
            elif fix_u:
                c = h22 if (mode == 0 and h22 > 0.0) else g
                dv = -gv / c if c > 0.0 else 0.0
            elif fix_v:
                c = h11 if (mode == 0 and h11 > 0.0) else e
                du = -gu / c if c > 0.0 else 0.0
            else:
                a11, a12, a22 = (h11, h12, h22) if mode == 0 else (e, ff, g)
                det = a11 * a22 - a12 * a12
                if mode == 0 and not (a11 > 0.0 and det > 1e-14 * e * g):
                    continue  # not positive definite: Gauss-Newton next
                if det > 0.0:
                    du = -(a22 * gu - a12 * gv) / det
                    dv = -(a11 * gv - a12 * gu) / det
            # The closest point lies within 2 |r| of the current one (it is no farther
            # from the point than the current one is): a longer step is cut to that ball,
            # so Newton cannot wander to another sheet where the metric is nearly singular.
            lin = math.sqrt((cur[1, 0] * du + cur[2, 0] * dv) ** 2 + (cur[1, 1] * du + cur[2, 1] * dv) ** 2
                            + (cur[1, 2] * du + cur[2, 2] * dv) ** 2)
            # A Newton or Gauss-Newton step shorter than tol: r is normal to the surface to
            # within tol, and the step could not lower f in floating point (the line search
            # below would halve it 40 times for nothing). Not where the metric of a free
            # direction is degenerate (a pole: Su = 0 makes the step vanish without a foot
            # there; measured on gmsh/model1.igs, a revolved sphere, 0.39 mm at the pole
            # against 0.0006 mm beside it).
            if fix_u:
                sound = g > 0.0
            elif fix_v:
                sound = e > 0.0
            else:
                sound = e > 0.0 and g > 0.0 and e * g - ff * ff > 1e-12 * e * g
            if mode < 2 and lin <= tol and sound:
                return u, v, f, True
            if lin > 2.0 * rn + tol:
                du *= (2.0 * rn + tol) / lin
                dv *= (2.0 * rn + tol) / lin
            # Half a period at most: the sheet the guess is on.
            du = min(max(du, -0.5 * span_u), 0.5 * span_u)
            dv = min(max(dv, -0.5 * span_v), 0.5 * span_v)
            if not (du == du and dv == dv) or (du == 0.0 and dv == 0.0):
                continue
            scale = 1.0
            for _half in range(40):
                nu = min(max(u + scale * du, lo_u), hi_u)
                nv = min(max(v + scale * dv, lo_v), hi_v)
                clipped = nu != u + scale * du or nv != v + scale * dv
                point_at(ints, ku, kv, pw, vecs, reals, nu, nv, trial, work)
                fn = _sq(trial, px, py, pz)
                moved = math.sqrt((trial[0, 0] - cur[0, 0]) ** 2 + (trial[0, 1] - cur[0, 1]) ** 2
                                  + (trial[0, 2] - cur[0, 2]) ** 2)
                if fn < f or moved <= 1e-3 * tol:
                    accepted = fn < f
                    break
                scale *= 0.5
            if accepted:
                break
        if not accepted:
            # No direction descends and r is not normal: not a foot.
            return u, v, f, False
        u, v, f = nu, nv, fn
        # A short step is convergence only where no bound cut it: a step stopped by a bound
        # moves little, and the descent goes on along that bound at the next iteration.
        if moved <= tol and not clipped:
            return u, v, f, True
        d2_at(ints, ku, kv, pw, vecs, reals, u, v, cur, work)
    return u, v, f, False


@njit(cache=True, nogil=True)
def project_many(ints, ku, kv, pw, vecs, reals, bounds, points, guess, tol, max_iter, bound_ok):
    """The closest point on the surface to each point, by Newton's method from its guess,
    within the bounds (2, 2) [[u0, u1], [v0, v1]] (-inf/inf where periodic).

    A foot on one bound is the closest point of the bounded surface (Newton goes on along
    that boundary curve), so it counts as converged where `bound_ok` (the guesses lie near
    the feet); one in a corner never does. Returns (distance (k,), foot (k, 2),
    converged (k,))."""
    k = points.shape[0]
    dist = np.empty(k)
    foot = np.empty((k, 2))
    ok = np.zeros(k, dtype=np.bool_)
    cur = np.empty((6, 3))
    trial = np.empty((6, 3))
    work = _work(ints)
    ulo, uhi, vlo, vhi = bounds[0, 0], bounds[0, 1], bounds[1, 0], bounds[1, 1]
    span_u = reals[2] if reals[2] > 0 else uhi - ulo
    span_v = reals[3] if reals[3] > 0 else vhi - vlo
    for i in range(k):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        u, v, f, conv = _newton(ints, ku, kv, pw, vecs, reals, ulo, uhi, vlo, vhi, span_u, span_v,
                                px, py, pz, guess[i, 0], guess[i, 1], tol, max_iter, cur, trial, work)
        # A foot in a corner of the bounds is left to OCCT's projector: from a poor guess
        # (a mesh corner's own (u, v)) Newton stops there, blocked both ways, where the
        # closest point lies across the surface (measured on U_Joint_2's fillets: 0.64 mm
        # at the corner, 0.011 mm OCCT's global search).
        on_u = u <= ulo or u >= uhi
        on_v = v <= vlo or v >= vhi
        ok[i] = conv and not (on_u and on_v) and (bound_ok or not (on_u or on_v))
        dist[i] = math.sqrt(f)
        foot[i, 0] = _home(u, reals[4], reals[2])
        foot[i, 1] = _home(v, reals[5], reals[3])
    return dist, foot, ok
