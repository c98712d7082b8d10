/* Exact closest points on a triangle set, through a bounding-box hierarchy: branch and
 * bound, nearer child first. The module `prep.scene.instances` builds the hierarchy (numpy)
 * and calls this with it (`_Triangles.closest`).
 *
 * In:  points (k, 3) float64 mm; triangles (pieces) verts (m, 3, 3) float64 mm; per node
 *      lo, hi (N, 3) float64 mm, first child (N,) int64 (-1: a leaf; the second child is
 *      first + 1), start and count (N,) int64 into order (m,) int64.
 * Out: distance (k,) mm, triangle (k,) int64 (the lower index of equally near ones),
 *      closest point (k, 3) mm, written into arrays the caller allocated.
 *
 * Why C and not numba (which this replaced, with the same arithmetic in the same order):
 * numba's import and compiled-code loading cost a process about 0.9 s, its first
 * compilation seconds per installation; see prep/kernel/_surfaces.c.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>

#define STACK 256

/* The closest point to p on triangle tv (rows: corners): the plane's foot where it lies
 * inside, else the nearest point of the three edges (zero-area triangles are their edges). */
static void closest_on_triangle(double px, double py, double pz, const double *tv, double *q) {
    double ax = tv[0], ay = tv[1], az = tv[2];
    double ux = tv[3] - ax, uy = tv[4] - ay, uz = tv[5] - az;
    double vx = tv[6] - ax, vy = tv[7] - ay, vz = tv[8] - az;
    double wx = px - ax, wy = py - ay, wz = pz - az;
    double d00 = ux * ux + uy * uy + uz * uz;
    double d01 = ux * vx + uy * vy + uz * vz;
    double d11 = vx * vx + vy * vy + vz * vz;
    double d1 = ux * wx + uy * wy + uz * wz;
    double d2 = vx * wx + vy * wy + vz * wz;
    double den = d00 * d11 - d01 * d01;
    if (den > 1e-12 * d00 * d11 && den > 0.0) {
        double s = (d11 * d1 - d01 * d2) / den;
        double t = (d00 * d2 - d01 * d1) / den;
        if (s >= 0.0 && t >= 0.0 && s + t <= 1.0) {
            q[0] = ax + s * ux + t * vx;
            q[1] = ay + s * uy + t * vy;
            q[2] = az + s * uz + t * vz;
            return;
        }
    }
    double best = INFINITY, bx = ax, by = ay, bz = az;
    for (int e = 0; e < 3; e++) {
        const double *s0 = tv + 3 * e, *s1 = tv + 3 * ((e + 1) % 3);
        double sx = s0[0], sy = s0[1], sz = s0[2];
        double ex = s1[0] - sx, ey = s1[1] - sy, ez = s1[2] - sz;
        double ee = ex * ex + ey * ey + ez * ez;
        double f = 0.0;
        if (ee > 0.0) {
            double g = ((px - sx) * ex + (py - sy) * ey + (pz - sz) * ez) / ee;
            g = g > 0.0 ? g : 0.0;     /* Python's max(0.0, g) */
            f = g < 1.0 ? g : 1.0;     /* and min(1.0, .) */
        }
        double qx = sx + f * ex, qy = sy + f * ey, qz = sz + f * ez;
        double d = (qx - px) * (qx - px) + (qy - py) * (qy - py) + (qz - pz) * (qz - pz);
        if (d < best) {
            best = d;
            bx = qx;
            by = qy;
            bz = qz;
        }
    }
    q[0] = bx;
    q[1] = by;
    q[2] = bz;
}

static double max3(double a, double b, double c) {  /* Python's max(a, b, c) */
    double m = a;
    if (b > m) m = b;
    if (c > m) m = c;
    return m;
}

static double box_d2(double px, double py, double pz, const double *lo, const double *hi, int64_t nd) {
    double dx = max3(lo[3 * nd] - px, 0.0, px - hi[3 * nd]);
    double dy = max3(lo[3 * nd + 1] - py, 0.0, py - hi[3 * nd + 1]);
    double dz = max3(lo[3 * nd + 2] - pz, 0.0, pz - hi[3 * nd + 2]);
    return dx * dx + dy * dy + dz * dz;
}

