/* Compiled kernels for the exact surfaces that have no closed form: B-spline (and Bezier)
 * surfaces, surfaces of revolution and of linear extrusion, evaluated and projected point
 * by point. The module `prep.kernel.nurbs` is the Python face of this file: it checks and
 * allocates the arrays, and its docstring says what each argument holds.
 *
 * In:  a packed surface (ints[5], knots_u, knots_v, homogeneous poles (n_u, n_v, 4),
 *      vecs (5, 3), reals[6]); (u, v) (k, 2) or points (k, 3) mm with (u, v) guesses.
 * Out: (k, 6, 3) S, Su, Sv, Suu, Suv, Svv; or distances (k,) mm, feet (k, 2), converged (k,).
 * Units: mm, the surface's own parameters (OCCT's parametrisation).
 *
 * Why C and not numba (which this replaced, with the same arithmetic in the same order):
 * numba's import and the loading of its cached code cost a worker about 0.9 s per
 * process, more than most parts' whole conversion, and its first compilation about 26 s
 * per installation and Python version (measured on a 2-core machine, 2026-12-22). This
 * extension loads in under a millisecond. The GIL is released while it computes, so
 * `prep.kernel.geometry` can split a call across threads.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

enum { BSPLINE = 0, REVOLUTION = 1, EXTRUSION = 2 };          /* ints[0] */
enum { CURVE_BSPLINE = 0, CURVE_LINE = 1, CURVE_CONIC = 2 };  /* ints[3] */

typedef struct {
    const int64_t *ints;
    const double *ku, *kv, *pw, *vecs, *reals;
    Py_ssize_t nu, nv;  /* pole grid; a curve's poles are (nu, 1, 4) */
} Surface;

/* Scratch for one evaluation, sized for the larger degree m - 1. */
typedef struct {
    int m;
    double *ndu, *left, *right, *a, *bu, *bv, *h, *c, *q;
} Work;

#define PW(s, i, j, c) ((s)->pw[(((i) * (s)->nv) + (j)) * 4 + (c)])
#define NDU(w, i, j) ((w)->ndu[(i) * (w)->m + (j)])
#define A2(w, i, j) ((w)->a[(i) * (w)->m + (j)])
#define BU(w, i, j) ((w)->bu[(i) * (w)->m + (j)])
#define BV(w, i, j) ((w)->bv[(i) * (w)->m + (j)])
#define H(w, a, b, c) ((w)->h[((a) * 3 + (b)) * 4 + (c)])
#define C3(w, i, j) ((w)->c[(i) * 3 + (j)])

static int work_init(Work *w, const int64_t *ints) {
    int64_t m = ints[1];
    if (ints[2] > m) m = ints[2];
    if (ints[4] > m) m = ints[4];
    w->m = (int)(m + 1);
    size_t mm = (size_t)w->m;
    /* ndu m*m, left m, right m, a 2m, bu 3m, bv 3m, h 36, c 9, q 3 */
    size_t total = mm * mm + mm + mm + 2 * mm + 3 * mm + 3 * mm + 36 + 9 + 3;
    double *buf = (double *)calloc(total, sizeof(double));
    if (buf == NULL) return -1;
    w->ndu = buf;
    w->left = w->ndu + mm * mm;
    w->right = w->left + mm;
    w->a = w->right + mm;
    w->bu = w->a + 2 * mm;
    w->bv = w->bu + 3 * mm;
    w->h = w->bv + 3 * mm;
    w->c = w->h + 36;
    w->q = w->c + 9;
    return 0;
}

static void work_free(Work *w) { free(w->ndu); }

/* i with knots[i] <= t < knots[i+1], in [p, n-1] (n poles): the end spans beyond the
 * ends, where OCCT evaluates the end polynomial too. */
static Py_ssize_t span(const double *knots, Py_ssize_t p, Py_ssize_t n, double t) {
    if (t >= knots[n]) return n - 1;
    if (t <= knots[p]) return p;
    Py_ssize_t lo = p, hi = n;
    while (hi - lo > 1) {
        Py_ssize_t mid = (lo + hi) / 2;
        if (t < knots[mid]) hi = mid;
        else lo = mid;
    }
    return lo;
}

/* The non-zero basis functions and their first nder (<= 2) derivatives at t into
 * ders (3, m): the NURBS Book's algorithm A2.3. Denominators are knot differences across
 * a non-empty span, never zero. */
