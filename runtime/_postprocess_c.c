/* Compiled kernels of the post-processing searches (scan.runtime._postprocess_c).
 *
 * Built by setuptools as an optional extension; the numpy code in runtime/cleanup.py and
 * runtime/postprocess.py is the reference and the fallback. Arrays arrive through the buffer
 * protocol (no numpy headers); the Python wrappers check dtypes, shapes and contiguity.
 *
 * Floating point: every distance is computed with the operations, in the order, of the numpy
 * reference, and the build passes -ffp-contract=off so that no multiply-add is fused: results
 * are equal bit for bit.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Most cells of the dense grid of the radius search, per candidate (and a floor for few): a
 * wide or sparse cloud gets cells larger than the radius rather than a table much larger than
 * itself. */
#define CELLS_PER_CANDIDATE 4
#define MIN_CELLS 4096

typedef struct {
    double origin[3];
    double inv;     /* 1 / cell side */
    int64_t dims[3];
} Grid;

/* Cell of coordinate x on axis k, clamped to the grid. Monotone in x (each step is a correctly
 * rounded, monotone operation), which is all the search needs of it. */
static inline int64_t cell_of(const Grid *g, int k, double x) {
    double v = (x - g->origin[k]) * g->inv;
    if (!(v >= 0.0)) return 0; /* NaN too */
    if (v >= (double)(g->dims[k] - 1)) return g->dims[k] - 1;
    return (int64_t)v;
}

/* Coordinate k of candidate i: float32 or float64 storage, always read as float64 (exact). */
static inline double coord(const void *c, int wide, int64_t i, int k) {
    return wide ? ((const double *)c)[3 * i + k] : (double)((const float *)c)[3 * i + k];
}

static inline int64_t cell_index(const Grid *g, const void *c, int wide, int64_t i) {
    return (cell_of(g, 0, coord(c, wide, i, 0)) * g->dims[1] + cell_of(g, 1, coord(c, wide, i, 1))) * g->dims[2] +
           cell_of(g, 2, coord(c, wide, i, 2));
}

/* The rows of the candidates not strictly inside the box skip[0:3] .. skip[3:6], ascending, into
 * rows (room for nc); their bounding box into lo, hi. Returns how many. Branch-free: whether a
 * candidate is kept is unpredictable. */
static int64_t kept_rows(const void *c, int wide, int64_t nc, const double *skip, int32_t *rows, double *lo,
                         double *hi) {
    int64_t m = 0;
    if (wide) {
        const double *d = c;
        for (int64_t i = 0; i < nc; i++) {
            const double *w = d + 3 * i;
            int inside = (w[0] > skip[0]) & (w[0] < skip[3]) & (w[1] > skip[1]) & (w[1] < skip[4]) &
                         (w[2] > skip[2]) & (w[2] < skip[5]);
            rows[m] = (int32_t)i;
            m += !inside;
        }
    } else {
        const float *f = c;
        float s[6];
        for (int k = 0; k < 6; k++) s[k] = (float)skip[k]; /* exact: the caller gives float32 values */
        for (int64_t i = 0; i < nc; i++) {
            const float *w = f + 3 * i;
            int inside = (w[0] > s[0]) & (w[0] < s[3]) & (w[1] > s[1]) & (w[1] < s[4]) & (w[2] > s[2]) &
                         (w[2] < s[5]);
            rows[m] = (int32_t)i;
            m += !inside;
        }
    }
    for (int k = 0; k < 3; k++) {
        lo[k] = INFINITY;
        hi[k] = -INFINITY;
    }
    for (int64_t j = 0; j < m; j++) {
        for (int k = 0; k < 3; k++) {
            double v = coord(c, wide, rows[j], k);
            if (v < lo[k]) lo[k] = v;
            if (v > hi[k]) hi[k] = v;
        }
    }
    return m;
}

/* A grid over the box lo..hi with cells of side >= radius (doubled while it would have more than
 * `limit` cells) and one cell of margin on each side. */
