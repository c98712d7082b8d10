/* Compiled passes of the optimize stage (`prep.kernel.optimize`), whose numpy functions
 * stay as the reference and the fallback where this was not built:
 *   triangle_checks: per candidate triangle, what the stage checks (`_facing`,
 *     `min_angles_deg`, `_normal_spread_deg`, the (u, v) orientation), the same expressions
 *     (the dot products may sum in another order than numpy's einsum: equal to rounding);
 *   covered: the repair's search for the removed vertices under failing triangles
 *     (`_covered`), the same comparisons, so the same answer.
 *
 * In:  positions (n, 3) float64 mm, exact unit normals (n, 3) float64, (u, v) (n, 2)
 *      float64, triangles (t, 3) int64 over 0..n-1; for `covered` (u, v) points (k, 2).
 * Out: written into arrays the caller allocated: (t, 4) float64 per triangle, the dot of
 *      its geometric normal (unnormalised) with its corners' summed normals, its signed
 *      (u, v) area times 2, its smallest interior angle in degrees (0 for a degenerate
 *      one), the largest angle between two of its corner normals in degrees; or (k,)
 *      uint8 flags.
 *
 * Why compiled: the stage runs these on every candidate mesh meshoptimizer returns, some
 * thousand calls per file on faces of tens to thousands of triangles, where numpy's
 * per-call overhead is the cost: the checks took 0.48 s of a 1.81 s stage over seven
 * trade-off jobs (rim at 1 and 0.1 mm, cornetta and wrenchnut at 0.1, linkrods, 917_fusee
 * and U_Joint_2 at 0.3) in 4,000 calls, the search 0.27 s of the rim's 1.6 s at 0.01 mm.
 * No library of the stack has them: they read the face's exact normals and (u, v), which
 * a mesh library does not hold.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>

static const double RAD2DEG = 180.0 / 3.14159265358979323846;

static double dot3(const double *x, const double *y) { return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]; }

/* numpy's clip(nan_to_num(cos, nan=1.0), -1, 1): NaN (0/0) counts as a zero angle. */
static double clamp_cos(double c) {
    if (isnan(c)) return 1.0;
    if (c > 1.0) return 1.0;
    if (c < -1.0) return -1.0;
    return c;
}

/* -1 with a ValueError where one of the m indices is outside 0..n-1. */
static int check_indices(const int64_t *idx, Py_ssize_t m, Py_ssize_t n, const char *what) {
    for (Py_ssize_t i = 0; i < m; i++) {
        if (idx[i] < 0 || idx[i] >= n) {
            PyErr_Format(PyExc_ValueError, "%s %lld out of range", what, (long long)idx[i]);
            return -1;
        }
    }
    return 0;
}

/* triangle_checks(p, nor, uv, tris, out): see the file's head. */
static PyObject *py_triangle_checks(PyObject *self, PyObject *args) {
    Py_buffer pb, nb, ub, tb, ob;
    if (!PyArg_ParseTuple(args, "y*y*y*y*w*", &pb, &nb, &ub, &tb, &ob)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = pb.len / (3 * 8), t = tb.len / (3 * 8);
    const double *p = (const double *)pb.buf, *nor = (const double *)nb.buf, *uv = (const double *)ub.buf;
    const int64_t *tris = (const int64_t *)tb.buf;
    double *out = (double *)ob.buf;
    if (nb.len < n * 3 * 8 || ub.len < n * 2 * 8 || ob.len < t * 4 * 8) {
        PyErr_SetString(PyExc_ValueError, "triangle_checks: normals, uv or output too small");
        goto end;
    }
    if (check_indices(tris, 3 * t, n, "triangle vertex")) goto end;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < t; i++) {
        const int64_t ia = tris[3 * i], ib = tris[3 * i + 1], ic = tris[3 * i + 2];
        const double *a = p + 3 * ia, *b = p + 3 * ib, *c = p + 3 * ic;
        const double *na = nor + 3 * ia, *nb_ = nor + 3 * ib, *nc = nor + 3 * ic;
        double u[3], v[3], g[3], s[3], e[3][3], ln[3];
        for (int k = 0; k < 3; k++) {
            u[k] = b[k] - a[k];
            v[k] = c[k] - a[k];
            s[k] = na[k] + nb_[k] + nc[k];
            e[0][k] = b[k] - a[k];
            e[1][k] = c[k] - b[k];
            e[2][k] = a[k] - c[k];
        }
        g[0] = u[1] * v[2] - u[2] * v[1];
        g[1] = u[2] * v[0] - u[0] * v[2];
        g[2] = u[0] * v[1] - u[1] * v[0];
        double *o = out + 4 * i;
        o[0] = dot3(g, s);
        const double *ua = uv + 2 * ia, *ub_ = uv + 2 * ib, *uc = uv + 2 * ic;
        double d1u = ub_[0] - ua[0], d1v = ub_[1] - ua[1], d2u = uc[0] - ua[0], d2v = uc[1] - ua[1];
        o[1] = d1u * d2v - d1v * d2u;
        /* The angle at a vertex is between its two sides: at a between b - a and c - a =
         * -(a - c); the smallest angle is at the largest cosine. */
        for (int k = 0; k < 3; k++) ln[k] = sqrt(dot3(e[k], e[k]));
        static const int pairs[3][2] = {{0, 2}, {1, 0}, {2, 1}};
        double cmax = -1.0;
        for (int k = 0; k < 3; k++) {
            int x = pairs[k][0], y = pairs[k][1];
            double cs = clamp_cos(-dot3(e[x], e[y]) / (ln[x] * ln[y]));
            if (cs > cmax) cmax = cs;
        }
        o[2] = acos(cmax) * RAD2DEG;
        double c01 = dot3(na, nb_), c12 = dot3(nb_, nc), c20 = dot3(nc, na);
        double cmin;
        if (isnan(c01) || isnan(c12) || isnan(c20)) {
            cmin = NAN;  /* as numpy's minimum: a NaN normal fails no spread check */
        } else {
            cmin = c01 < c12 ? c01 : c12;
            if (c20 < cmin) cmin = c20;
            if (cmin > 1.0) cmin = 1.0;
            if (cmin < -1.0) cmin = -1.0;
        }
        o[3] = acos(cmin) * RAD2DEG;
    }
    Py_END_ALLOW_THREADS
    result = PyLong_FromSsize_t(t);
end:
    PyBuffer_Release(&pb);
    PyBuffer_Release(&nb);
    PyBuffer_Release(&ub);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&ob);
    return result;
}

