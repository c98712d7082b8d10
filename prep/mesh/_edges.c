/* Compiled passes over one face's triangle mesh, for large meshes: its unique edges and
 * its Delaunay ties flipped canonically. The module `prep.mesh.edge_kernel` is the Python
 * face of this file (it checks and allocates the arrays, and says what each pass does).
 *
 * In:  triangles (m, 3) int64 over vertices 0..n-1; for the flips also (u, v) (n, 2)
 *      float64, ranks (n,) int64 and local positions (n, 3) float64 mm.
 * Out: edges (k, 2) int64 and the inverse (3m,) int64 (written into arrays the caller
 *      allocated; the edge count is returned); or the triangles with their ties flipped
 *      (in place).
 *
 * Why C and not numba (which this replaced, with the same arithmetic in the same order):
 * numba costs a worker about 0.9 s per process to import and load its cached code, and
 * its first compilation some 26 s per installation (see prep/kernel/_surfaces.c). Why by
 * hand at all: np.unique sorts all 3m keys (O(m log m)); bucketing the half-edges by
 * their lower vertex (a counting sort) leaves only each vertex's few higher neighbours to
 * order, O(m) in all, and the flips' numpy passes cost some 0.5 ms a face in array calls.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static int check_tris(const int64_t *tris, Py_ssize_t m, int64_t n) {
    for (Py_ssize_t i = 0; i < 3 * m; i++) {
        if (tris[i] < 0 || (n >= 0 && tris[i] >= n)) {
            PyErr_Format(PyExc_ValueError, "triangle vertex %lld out of range", (long long)tris[i]);
            return -1;
        }
    }
    return 0;
}

/* unique_edges(tris, edges, inverse) -> k: tris (m, 3); edges (3m, 2) and inverse (3m,)
 * filled, the first k rows of edges being the unique sorted (lo, hi) pairs. */