static void basis(const double *knots, int p, Py_ssize_t sp, double t, double *ders, Work *w, int nder) {
    int m = w->m;
    NDU(w, 0, 0) = 1.0;
    for (int j = 1; j <= p; j++) {
        w->left[j] = t - knots[sp + 1 - j];
        w->right[j] = knots[sp + j] - t;
        double saved = 0.0;
        for (int r = 0; r < j; r++) {
            NDU(w, j, r) = w->right[r + 1] + w->left[j - r];
            double temp = NDU(w, r, j - 1) / NDU(w, j, r);
            NDU(w, r, j) = saved + w->right[r + 1] * temp;
            saved = w->left[j - r] * temp;
        }
        NDU(w, j, j) = saved;
    }
    for (int j = 0; j <= p; j++) {
        ders[j] = NDU(w, j, p);
        ders[m + j] = 0.0;
        ders[2 * m + j] = 0.0;
    }
    int n = nder < p ? nder : p;
    for (int r = 0; r <= p; r++) {
        int s1 = 0, s2 = 1;
        A2(w, 0, 0) = 1.0;
        for (int kk = 1; kk <= n; kk++) {
            double d = 0.0;
            int rk = r - kk, pk = p - kk;
            if (r >= kk) {
                A2(w, s2, 0) = A2(w, s1, 0) / NDU(w, pk + 1, rk);
                d = A2(w, s2, 0) * NDU(w, rk, pk);
            }
            int j1 = rk >= -1 ? 1 : -rk;
            int j2 = (r - 1 <= pk) ? kk - 1 : p - r;
            for (int j = j1; j <= j2; j++) {
                A2(w, s2, j) = (A2(w, s1, j) - A2(w, s1, j - 1)) / NDU(w, pk + 1, rk + j);
                d += A2(w, s2, j) * NDU(w, rk + j, pk);
            }
            if (r <= pk) {
                A2(w, s2, kk) = -A2(w, s1, kk - 1) / NDU(w, pk + 1, r);
                d += A2(w, s2, kk) * NDU(w, r, pk);
            }
            ders[kk * m + r] = d;
            int tmp = s1; s1 = s2; s2 = tmp;
        }
    }
    int factor = p;
    for (int kk = 1; kk <= n; kk++) {
        for (int j = 0; j <= p; j++) ders[kk * m + j] *= factor;
        factor *= p - kk;
    }
}

/* Python's float modulo (the sign of the divisor), as the numba kernel computed it. */
static double pymod(double x, double y) {
    double mod = fmod(x, y);
    if (mod != 0.0) {
        if ((y < 0) != (mod < 0)) mod += y;
    } else {
        mod = copysign(0.0, y);
    }
    return mod;
}

static double home(double t, double lo, double period) {
    if (period > 0.0) return lo + pymod(t - lo, period);
    return t;
}

/* Python's min(max(x, lo), hi). */
static double clamp(double x, double lo, double hi) {
    double m = (lo > x) ? lo : x;
    return (hi < m) ? hi : m;
}

static void bspline_surface(const Surface *s, double u, double v, double *out, Work *w) {
    int p = (int)s->ints[1], q = (int)s->ints[2];
    Py_ssize_t su = span(s->ku, p, s->nu, u);
    Py_ssize_t sv = span(s->kv, q, s->nv, v);
    int m = w->m;
    basis(s->ku, p, su, u, w->bu, w, 2);
    basis(s->kv, q, sv, v, w->bv, w, 2);
    memset(w->h, 0, 36 * sizeof(double));
    for (int i = 0; i <= p; i++) {
        Py_ssize_t row = su - p + i;
        for (int j = 0; j <= q; j++) {
            Py_ssize_t col = sv - q + j;
            for (int a = 0; a < 3; a++) {
                for (int b = 0; b < 3 - a; b++) {
                    double f = w->bu[a * m + i] * w->bv[b * m + j];
                    for (int c = 0; c < 4; c++) H(w, a, b, c) += f * PW(s, row, col, c);
                }
            }
        }
    }
    double w0 = H(w, 0, 0, 3), wu = H(w, 1, 0, 3), wv = H(w, 0, 1, 3);
    double wuu = H(w, 2, 0, 3), wuv = H(w, 1, 1, 3), wvv = H(w, 0, 2, 3);
    for (int c = 0; c < 3; c++) {
        double x = H(w, 0, 0, c) / w0;
        double x_u = (H(w, 1, 0, c) - wu * x) / w0;
        double x_v = (H(w, 0, 1, c) - wv * x) / w0;
        out[0 * 3 + c] = x;
        out[1 * 3 + c] = x_u;
        out[2 * 3 + c] = x_v;
        out[3 * 3 + c] = (H(w, 2, 0, c) - 2.0 * wu * x_u - wuu * x) / w0;
        out[4 * 3 + c] = (H(w, 1, 1, c) - wu * x_v - wv * x_u - wuv * x) / w0;
        out[5 * 3 + c] = (H(w, 0, 2, c) - 2.0 * wv * x_v - wvv * x) / w0;
    }
}