static Grid make_grid(const double *lo, const double *hi, double radius, int64_t limit) {
    Grid g;
    double size = radius > 0.0 ? radius : 1e-6;
    for (;;) {
        double total = 1.0;
        for (int k = 0; k < 3; k++) {
            double d = floor((hi[k] - lo[k]) / size) + 3.0;
            total *= d;
            g.dims[k] = (int64_t)d;
        }
        if (total <= (double)limit) break;
        size *= 2.0;
        if (!isfinite(size)) { /* coordinates near the float64 limit: one cell, a brute force */
            g.dims[0] = g.dims[1] = g.dims[2] = 1;
            break;
        }
    }
    double margin = isfinite(size) ? size : 0.0;
    for (int k = 0; k < 3; k++) g.origin[k] = lo[k] - margin;
    g.inv = isfinite(size) ? 1.0 / size : 0.0;
    return g;
}

/* For each query (double[Q, 3]) the row of the nearest of the candidates rows[0..m) (ascending
 * rows of c, float32 or float64 [C, 3], `wide` for float64; lo, hi their bounding box) with
 * squared distance <= r2 (float64, ((dx*dx + dy*dy) + dz*dz)), the lowest row on ties, else -1.
 * The candidates are counting-sorted into a dense grid (make_grid); a query scans the cells its
 * radius box overlaps. The scratch memory is int32 and only what is used is touched: on these
 * sizes fresh pages cost more than the search. Returns 0, or -1 on memory failure. */
static int search_rows(const double *q, Py_ssize_t nq, const void *c, int wide, const int32_t *rows, int64_t m,
                       const double *lo, const double *hi, double radius, int64_t *out) {
    for (Py_ssize_t i = 0; i < nq; i++) out[i] = -1;
    if (nq == 0 || m == 0) return 0;
    int64_t limit = CELLS_PER_CANDIDATE * m + MIN_CELLS;
    if (limit > INT32_MAX - 1) limit = INT32_MAX - 1; /* cell indices are int32 */
    Grid g = make_grid(lo, hi, radius, limit);
    int64_t ncells = g.dims[0] * g.dims[1] * g.dims[2];
    int32_t *start = calloc((size_t)ncells + 1, sizeof(int32_t));
    int32_t *cell = malloc(sizeof(int32_t) * m);
    int32_t *order = malloc(sizeof(int32_t) * m);
    if (!start || !cell || !order) {
        free(start); free(cell); free(order);
        return -1;
    }
    for (int64_t j = 0; j < m; j++) {
        cell[j] = (int32_t)cell_index(&g, c, wide, rows[j]);
        start[cell[j] + 1]++;
    }
    for (int64_t k = 0; k < ncells; k++) start[k + 1] += start[k];
    for (int64_t j = 0; j < m; j++) order[start[cell[j]]++] = rows[j]; /* ascending within a cell */
    for (int64_t k = ncells; k > 0; k--) start[k] = start[k - 1];     /* back to each cell's first */
    start[0] = 0;
    double r2 = radius * radius, unit = g.inv > 0.0 ? 1.0 / g.inv : 0.0;
    for (Py_ssize_t i = 0; i < nq; i++) {
        const double *p = q + 3 * i;
        int64_t a[3], b[3];
        int outside = 0;
        for (int k = 0; k < 3; k++) {
            /* A margin far above the rounding of the distance: with cell_of monotone, a candidate
             * within the radius is never in a cell the box misses. */
            double eps = 1e-6 * unit + 1e-12 * fabs(p[k]);
            a[k] = cell_of(&g, k, (p[k] - radius) - eps);
            b[k] = cell_of(&g, k, (p[k] + radius) + eps);
            outside |= !(p[k] >= lo[k] - radius - eps && p[k] <= hi[k] + radius + eps);
        }
        if (outside) continue; /* farther than the radius from every candidate (NaN too) */
        double best = INFINITY;
        int64_t arg = -1;
        for (int64_t ix = a[0]; ix <= b[0]; ix++) {
            for (int64_t iy = a[1]; iy <= b[1]; iy++) {
                int64_t row0 = (ix * g.dims[1] + iy) * g.dims[2];
                for (int32_t j = start[row0 + a[2]]; j < start[row0 + b[2] + 1]; j++) {
                    int64_t r = order[j]; /* ascending within a cell, not across cells */
                    double dx = p[0] - coord(c, wide, r, 0), dy = p[1] - coord(c, wide, r, 1);
                    double dz = p[2] - coord(c, wide, r, 2);
                    double d2 = dx * dx + dy * dy;
                    d2 = d2 + dz * dz;
                    if (d2 < best || (d2 == best && r < arg)) {
                        best = d2;
                        arg = r;
                    }
                }
            }
        }
        if (arg >= 0 && best <= r2) out[i] = arg;
    }
    free(start); free(cell); free(order);
    return 0;
}