/* closest(points, verts, lo, hi, child, start, count, order, dist, tri, foot) */
static PyObject *py_closest(PyObject *self, PyObject *args) {
    Py_buffer pb, vb, lob, hib, cb, sb, nb, ob, db, tb, fb;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*w*w*w*", &pb, &vb, &lob, &hib, &cb, &sb, &nb, &ob, &db, &tb, &fb))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t k = pb.len / 24, m = vb.len / 72, nodes = cb.len / 8;
    const double *points = pb.buf, *verts = vb.buf, *lo = lob.buf, *hi = hib.buf;
    const int64_t *child = cb.buf, *start = sb.buf, *count = nb.buf, *order = ob.buf;
    double *dist = db.buf, *foot = fb.buf;
    int64_t *tri = tb.buf;
    int bad = m < 1 || nodes < 1 || lob.len < nodes * 24 || hib.len < nodes * 24 || sb.len < nodes * 8
              || nb.len < nodes * 8 || ob.len < m * 8 || db.len < k * 8 || tb.len < k * 8 || fb.len < k * 24;
    for (Py_ssize_t i = 0; !bad && i < m; i++) bad = order[i] < 0 || order[i] >= m;
    for (Py_ssize_t i = 0; !bad && i < nodes; i++)
        bad = child[i] >= nodes - 1 || child[i] < -1 || (child[i] >= 0 && child[i] <= i) || start[i] < 0
              || count[i] < 0 || start[i] + count[i] > m;
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "closest: arrays do not make a hierarchy over the triangles");
        goto end;
    }
    int overflow = 0;
    Py_BEGIN_ALLOW_THREADS
    int64_t stack[STACK];
    double bound[STACK];
    int64_t bt = 0;
    double q[3];
    for (Py_ssize_t i = 0; i < k && !overflow; i++) {
        double px = points[3 * i], py = points[3 * i + 1], pz = points[3 * i + 2];
        /* Start from the previous point's triangle: samples come in mesh order, so it is
         * usually near, and a tight first bound prunes most of the tree. */
        closest_on_triangle(px, py, pz, verts + 9 * bt, q);
        double bx = q[0], by = q[1], bz = q[2];
        double best = (bx - px) * (bx - px) + (by - py) * (by - py) + (bz - pz) * (bz - pz);
        stack[0] = 0;
        bound[0] = box_d2(px, py, pz, lo, hi, 0);
        int top = 1;
        while (top > 0) {
            top--;
            int64_t nd = stack[top];
            if (bound[top] >= best) continue;
            int64_t c = child[nd];
            if (c < 0) {
                for (int64_t ii = start[nd]; ii < start[nd] + count[nd]; ii++) {
                    int64_t t = order[ii];
                    closest_on_triangle(px, py, pz, verts + 9 * t, q);
                    double d = (q[0] - px) * (q[0] - px) + (q[1] - py) * (q[1] - py) + (q[2] - pz) * (q[2] - pz);
                    if (d < best || (d == best && t < bt)) {  /* ties to the lower index: deterministic */
                        best = d;
                        bt = t;
                        bx = q[0];
                        by = q[1];
                        bz = q[2];
                    }
                }
                continue;
            }
            if (top + 2 > STACK) {
                overflow = 1;
                break;
            }
            double dl = box_d2(px, py, pz, lo, hi, c), dr = box_d2(px, py, pz, lo, hi, c + 1);
            int64_t near = c, far = c + 1;
            double dn = dl, df = dr;
            if (!(dl <= dr)) {
                near = c + 1;
                far = c;
                dn = dr;
                df = dl;
            }
            if (df < best) {
                stack[top] = far;
                bound[top] = df;
                top++;
            }
            if (dn < best) {
                stack[top] = near;
                bound[top] = dn;
                top++;
            }
        }
        dist[i] = sqrt(best);
        tri[i] = bt;
        foot[3 * i] = bx;
        foot[3 * i + 1] = by;
        foot[3 * i + 2] = bz;
    }
    Py_END_ALLOW_THREADS
    if (overflow) {
        PyErr_SetString(PyExc_ValueError, "closest: the hierarchy is deeper than the search stack");
        goto end;
    }
    result = Py_None;
    Py_INCREF(result);
end:
    PyBuffer_Release(&pb); PyBuffer_Release(&vb); PyBuffer_Release(&lob); PyBuffer_Release(&hib);
    PyBuffer_Release(&cb); PyBuffer_Release(&sb); PyBuffer_Release(&nb); PyBuffer_Release(&ob);
    PyBuffer_Release(&db); PyBuffer_Release(&tb); PyBuffer_Release(&fb);
    return result;
}

static PyMethodDef methods[] = {
    {"closest", py_closest, METH_VARARGS, "closest(points, verts, lo, hi, child, start, count, order, dist, tri, foot)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_closest", "Closest points on triangles (see _closest.c).", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__closest(void) { return PyModule_Create(&module); }