/* out[0] = S(u, v) alone: the line search needs no derivatives, and they cost most. */
static void bspline_point(const Surface *s, double u, double v, double *out, Work *w) {
    int p = (int)s->ints[1], q = (int)s->ints[2];
    Py_ssize_t su = span(s->ku, p, s->nu, u);
    Py_ssize_t sv = span(s->kv, q, s->nv, v);
    basis(s->ku, p, su, u, w->bu, w, 0);
    basis(s->kv, q, sv, v, w->bv, w, 0);
    double x = 0.0, y = 0.0, z = 0.0, ww = 0.0;
    for (int i = 0; i <= p; i++) {
        Py_ssize_t row = su - p + i;
        for (int j = 0; j <= q; j++) {
            double f = w->bu[i] * w->bv[j];
            Py_ssize_t col = sv - q + j;
            x += f * PW(s, row, col, 0);
            y += f * PW(s, row, col, 1);
            z += f * PW(s, row, col, 2);
            ww += f * PW(s, row, col, 3);
        }
    }
    out[0] = x / ww;
    out[1] = y / ww;
    out[2] = z / ww;
}

/* out (3, 3): C, C', C'' of the basis curve at t. */
static void curve(const Surface *s, double t, double *out, Work *w) {
    const double *vecs = s->vecs, *reals = s->reals;
    int64_t ckind = s->ints[3];
    if (ckind == CURVE_LINE) {
        for (int c = 0; c < 3; c++) {
            out[c] = vecs[4 * 3 + c] + t * vecs[2 * 3 + c];
            out[3 + c] = vecs[2 * 3 + c];
            out[6 + c] = 0.0;
        }
        return;
    }
    if (ckind == CURVE_CONIC) {
        double co = cos(t), si = sin(t);
        double ra = reals[0], rb = reals[1];
        for (int c = 0; c < 3; c++) {
            double x = ra * vecs[2 * 3 + c], y = rb * vecs[3 * 3 + c];
            out[c] = vecs[4 * 3 + c] + co * x + si * y;
            out[3 + c] = -si * x + co * y;
            out[6 + c] = -co * x - si * y;
        }
        return;
    }
    int deg = (int)s->ints[4];
    int m = w->m;
    Py_ssize_t sp = span(s->ku, deg, s->nu, t);
    basis(s->ku, deg, sp, t, w->bu, w, 2);
    double *h = w->h;  /* (3, 4), the first rows of the (3, 3, 4) scratch */
    memset(h, 0, 12 * sizeof(double));
    for (int i = 0; i <= deg; i++)
        for (int d = 0; d < 3; d++)
            for (int c = 0; c < 4; c++) h[d * 4 + c] += w->bu[d * m + i] * PW(s, sp - deg + i, 0, c);
    for (int c = 0; c < 3; c++) {
        double x = h[c] / h[3];
        double x1 = (h[4 + c] - h[4 + 3] * x) / h[3];
        out[c] = x;
        out[3 + c] = x1;
        out[6 + c] = (h[8 + c] - 2.0 * h[4 + 3] * x1 - h[8 + 3] * x) / h[3];
    }
}

/* out[row] = q turned by the angle (co, si) about the unit axis (Rodrigues). */
static void turn(const double *q, const double *axis, double co, double si, double *out, int row) {
    double along = q[0] * axis[0] + q[1] * axis[1] + q[2] * axis[2];
    double cx = axis[1] * q[2] - axis[2] * q[1];
    double cy = axis[2] * q[0] - axis[0] * q[2];
    double cz = axis[0] * q[1] - axis[1] * q[0];
    out[row * 3 + 0] = along * axis[0] + co * (q[0] - along * axis[0]) + si * cx;
    out[row * 3 + 1] = along * axis[1] + co * (q[1] - along * axis[1]) + si * cy;
    out[row * 3 + 2] = along * axis[2] + co * (q[2] - along * axis[2]) + si * cz;
}