/* search_rows over the candidates (C of them) not strictly inside the box `skip`. */
static int radius_nearest_impl(const double *q, Py_ssize_t nq, const void *c, int wide, Py_ssize_t nc,
                               const double *skip, double radius, int64_t *out) {
    for (Py_ssize_t i = 0; i < nq; i++) out[i] = -1;
    if (nq == 0 || nc == 0) return 0;
    int32_t *rows = malloc(sizeof(int32_t) * nc);
    if (!rows) return -1;
    double lo[3], hi[3];
    int64_t m = kept_rows(c, wide, nc, skip, rows, lo, hi);
    int rc = search_rows(q, nq, c, wide, rows, m, lo, hi, radius, out);
    free(rows);
    return rc;
}

static PyObject *radius_nearest(PyObject *self, PyObject *args) {
    Py_buffer q, c, skip, out;
    double radius;
    int itemsize;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*iy*dw*", &q, &c, &itemsize, &skip, &radius, &out)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t row_bytes = 3 * (Py_ssize_t)itemsize;
    Py_ssize_t nq = q.len / (Py_ssize_t)(3 * sizeof(double)), nc = (itemsize == 4 || itemsize == 8) ? c.len / row_bytes : 0;
    if ((itemsize != 4 && itemsize != 8) || q.len != nq * (Py_ssize_t)(3 * sizeof(double)) ||
        c.len != nc * row_bytes || out.len != nq * (Py_ssize_t)sizeof(int64_t) || nc >= INT32_MAX ||
        skip.len != 6 * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "radius_nearest: expected float64[Q, 3], float32 or float64 "
                        "[C < 2^31, 3], float64[6], int64[Q]");
    } else if (!(radius >= 0.0) || !isfinite(radius)) {
        PyErr_SetString(PyExc_ValueError, "radius_nearest: the radius must be finite and >= 0");
    } else {
        int rc;
        Py_BEGIN_ALLOW_THREADS
        rc = radius_nearest_impl((const double *)q.buf, nq, c.buf, itemsize == 8, nc, (const double *)skip.buf,
                                 radius, (int64_t *)out.buf);
        Py_END_ALLOW_THREADS
        if (rc != 0) PyErr_NoMemory();
        else result = Py_NewRef(Py_None);
    }
    PyBuffer_Release(&q);
    PyBuffer_Release(&c);
    PyBuffer_Release(&skip);
    PyBuffer_Release(&out);
    return result;
}

/* The fed points (float32[F, ncol], x y z first) that are not one of the in-range rows, are
 * finite and lie within the radius of the box lo..hi (squared float64 gap ((gx*gx + gy*gy) +
 * gz*gz) <= radius**2) and have an in-range point (float32[M, 3], those strictly inside `skip` left
 * out) within the radius: their rows, ascending, into idx and the row of the nearest such point
 * (radius_nearest_impl) into near; *found says how many. Only what is written is touched. Returns
 * 0, -1 on memory failure, -2 when an in-range index lies outside 0..F-1. */