static PyObject *py_unique_edges(PyObject *self, PyObject *args) {
    Py_buffer tb, eb, ib;
    if (!PyArg_ParseTuple(args, "y*w*w*", &tb, &eb, &ib)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t m = tb.len / (3 * 8), h = 3 * m;
    const int64_t *tris = (const int64_t *)tb.buf;
    int64_t *edges = (int64_t *)eb.buf, *inverse = (int64_t *)ib.buf;
    if (eb.len < h * 2 * 8 || ib.len < h * 8) {
        PyErr_SetString(PyExc_ValueError, "unique_edges: output arrays too small");
        goto end;
    }
    if (check_tris(tris, m, -1)) goto end;
    int64_t *lo = malloc((size_t)(h ? h : 1) * sizeof(int64_t)), *hi = malloc((size_t)(h ? h : 1) * sizeof(int64_t));
    int64_t *bucket = malloc((size_t)(h ? h : 1) * sizeof(int64_t));
    int64_t *start = NULL, *fill = NULL;
    int64_t count = 0;
    int oom = lo == NULL || hi == NULL || bucket == NULL;
    if (!oom) {
        int64_t n = 0;
        for (Py_ssize_t i = 0; i < m; i++) {
            for (int j = 0; j < 3; j++) {
                int64_t a = tris[3 * i + j], b = tris[3 * i + (j + 1) % 3];
                Py_ssize_t k = 3 * i + j;
                if (a < b) { lo[k] = a; hi[k] = b; }
                else { lo[k] = b; hi[k] = a; }
                if (hi[k] + 1 > n) n = hi[k] + 1;
            }
        }
        start = calloc((size_t)n + 1, sizeof(int64_t));
        fill = malloc(((size_t)n + 1) * sizeof(int64_t));
        oom = start == NULL || fill == NULL;
        if (!oom) {
            Py_BEGIN_ALLOW_THREADS
            for (Py_ssize_t k = 0; k < h; k++) start[lo[k] + 1] += 1;
            for (int64_t v = 0; v < n; v++) start[v + 1] += start[v];
            memcpy(fill, start, (size_t)n * sizeof(int64_t));
            for (Py_ssize_t k = 0; k < h; k++) bucket[fill[lo[k]]++] = k;  /* grouped by lower vertex */
            for (int64_t v = 0; v < n; v++) {
                int64_t a = start[v], b = start[v + 1];
                /* Insertion sort of this vertex's half-edges by their higher vertex: a few
                 * each, a pole's fan the most. */
                for (int64_t x = a + 1; x < b; x++) {
                    int64_t key = bucket[x], y = x - 1;
                    while (y >= a && hi[bucket[y]] > hi[key]) {
                        bucket[y + 1] = bucket[y];
                        y--;
                    }
                    bucket[y + 1] = key;
                }
                int64_t last = -1;
                for (int64_t x = a; x < b; x++) {
                    int64_t k = bucket[x];
                    if (hi[k] != last) {
                        last = hi[k];
                        edges[2 * count] = v;
                        edges[2 * count + 1] = last;
                        count++;
                    }
                    inverse[k] = count - 1;
                }
            }
            Py_END_ALLOW_THREADS
        }
    }
    free(lo); free(hi); free(bucket); free(start); free(fill);
    if (oom) PyErr_NoMemory();
    else result = PyLong_FromLongLong((long long)count);
end:
    PyBuffer_Release(&tb); PyBuffer_Release(&eb); PyBuffer_Release(&ib);
    return result;
}

static int sign(double x) { return (x > 0.0) - (x < 0.0); }

static double uv_area(const double *uv, int64_t x, int64_t y, int64_t z) {
    double u1 = uv[2 * y] - uv[2 * x], v1 = uv[2 * y + 1] - uv[2 * x + 1];
    double u2 = uv[2 * z] - uv[2 * x], v2 = uv[2 * z + 1] - uv[2 * x + 1];
    return u1 * v2 - v1 * u2;
}

#define T(e, k) tris[3 * ((e) / 3) + ((e) % 3 + (k)) % 3]  /* vertex k after half-edge e's origin */

/* The half-edge a -> b (its index 3i + j), or -1: a scan of a's few half-edges. */
static int64_t find(const int64_t *tris, const int64_t *start, const int64_t *bucket, int64_t a, int64_t b) {
    for (int64_t x = start[a]; x < start[a + 1]; x++) {
        int64_t e = bucket[x];
        if (T(e, 1) == b) return e;
    }
    return -1;
}

typedef struct { int64_t key, index; } Keyed;

static int by_key(const void *p, const void *q) {
    const Keyed *a = p, *b = q;
    if (a->key != b->key) return a->key < b->key ? -1 : 1;
    return a->index < b->index ? -1 : (a->index > b->index);  /* a stable order, as mergesort's */
}

/* flip_ties(uv, tris, rank, q, passes, cocircular, length_tie): tris (t, 3) changed in
 * place; see prep.mesh.canonical.canonical_diagonals for what and why. */
static PyObject *py_flip_ties(PyObject *self, PyObject *args) {
    Py_buffer ub, tb, rb, qb;
    long long passes;
    double cocircular, length_tie;
    if (!PyArg_ParseTuple(args, "y*w*y*y*Ldd", &ub, &tb, &rb, &qb, &passes, &cocircular, &length_tie)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = ub.len / (2 * 8), t = tb.len / (3 * 8), h = 3 * t;
    const double *uv = (const double *)ub.buf, *q = (const double *)qb.buf;
    const int64_t *rank = (const int64_t *)rb.buf;
    int64_t *tris = (int64_t *)tb.buf;
    if (rb.len < n * 8 || qb.len < n * 3 * 8) {
        PyErr_SetString(PyExc_ValueError, "flip_ties: rank or positions shorter than uv");
        goto end;
    }
    if (check_tris(tris, t, n)) goto end;
    size_t hh = (size_t)(h ? h : 1);
    int64_t *start = malloc(((size_t)n + 1) * sizeof(int64_t)), *fill = malloc(((size_t)n + 1) * sizeof(int64_t));
    int64_t *bucket = malloc(hh * sizeof(int64_t)), *cand_h = malloc(hh * sizeof(int64_t));
    int64_t *cand_t = malloc(hh * sizeof(int64_t)), *prio = malloc(hh * sizeof(int64_t));
    int64_t *best = malloc((size_t)(t ? t : 1) * sizeof(int64_t)), *flips = malloc(hh * 6 * sizeof(int64_t));
    Keyed *order = malloc(hh * sizeof(Keyed));
    int oom = !start || !fill || !bucket || !cand_h || !cand_t || !prio || !best || !flips || !order;
    if (!oom) {
        Py_BEGIN_ALLOW_THREADS
        for (long long pass = 0; pass < passes; pass++) {
            /* Half-edges by their origin vertex (a counting sort), for the twin look-ups. */
            memset(start, 0, ((size_t)n + 1) * sizeof(int64_t));
            for (Py_ssize_t e = 0; e < h; e++) start[tris[e] + 1] += 1;
            for (Py_ssize_t v = 0; v < n; v++) start[v + 1] += start[v];
            memcpy(fill, start, (size_t)n * sizeof(int64_t));
            for (Py_ssize_t e = 0; e < h; e++) bucket[fill[tris[e]]++] = e;
            /* Candidates: (half-edge, twin) of interior edges, half from the lower rank. */
            int64_t m = 0;
            for (Py_ssize_t e = 0; e < h; e++) {
                int64_t a = T(e, 0), b = T(e, 1), c = T(e, 2);
                if (!(rank[a] < rank[b])) continue;
                int64_t tw = find(tris, start, bucket, b, a);
                if (tw < 0) continue;
                int64_t d = T(tw, 2);
                if (c == d) continue;
                int64_t lo = rank[c] < rank[d] ? rank[c] : rank[d], hi = rank[c] > rank[d] ? rank[c] : rank[d];
                double l_ab = 0.0, l_cd = 0.0;
                for (int x = 0; x < 3; x++) {
                    double dab = q[3 * a + x] - q[3 * b + x], dcd = q[3 * c + x] - q[3 * d + x];
                    l_ab += dab * dab;
                    l_cd += dcd * dcd;
                }
                int shorter = l_cd < l_ab * (1 - length_tie);
                int longer = l_cd > l_ab * (1 + length_tie);
                if (!(shorter || (!longer && (lo < rank[a] || (lo == rank[a] && hi < rank[b]))))) continue;
                /* Cocircular in (u, v), relative to the pair's size. */
                double ax = uv[2 * a] - uv[2 * d], ay = uv[2 * a + 1] - uv[2 * d + 1];
                double bx = uv[2 * b] - uv[2 * d], by = uv[2 * b + 1] - uv[2 * d + 1];
                double cx = uv[2 * c] - uv[2 * d], cy = uv[2 * c + 1] - uv[2 * d + 1];
                double a2 = ax * ax + ay * ay, b2 = bx * bx + by * by, c2 = cx * cx + cy * cy;
                double det = ax * (by * c2 - b2 * cy) - ay * (bx * c2 - b2 * cx) + a2 * (bx * cy - by * cx);
                double size = a2 > b2 ? a2 : b2;
                size = size > c2 ? size : c2;
                if (!(fabs(det) <= cocircular * size * size)) continue;
                if (find(tris, start, bucket, c, d) >= 0 || find(tris, start, bucket, d, c) >= 0) continue;
                int s0 = sign(uv_area(uv, a, b, c));
                if (s0 == 0 || sign(uv_area(uv, a, d, c)) != s0 || sign(uv_area(uv, d, b, c)) != s0
                    || sign(uv_area(uv, b, a, d)) != s0)
                    continue;
                cand_h[m] = e;
                cand_t[m] = tw;
                m++;
            }
            if (m == 0) break;
            /* An independent set: per triangle, only its candidate of lowest (rank a, rank b). */
            for (int64_t s = 0; s < m; s++) {
                int64_t e = cand_h[s];
                order[s].key = rank[T(e, 0)] * ((int64_t)n + 1) + rank[T(e, 1)];
                order[s].index = s;
            }
            qsort(order, (size_t)m, sizeof(Keyed), by_key);
            for (int64_t s = 0; s < m; s++) prio[order[s].index] = s;
            for (Py_ssize_t i = 0; i < t; i++) best[i] = m;
            for (int64_t s = 0; s < m; s++) {
                int64_t t1 = cand_h[s] / 3, t2 = cand_t[s] / 3;
                if (prio[s] < best[t1]) best[t1] = prio[s];
                if (prio[s] < best[t2]) best[t2] = prio[s];
            }
            int64_t f = 0;
            for (int64_t s = 0; s < m; s++) {
                int64_t e = cand_h[s], tw = cand_t[s], t1 = e / 3, t2 = tw / 3;
                if (best[t1] != prio[s] || best[t2] != prio[s]) continue;
                int64_t *fl = flips + 6 * f;
                fl[0] = t1; fl[1] = t2; fl[2] = T(e, 0); fl[3] = T(e, 1); fl[4] = T(e, 2); fl[5] = T(tw, 2);
                f++;
            }
            for (int64_t s = 0; s < f; s++) {
                int64_t *fl = flips + 6 * s;
                int64_t t1 = fl[0], t2 = fl[1], a = fl[2], b = fl[3], c = fl[4], d = fl[5];
                tris[3 * t1] = a; tris[3 * t1 + 1] = d; tris[3 * t1 + 2] = c;
                tris[3 * t2] = d; tris[3 * t2 + 1] = b; tris[3 * t2 + 2] = c;
            }
        }
        Py_END_ALLOW_THREADS
    }
    free(start); free(fill); free(bucket); free(cand_h); free(cand_t); free(prio); free(best); free(flips);
    free(order);
    if (oom) PyErr_NoMemory();
    else {
        result = Py_None;
        Py_INCREF(result);
    }
end:
    PyBuffer_Release(&ub); PyBuffer_Release(&tb); PyBuffer_Release(&rb); PyBuffer_Release(&qb);
    return result;
}

static PyMethodDef methods[] = {
    {"unique_edges", py_unique_edges, METH_VARARGS, "unique_edges(tris, edges, inverse) -> count"},
    {"flip_ties", py_flip_ties, METH_VARARGS, "flip_ties(uv, tris, rank, q, passes, cocircular, length_tie)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_edges", "Compiled mesh edge passes (see _edges.c).", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__edges(void) { return PyModule_Create(&module); }