/* out (6, 3): S, Su, Sv, Suu, Suv, Svv at (u, v). */
static void d2_at(const Surface *s, double u, double v, double *out, Work *w) {
    const double *vecs = s->vecs, *reals = s->reals;
    int64_t kind = s->ints[0];
    /* Knot vectors hold one period of a periodic direction (made non-periodic): wrap into it. */
    u = home(u, reals[4], reals[2]);
    v = home(v, reals[5], reals[3]);
    if (kind == BSPLINE) {
        bspline_surface(s, u, v, out, w);
        return;
    }
    double *c = w->c;
    if (kind == EXTRUSION) {  /* S = C(u) + v d */
        curve(s, u, c, w);
        for (int k = 0; k < 3; k++) {
            out[0 * 3 + k] = c[k] + v * vecs[3 + k];
            out[1 * 3 + k] = c[3 + k];
            out[2 * 3 + k] = vecs[3 + k];
            out[3 * 3 + k] = c[6 + k];
            out[4 * 3 + k] = 0.0;
            out[5 * 3 + k] = 0.0;
        }
        return;
    }
    /* Revolution: the basis curve's point at v turned by the angle u about the axis. */
    curve(s, v, c, w);
    const double *axis = vecs + 3;
    double co = cos(u), si = sin(u);
    double *q = w->q;
    for (int k = 0; k < 3; k++) q[k] = c[k] - vecs[k];
    turn(q, axis, co, si, out, 0);
    for (int k = 0; k < 3; k++) out[k] += vecs[k];
    /* d/du turns the radial part a quarter further: angle + pi/2, then + pi. */
    turn(q, axis, -si, co, out, 1);
    turn(q, axis, -co, -si, out, 3);
    double along = q[0] * axis[0] + q[1] * axis[1] + q[2] * axis[2];
    for (int k = 0; k < 3; k++) {
        out[1 * 3 + k] -= along * axis[k];
        out[3 * 3 + k] -= along * axis[k];
    }
    turn(c + 3, axis, co, si, out, 2);
    turn(c + 3, axis, -si, co, out, 4);
    double along1 = c[3] * axis[0] + c[4] * axis[1] + c[5] * axis[2];
    for (int k = 0; k < 3; k++) out[4 * 3 + k] -= along1 * axis[k];
    turn(c + 6, axis, co, si, out, 5);
}

/* out[0] = S(u, v); the other rows are left as they are for B-spline surfaces. */
static void point_at(const Surface *s, double u, double v, double *out, Work *w) {
    if (s->ints[0] == BSPLINE)
        bspline_point(s, home(u, s->reals[4], s->reals[2]), home(v, s->reals[5], s->reals[3]), out, w);
    else
        d2_at(s, u, v, out, w);
}

static double sq(const double *out, double px, double py, double pz) {
    double dx = out[0] - px, dy = out[1] - py, dz = out[2] - pz;
    return dx * dx + dy * dy + dz * dz;
}

/* Newton's method on the squared distance from (px, py, pz), from (u, v), within the
 * bounds: see prep.kernel.nurbs.project_many for the rules, and the comments below for
 * why each holds. Writes (u, v, squared distance); returns converged. */