static int outside_nearest_impl(const float *fed, Py_ssize_t nf, Py_ssize_t ncol, const int64_t *in_range,
                                Py_ssize_t m, const float *points, const double *box, const double *skip,
                                double radius, int64_t *idx, int64_t *near, Py_ssize_t *found) {
    *found = 0;
    unsigned char *inside = calloc((size_t)nf + 1, 1);
    if (!inside) return -1;
    for (Py_ssize_t j = 0; j < m; j++) {
        if (in_range[j] < 0 || in_range[j] >= nf) {
            free(inside);
            return -2;
        }
        inside[in_range[j]] = 1;
    }
    Py_ssize_t nq = 0;
    for (Py_ssize_t i = 0; i < nf; i++) nq += !inside[i];
    int64_t *qrow = malloc(sizeof(int64_t) * (nq + 1)), *best = malloc(sizeof(int64_t) * (nq + 1));
    double *q = malloc(sizeof(double) * 3 * (nq + 1));
    if (!qrow || !best || !q) {
        free(inside); free(qrow); free(best); free(q);
        return -1;
    }
    double r2 = radius * radius;
    nq = 0;
    for (Py_ssize_t i = 0; i < nf; i++) {
        if (inside[i]) continue;
        const float *w = fed + ncol * i;
        double x[3] = {w[0], w[1], w[2]}, d2 = 0.0;
        if (!(isfinite(x[0]) && isfinite(x[1]) && isfinite(x[2]))) continue;
        for (int k = 0; k < 3; k++) {
            double g = fmax(fmax(box[k] - x[k], x[k] - box[3 + k]), 0.0);
            d2 = k == 0 ? g * g : d2 + g * g;
        }
        if (!(d2 <= r2)) continue;
        memcpy(q + 3 * nq, x, sizeof x);
        qrow[nq++] = i;
    }
    int rc = radius_nearest_impl(q, nq, points, 0, m, skip, radius, best);
    if (rc == 0) {
        Py_ssize_t k = 0;
        for (Py_ssize_t j = 0; j < nq; j++) {
            if (best[j] < 0) continue;
            idx[k] = qrow[j];
            near[k++] = best[j];
        }
        *found = k;
    }
    free(inside); free(qrow); free(best); free(q);
    return rc;
}

static PyObject *outside_nearest(PyObject *self, PyObject *args) {
    Py_buffer fed, in_range, points, box, skip, idx, near;
    Py_ssize_t ncol, found = 0;
    double radius;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*ny*y*y*y*dw*w*", &fed, &ncol, &in_range, &points, &box, &skip, &radius, &idx,
                          &near)) {
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t row = ncol * (Py_ssize_t)sizeof(float);
    Py_ssize_t nf = ncol >= 3 ? fed.len / row : 0, m = in_range.len / (Py_ssize_t)sizeof(int64_t);
    if (ncol < 3 || fed.len != nf * row || in_range.len != m * (Py_ssize_t)sizeof(int64_t) ||
        points.len != m * 3 * (Py_ssize_t)sizeof(float) || box.len != 6 * (Py_ssize_t)sizeof(double) ||
        skip.len != 6 * (Py_ssize_t)sizeof(double) || idx.len != nf * (Py_ssize_t)sizeof(int64_t) ||
        near.len != idx.len || m >= INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "outside_nearest: expected float32[F, ncol >= 3], int64[M], "
                        "float32[M < 2^31, 3], float64[6] twice, int64[F] twice");
    } else if (!(radius >= 0.0) || !isfinite(radius)) {
        PyErr_SetString(PyExc_ValueError, "outside_nearest: the radius must be finite and >= 0");
    } else {
        int rc;
        Py_BEGIN_ALLOW_THREADS
        rc = outside_nearest_impl(fed.buf, nf, ncol, in_range.buf, m, points.buf, box.buf, skip.buf, radius,
                                  idx.buf, near.buf, &found);
        Py_END_ALLOW_THREADS
        if (rc == -1) PyErr_NoMemory();
        else if (rc == -2) PyErr_SetString(PyExc_ValueError, "outside_nearest: an in-range index is out of bounds");
        else result = PyLong_FromSsize_t(found);
    }
    PyBuffer_Release(&fed);
    PyBuffer_Release(&in_range);
    PyBuffer_Release(&points);
    PyBuffer_Release(&box);
    PyBuffer_Release(&skip);
    PyBuffer_Release(&idx);
    PyBuffer_Release(&near);
    return result;
}