/* covered(uv, tris, pts, srt, ax, out): out[j] = 1 where (u, v) point j (pts (k, 2))
 * lies in the (u, v) box of some triangle, widened by a tenth of its size on each side
 * (`prep.kernel.optimize._covered`, whose numpy path this is); srt (k,) int64: the points
 * in ascending order of coordinate ax (0 or 1), out (k,) uint8, zeroed by the caller. */
static PyObject *py_covered(PyObject *self, PyObject *args) {
    Py_buffer ub, tb, pb, sb, ob;
    int ax;
    if (!PyArg_ParseTuple(args, "y*y*y*y*iw*", &ub, &tb, &pb, &sb, &ax, &ob)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = ub.len / (2 * 8), t = tb.len / (3 * 8), k = pb.len / (2 * 8);
    const double *uv = (const double *)ub.buf, *pts = (const double *)pb.buf;
    const int64_t *tris = (const int64_t *)tb.buf, *srt = (const int64_t *)sb.buf;
    uint8_t *out = (uint8_t *)ob.buf;
    if ((ax != 0 && ax != 1) || sb.len < k * 8 || ob.len < k) {
        PyErr_SetString(PyExc_ValueError, "covered: bad axis, order or output size");
        goto end;
    }
    if (check_indices(tris, 3 * t, n, "triangle vertex")) goto end;
    if (check_indices(srt, k, k, "covered: order index")) goto end;
    Py_BEGIN_ALLOW_THREADS
    const int other = 1 - ax;
    for (Py_ssize_t i = 0; i < t; i++) {
        double lo[2], hi[2];
        int finite = 1;
        for (int d = 0; d < 2; d++) {
            double a = uv[2 * tris[3 * i] + d], b = uv[2 * tris[3 * i + 1] + d], c = uv[2 * tris[3 * i + 2] + d];
            if (!(isfinite(a) && isfinite(b) && isfinite(c))) finite = 0;
            double mn = a < b ? a : b, mx = a > b ? a : b;
            if (c < mn) mn = c;
            if (c > mx) mx = c;
            double pad = 0.1 * (mx - mn);
            lo[d] = mn - pad;
            hi[d] = mx + pad;
        }
        if (!finite) continue;  /* a box with a non-finite corner covers nothing */
        /* The first point at or above lo[ax] (numpy's searchsorted, side left), then on
         * while at or below hi[ax] (side right). A non-finite point (sorted last, never
         * at or below hi) is covered by nothing. */
        Py_ssize_t a = 0, b = k;
        while (a < b) {
            Py_ssize_t mid = a + (b - a) / 2;
            if (pts[2 * srt[mid] + ax] < lo[ax]) a = mid + 1;
            else b = mid;
        }
        for (Py_ssize_t x = a; x < k; x++) {
            const double *q = pts + 2 * srt[x];
            if (!(q[ax] <= hi[ax])) break;
            if (q[other] >= lo[other] && q[other] <= hi[other]) out[srt[x]] = 1;
        }
    }
    Py_END_ALLOW_THREADS
    result = PyLong_FromSsize_t(k);
end:
    PyBuffer_Release(&ub);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&pb);
    PyBuffer_Release(&sb);
    PyBuffer_Release(&ob);
    return result;
}

static PyMethodDef methods[] = {
    {"triangle_checks", py_triangle_checks, METH_VARARGS, "triangle_checks(p, nor, uv, tris, out) -> count"},
    {"covered", py_covered, METH_VARARGS, "covered(uv, tris, pts, srt, ax, out) -> count"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_checks",
                                    "The optimize stage's per-triangle checks (see _checks.c).", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__checks(void) { return PyModule_Create(&module); }