static int newton(const Surface *s, double lo_u, double hi_u, double lo_v, double hi_v, double span_u,
                  double span_v, double px, double py, double pz, double *pu, double *pv, double *pf,
                  double tol, int64_t max_iter, double *cur, double *trial, Work *w) {
    double u = clamp(*pu, lo_u, hi_u);
    double v = clamp(*pv, lo_v, hi_v);
    d2_at(s, u, v, cur, w);
    double f = sq(cur, px, py, pz);
    int result = 0;
    for (int64_t it = 0; it < max_iter; it++) {
        double r0 = cur[0] - px, r1 = cur[1] - py, r2 = cur[2] - pz;
        double gu = r0 * cur[3] + r1 * cur[4] + r2 * cur[5];
        double gv = r0 * cur[6] + r1 * cur[7] + r2 * cur[8];
        double e = cur[3] * cur[3] + cur[4] * cur[4] + cur[5] * cur[5];
        double ff = cur[3] * cur[6] + cur[4] * cur[7] + cur[5] * cur[8];
        double g = cur[6] * cur[6] + cur[7] * cur[7] + cur[8] * cur[8];
        double h11 = e + r0 * cur[9] + r1 * cur[10] + r2 * cur[11];
        double h12 = ff + r0 * cur[12] + r1 * cur[13] + r2 * cur[14];
        double h22 = g + r0 * cur[15] + r1 * cur[16] + r2 * cur[17];
        int fix_u = (u <= lo_u && gu > 0.0) || (u >= hi_u && gu < 0.0);
        int fix_v = (v <= lo_v && gv > 0.0) || (v >= hi_v && gv < 0.0);
        /* At the foot r is normal to the surface (or the blocked parameter's bound holds
         * it): the angle between r and the tangent plane is below 1e-7 rad. A degenerate
         * derivative (a pole, a collapsed edge) makes the gradient vanish without a foot
         * there: never flat. */
        double rn = sqrt(f);
        int flat_u = fix_u || (e > 0.0 && fabs(gu) <= 1e-7 * sqrt(e) * rn);
        int flat_v = fix_v || (g > 0.0 && fabs(gv) <= 1e-7 * sqrt(g) * rn);
        if ((flat_u && flat_v) || rn <= tol) { result = 1; goto done; }
        int accepted = 0;
        double moved = 0.0;
        int clipped = 0;
        double nu = u, nv = v, fn = f;
        /* Newton (where the Hessian is positive definite), then Gauss-Newton (the metric
         * alone, a descent direction), then steepest descent: the first that descends. */
        for (int mode = 0; mode < 3; mode++) {
            double du = 0.0, dv = 0.0;
            if (mode == 2) {
                if (!fix_u && e > 0.0) du = -gu / e;
                if (!fix_v && g > 0.0) dv = -gv / g;
            } else if (fix_u) {
                double c = (mode == 0 && h22 > 0.0) ? h22 : g;
                dv = c > 0.0 ? -gv / c : 0.0;
            } else if (fix_v) {
                double c = (mode == 0 && h11 > 0.0) ? h11 : e;
                du = c > 0.0 ? -gu / c : 0.0;
            } else {
                double a11 = mode == 0 ? h11 : e, a12 = mode == 0 ? h12 : ff, a22 = mode == 0 ? h22 : g;
                double det = a11 * a22 - a12 * a12;
                if (mode == 0 && !(a11 > 0.0 && det > 1e-14 * e * g)) continue;
                if (det > 0.0) {
                    du = -(a22 * gu - a12 * gv) / det;
                    dv = -(a11 * gv - a12 * gu) / det;
                }
            }
            /* The closest point lies within 2 |r| of the current one: a longer step is cut
             * to that ball, so Newton cannot wander to another sheet. */
            double lx = cur[3] * du + cur[6] * dv, ly = cur[4] * du + cur[7] * dv, lz = cur[5] * du + cur[8] * dv;
            double lin = sqrt(lx * lx + ly * ly + lz * lz);
            /* A Newton or Gauss-Newton step shorter than tol is convergence, except where the
             * metric of a free direction is degenerate (a pole: Su = 0 makes the step vanish
             * without a foot there; gmsh/model1.igs reported 0.39 mm against 0.0006 mm). */
            int sound;
            if (fix_u) sound = g > 0.0;
            else if (fix_v) sound = e > 0.0;
            else sound = e > 0.0 && g > 0.0 && e * g - ff * ff > 1e-12 * e * g;
            if (mode < 2 && lin <= tol && sound) { result = 1; goto done; }
            if (lin > 2.0 * rn + tol) {
                du *= (2.0 * rn + tol) / lin;
                dv *= (2.0 * rn + tol) / lin;
            }
            /* Half a period at most: the sheet the guess is on. */
            du = clamp(du, -0.5 * span_u, 0.5 * span_u);
            dv = clamp(dv, -0.5 * span_v, 0.5 * span_v);
            if (!(du == du && dv == dv) || (du == 0.0 && dv == 0.0)) continue;
            double scale = 1.0;
            for (int half = 0; half < 40; half++) {
                nu = clamp(u + scale * du, lo_u, hi_u);
                nv = clamp(v + scale * dv, lo_v, hi_v);
                clipped = nu != u + scale * du || nv != v + scale * dv;
                point_at(s, nu, nv, trial, w);
                fn = sq(trial, px, py, pz);
                double mx = trial[0] - cur[0], my = trial[1] - cur[1], mz = trial[2] - cur[2];
                moved = sqrt(mx * mx + my * my + mz * mz);
                if (fn < f || moved <= 1e-3 * tol) {
                    accepted = fn < f;
                    break;
                }
                scale *= 0.5;
            }
            if (accepted) break;
        }
        if (!accepted) { result = 0; goto done; }  /* no direction descends, r not normal */
        u = nu; v = nv; f = fn;
        /* A short step is convergence only where no bound cut it. */
        if (moved <= tol && !clipped) { result = 1; goto done; }
        d2_at(s, u, v, cur, w);
    }
done:
    *pu = u;
    *pv = v;
    *pf = f;
    return result;
}