/* For each point (qx[i], qy[i]) the index of the nearest of the k centroids (cx, cy) by float32
 * squared distance (dx*dx + dy*dy), the lowest index on ties: numpy's blocked brute force and its
 * argmin, operation for operation. */
static void nearest_centroid_impl(const float *qx, const float *qy, Py_ssize_t n, const float *cx, const float *cy,
                                  Py_ssize_t k, int64_t *out) {
    for (Py_ssize_t i = 0; i < n; i++) {
        float x = qx[i], y = qy[i], best = INFINITY;
        int64_t arg = 0; /* numpy's argmin of a row of infinities (overflowed squares) is 0 too */
        for (Py_ssize_t j = 0; j < k; j++) {
            float dx = x - cx[j], dy = y - cy[j];
            float d = dx * dx;
            d = d + dy * dy;
            if (d < best) {
                best = d;
                arg = j;
            }
        }
        out[i] = arg;
    }
}

static PyObject *nearest_centroid(PyObject *self, PyObject *args) {
    Py_buffer qx, qy, cx, cy, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*w*", &qx, &qy, &cx, &cy, &out)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = qx.len / (Py_ssize_t)sizeof(float), k = cx.len / (Py_ssize_t)sizeof(float);
    if (qx.len != n * (Py_ssize_t)sizeof(float) || qy.len != qx.len || cx.len != k * (Py_ssize_t)sizeof(float) ||
        cy.len != cx.len || k == 0 || out.len != n * (Py_ssize_t)sizeof(int64_t)) {
        PyErr_SetString(PyExc_ValueError, "nearest_centroid: expected float32[P] twice, float32[K >= 1] twice, int64[P]");
    } else {
        Py_BEGIN_ALLOW_THREADS
        nearest_centroid_impl(qx.buf, qy.buf, n, cx.buf, cy.buf, k, out.buf);
        Py_END_ALLOW_THREADS
        result = Py_NewRef(Py_None);
    }
    PyBuffer_Release(&qx);
    PyBuffer_Release(&qy);
    PyBuffer_Release(&cx);
    PyBuffer_Release(&cy);
    PyBuffer_Release(&out);
    return result;
}

/* The per-point outputs of a scan of n points in one pass each: label words (uint32), classes and
 * instances (int64), confidences (float32); point kept[j] gets instance[j] << 16 | semantic[j] and
 * confidence[j], point fill[k] the class fill_cls[k] (instance 0, confidence 0), every other point
 * 0. Returns 0, or -1 when an index lies outside 0..n-1. */
static int assemble_impl(Py_ssize_t n, const int64_t *kept, const int64_t *semantic, const int32_t *instance,
                         const float *conf, Py_ssize_t m, const int64_t *fill, const int64_t *fill_cls, Py_ssize_t k,
                         uint32_t *labels, int64_t *sem_out, int64_t *inst_out, float *conf_out) {
    memset(labels, 0, sizeof(uint32_t) * n);
    memset(conf_out, 0, sizeof(float) * n);
    for (Py_ssize_t j = 0; j < m; j++) {
        if (kept[j] < 0 || kept[j] >= n) return -1;
        labels[kept[j]] = (uint32_t)instance[j] << 16 | (uint32_t)semantic[j];
        conf_out[kept[j]] = conf[j];
    }
    for (Py_ssize_t j = 0; j < k; j++) {
        if (fill[j] < 0 || fill[j] >= n) return -1;
        labels[fill[j]] = (uint32_t)fill_cls[j];
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        sem_out[i] = labels[i] & 0xFFFF;
        inst_out[i] = labels[i] >> 16;
    }
    return 0;
}