/* ---------------------------------------------------------------- argument checks */

static int need(Py_buffer *b, Py_ssize_t items, Py_ssize_t itemsize, const char *name) {
    if (b->len < items * itemsize) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, %zd needed", name, b->len, items * itemsize);
        return -1;
    }
    return 0;
}

/* The surface's buffers, checked against the sizes its ints say it has. */
static int surface_from(Surface *s, Py_buffer *ints, Py_buffer *ku, Py_buffer *kv, Py_buffer *pw, Py_ssize_t nu,
                        Py_ssize_t nv, Py_buffer *vecs, Py_buffer *reals) {
    if (need(ints, 5, 8, "ints") || need(vecs, 15, 8, "vecs") || need(reals, 6, 8, "reals")) return -1;
    const int64_t *iv = (const int64_t *)ints->buf;
    if (iv[0] < 0 || iv[0] > 2 || iv[1] < 0 || iv[2] < 0 || iv[4] < 0 || iv[1] > 64 || iv[2] > 64 || iv[4] > 64) {
        PyErr_SetString(PyExc_ValueError, "ints: unknown surface kind or degree");
        return -1;
    }
    if (nu < 1 || nv < 1 || need(pw, nu * nv * 4, 8, "poles")) return -1;
    if (iv[0] == BSPLINE) {
        if (nu <= iv[1] || nv <= iv[2]) {
            PyErr_SetString(PyExc_ValueError, "too few poles");
            return -1;
        }
        if (need(ku, nu + iv[1] + 1, 8, "knots_u") || need(kv, nv + iv[2] + 1, 8, "knots_v")) return -1;
    } else if (iv[3] == CURVE_BSPLINE) {
        if (nu <= iv[4]) {
            PyErr_SetString(PyExc_ValueError, "too few curve poles");
            return -1;
        }
        if (need(ku, nu + iv[4] + 1, 8, "curve knots")) return -1;
    }
    s->ints = iv;
    s->ku = (const double *)ku->buf;
    s->kv = (const double *)kv->buf;
    s->pw = (const double *)pw->buf;
    s->vecs = (const double *)vecs->buf;
    s->reals = (const double *)reals->buf;
    s->nu = nu;
    s->nv = nv;
    return 0;
}

/* d2_many(ints, ku, kv, pw, nu, nv, vecs, reals, uv, out): out (k, 6, 3) at uv (k, 2). */
static PyObject *py_d2_many(PyObject *self, PyObject *args) {
    Py_buffer ints, ku, kv, pw, vecs, reals, uv, out;
    Py_ssize_t nu, nv;
    if (!PyArg_ParseTuple(args, "y*y*y*y*nny*y*y*w*", &ints, &ku, &kv, &pw, &nu, &nv, &vecs, &reals, &uv, &out))
        return NULL;
    PyObject *result = NULL;
    Surface s;
    Work w;
    Py_ssize_t k = uv.len / (2 * 8);
    if (surface_from(&s, &ints, &ku, &kv, &pw, nu, nv, &vecs, &reals) || need(&out, k * 18, 8, "out")) goto end;
    if (work_init(&w, s.ints)) {
        PyErr_NoMemory();
        goto end;
    }
    const double *p = (const double *)uv.buf;
    double *o = (double *)out.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < k; i++) d2_at(&s, p[2 * i], p[2 * i + 1], o + 18 * i, &w);
    Py_END_ALLOW_THREADS
    work_free(&w);
    result = Py_None;
    Py_INCREF(result);
end:
    PyBuffer_Release(&ints); PyBuffer_Release(&ku); PyBuffer_Release(&kv); PyBuffer_Release(&pw);
    PyBuffer_Release(&vecs); PyBuffer_Release(&reals); PyBuffer_Release(&uv); PyBuffer_Release(&out);
    return result;
}

/* project_many(ints, ku, kv, pw, nu, nv, vecs, reals, bounds, points, guess, tol, max_iter,
 *              bound_ok, dist, foot, ok): see prep.kernel.nurbs.project_many. */
static PyObject *py_project_many(PyObject *self, PyObject *args) {
    Py_buffer ints, ku, kv, pw, vecs, reals, bounds, points, guess, dist, foot, ok;
    Py_ssize_t nu, nv;
    double tol;
    long long max_iter;
    int bound_ok;
    if (!PyArg_ParseTuple(args, "y*y*y*y*nny*y*y*y*y*dLpw*w*w*", &ints, &ku, &kv, &pw, &nu, &nv, &vecs, &reals,
                          &bounds, &points, &guess, &tol, &max_iter, &bound_ok, &dist, &foot, &ok))
        return NULL;
    PyObject *result = NULL;
    Surface s;
    Work w;
    Py_ssize_t k = points.len / (3 * 8);
    if (surface_from(&s, &ints, &ku, &kv, &pw, nu, nv, &vecs, &reals) || need(&bounds, 4, 8, "bounds")
        || need(&guess, 2 * k, 8, "guess") || need(&dist, k, 8, "dist") || need(&foot, 2 * k, 8, "foot")
        || need(&ok, k, 1, "ok"))
        goto end;
    if (work_init(&w, s.ints)) {
        PyErr_NoMemory();
        goto end;
    }
    const double *b = (const double *)bounds.buf, *pts = (const double *)points.buf, *gs = (const double *)guess.buf;
    double *dd = (double *)dist.buf, *fo = (double *)foot.buf;
    unsigned char *okb = (unsigned char *)ok.buf;
    Py_BEGIN_ALLOW_THREADS
    double cur[18], trial[18];
    memset(cur, 0, sizeof cur);
    memset(trial, 0, sizeof trial);
    double ulo = b[0], uhi = b[1], vlo = b[2], vhi = b[3];
    double span_u = s.reals[2] > 0 ? s.reals[2] : uhi - ulo;
    double span_v = s.reals[3] > 0 ? s.reals[3] : vhi - vlo;
    for (Py_ssize_t i = 0; i < k; i++) {
        double u = gs[2 * i], v = gs[2 * i + 1], f;
        int conv = newton(&s, ulo, uhi, vlo, vhi, span_u, span_v, pts[3 * i], pts[3 * i + 1], pts[3 * i + 2],
                          &u, &v, &f, tol, (int64_t)max_iter, cur, trial, &w);
        /* A foot in a corner of the bounds is left to OCCT's projector: from a poor guess
         * Newton stops there, blocked both ways, where the closest point lies across the
         * surface (U_Joint_2's fillets: 0.64 mm at the corner, 0.011 mm OCCT's search). */
        int on_u = u <= ulo || u >= uhi;
        int on_v = v <= vlo || v >= vhi;
        okb[i] = (unsigned char)(conv && !(on_u && on_v) && (bound_ok || !(on_u || on_v)));
        dd[i] = sqrt(f);
        fo[2 * i] = home(u, s.reals[4], s.reals[2]);
        fo[2 * i + 1] = home(v, s.reals[5], s.reals[3]);
    }
    Py_END_ALLOW_THREADS
    work_free(&w);
    result = Py_None;
    Py_INCREF(result);
end:
    PyBuffer_Release(&ints); PyBuffer_Release(&ku); PyBuffer_Release(&kv); PyBuffer_Release(&pw);
    PyBuffer_Release(&vecs); PyBuffer_Release(&reals); PyBuffer_Release(&bounds); PyBuffer_Release(&points);
    PyBuffer_Release(&guess); PyBuffer_Release(&dist); PyBuffer_Release(&foot); PyBuffer_Release(&ok);
    return result;
}

static PyMethodDef methods[] = {
    {"d2_many", py_d2_many, METH_VARARGS, "d2_many(ints, ku, kv, pw, nu, nv, vecs, reals, uv, out)"},
    {"project_many", py_project_many, METH_VARARGS,
     "project_many(ints, ku, kv, pw, nu, nv, vecs, reals, bounds, points, guess, tol, max_iter, bound_ok, "
     "dist, foot, ok)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_surfaces", "Compiled surface kernels (see _surfaces.c).",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__surfaces(void) { return PyModule_Create(&module); }