static PyObject *assemble(PyObject *self, PyObject *args) {
    Py_buffer b[10];
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*w*w*w*w*", &b[0], &b[1], &b[2], &b[3], &b[4], &b[5], &b[6], &b[7],
                          &b[8], &b[9])) {
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t m = b[0].len / 8, k = b[4].len / 8, n = b[6].len / 4;
    if (b[0].len != m * 8 || b[1].len != m * 8 || b[2].len != m * 4 || b[3].len != m * 4 || b[4].len != k * 8 ||
        b[5].len != k * 8 || b[6].len != n * 4 || b[7].len != n * 8 || b[8].len != n * 8 || b[9].len != n * 4) {
        PyErr_SetString(PyExc_ValueError, "assemble: expected int64[M], int64[M], int32[M], float32[M], int64[K] "
                        "twice, then uint32[N], int64[N] twice, float32[N]");
    } else {
        int rc;
        Py_BEGIN_ALLOW_THREADS
        rc = assemble_impl(n, b[0].buf, b[1].buf, b[2].buf, b[3].buf, m, b[4].buf, b[5].buf, k, b[6].buf, b[7].buf,
                           b[8].buf, b[9].buf);
        Py_END_ALLOW_THREADS
        if (rc != 0) PyErr_SetString(PyExc_ValueError, "assemble: a point index is out of bounds");
        else result = Py_NewRef(Py_None);
    }
    for (int i = 0; i < 10; i++) PyBuffer_Release(&b[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"radius_nearest", radius_nearest, METH_VARARGS,
     "radius_nearest(queries, candidates, itemsize, skip, radius, out): for each query (float64[Q, 3])\n"
     "the row of the nearest candidate (float32 or float64 [C, 3], itemsize 4 or 8; those strictly\n"
     "inside the box skip = float64[lo_x, lo_y, lo_z, hi_x, hi_y, hi_z] left out) within `radius`\n"
     "(squared float64 distance <= radius**2), the lowest row on ties, else -1, written to out\n"
     "(int64[Q])."},
    {"outside_nearest", outside_nearest, METH_VARARGS,
     "outside_nearest(fed, ncol, in_range, points, box, skip, radius, idx, near) -> K: the fed points\n"
     "(float32[F, ncol]) outside the in-range rows (int64[M]), finite, within `radius` of the box\n"
     "(float64[6]: lo, hi) and of an in-range point (float32[M, 3], those strictly inside `skip` left\n"
     "out): their rows into idx[:K] (int64[F]), ascending, and the nearest in-range rows into near[:K]."},
    {"assemble", assemble, METH_VARARGS,
     "assemble(kept, semantic, instance, confidence, fill, fill_cls, labels, sem_out, inst_out, conf_out):\n"
     "the per-point outputs of a scan (uint32, int64, int64, float32 [N], written) from its in-range\n"
     "points (int64 rows, int64 classes, int32 instances, float32 confidences [M]) and the filled\n"
     "out-of-range points (int64 rows and classes [K]); every other point gets 0."},
    {"nearest_centroid", nearest_centroid, METH_VARARGS,
     "nearest_centroid(qx, qy, cx, cy, out): for each point (float32[P] x and y) the index of the\n"
     "nearest centroid (float32[K] x and y, K >= 1) by float32 squared distance, the lowest on ties,\n"
     "written to out (int64[P])."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_postprocess_c",
                                    "Compiled kernels of the post-processing searches.", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__postprocess_c(void) { return PyModule_Create(&module); }
