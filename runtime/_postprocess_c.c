/* Compiled kernels of the post-processing searches and the ground check (scan.runtime._postprocess_c):
 * the module, its scratch arena and the searches here, the ground check in postprocess_ground.c,
 * the centroid cells and the input summary in postprocess_cells.c, the classes, grouping, filter
 * and per-point outputs in postprocess_instances.c (declarations: postprocess_c.h).
 *
 * Built by setuptools as an optional extension; the numpy code in runtime/cleanup.py,
 * runtime/postprocess.py and runtime/sensor_frame.py is the reference and the fallback. Arrays
 * arrive through the buffer protocol (no numpy headers); the Python wrappers check dtypes, shapes
 * and contiguity.
 *
 * Floating point: every distance is computed with the operations, in the order, of the numpy
 * reference, and the build passes -ffp-contract=off so that no multiply-add is fused: results
 * are equal bit for bit. The ground check's plane fits solve their normal equations by hand
 * rather than through LAPACK: its height agrees with numpy's to rounding (1e-12 m), and every
 * point it selects on the way (ring, sector, height bin, band) is numpy's.
 */
#include "postprocess_c.h"
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

/* Scratch memory of one kernel call. Fresh pages cost a fault each (microseconds on a virtual
 * machine), more than the searches on these sizes, and the allocator hands freshly mapped pages to
 * every large request once it has returned its last ones: so a call carves its scratch from one
 * arena the module keeps (grown to the most a call needed, never more), and a call that finds it
 * taken (another thread) or too small takes fresh memory for what does not fit. The arena is
 * claimed and given back with the GIL held, so no two calls share it. */


static char *arena;
static size_t arena_cap;
static int arena_taken;

void scratch_begin(Scratch *s) { /* with the GIL */
    memset(s, 0, sizeof *s);
    if (!arena_taken) {
        arena_taken = s->owned = 1;
        s->base = arena;
        s->cap = arena_cap;
    }
}

/* n bytes (zeroed when `zero`), 64-byte aligned; NULL on memory failure. */
void *scratch_get(Scratch *s, size_t n, int zero) {
    n = n ? (n + 63) & ~(size_t)63 : 64; /* never NULL for an empty request */
    s->need += n;
    void *p;
    if (s->used + n <= s->cap) {
        p = s->base + s->used;
        s->used += n;
        if (zero) memset(p, 0, n);
        return p;
    }
    if (s->n_extra == SCRATCH_EXTRA) return NULL;
    p = zero ? calloc(n, 1) : malloc(n);
    if (p) s->extra[s->n_extra++] = p;
    return p;
}

/* The most the arena keeps (bytes): a call on a larger scan takes fresh memory for the rest. */
#define ARENA_MAX ((size_t)16 << 20)

void scratch_end(Scratch *s) { /* with the GIL */
    for (int i = 0; i < s->n_extra; i++) free(s->extra[i]);
    if (!s->owned) return;
    if (s->need > arena_cap && s->need <= ARENA_MAX) { /* the next call fits */
        char *grown = malloc(s->need);
        if (grown) {
            free(arena);
            arena = grown;
            arena_cap = s->need;
        }
    }
    arena_taken = 0;
}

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

/* cell_index of the candidates rows[0..m) into cell. With SSE2 two at a time in float64 lanes:
 * the clamp as max(v, 0) (a NaN gives 0) and min(v, dims - 1), then truncation, which is cell_of's
 * value for every input; the linear cell from exact float64 products (cells < 2^31). */
static void grid_cells(const Grid *g, const void *c, int wide, const int32_t *rows, int64_t m, int32_t *cell) {
    int64_t j = 0;
#if defined(__SSE2__)
    __m128d zero = _mm_setzero_pd(), inv = _mm_set1_pd(g->inv), org[3], top[3];
    for (int k = 0; k < 3; k++) {
        org[k] = _mm_set1_pd(g->origin[k]);
        top[k] = _mm_set1_pd((double)(g->dims[k] - 1));
    }
    __m128d d1 = _mm_set1_pd((double)g->dims[1]), d2 = _mm_set1_pd((double)g->dims[2]);
    for (; j + 2 <= m; j += 2) {
        __m128d t[3];
        for (int k = 0; k < 3; k++) {
            __m128d x = _mm_set_pd(coord(c, wide, rows[j + 1], k), coord(c, wide, rows[j], k));
            __m128d v = _mm_min_pd(_mm_max_pd(_mm_mul_pd(_mm_sub_pd(x, org[k]), inv), zero), top[k]);
            t[k] = _mm_cvtepi32_pd(_mm_cvttpd_epi32(v));
        }
        __m128i lin = _mm_cvttpd_epi32(_mm_add_pd(_mm_mul_pd(_mm_add_pd(_mm_mul_pd(t[0], d1), t[1]), d2), t[2]));
        cell[j] = _mm_cvtsi128_si32(lin);
        cell[j + 1] = _mm_cvtsi128_si32(_mm_shuffle_epi32(lin, 1));
    }
#endif
    for (; j < m; j++) cell[j] = (int32_t)cell_index(g, c, wide, rows[j]);
}

/* The rows of the float32 candidates (f[3 * nc]) not strictly inside the box b[0:3] .. b[3:6]
 * into rows, ascending; returns how many. A NaN coordinate fails every test, so its row is kept.
 * With SSE2, four candidates (twelve floats: three vectors whose lanes cycle x, y, z) are tested
 * at once, and their kept rows are written by one store from a table of the 16 masks; rows needs
 * room for nc + 3. */
#if defined(__SSE2__)
static int64_t outside_box_rows(const float *f, int64_t nc, const float *b, int32_t *rows) {
    static const int32_t pick[16][4] = { /* mask -> the lanes it keeps, packed to the front */
        {0, 0, 0, 0}, {0, 0, 0, 0}, {1, 0, 0, 0}, {0, 1, 0, 0}, {2, 0, 0, 0}, {0, 2, 0, 0}, {1, 2, 0, 0}, {0, 1, 2, 0},
        {3, 0, 0, 0}, {0, 3, 0, 0}, {1, 3, 0, 0}, {0, 1, 3, 0}, {2, 3, 0, 0}, {0, 2, 3, 0}, {1, 2, 3, 0}, {0, 1, 2, 3}};
    __m128 lo[3], hi[3];
    for (int v = 0; v < 3; v++) { /* lane l of vector v holds coordinate (4 v + l) % 3 */
        lo[v] = _mm_setr_ps(b[(4 * v) % 3], b[(4 * v + 1) % 3], b[(4 * v + 2) % 3], b[(4 * v + 3) % 3]);
        hi[v] = _mm_setr_ps(b[3 + (4 * v) % 3], b[3 + (4 * v + 1) % 3], b[3 + (4 * v + 2) % 3],
                            b[3 + (4 * v + 3) % 3]);
    }
    int64_t m = 0, i = 0;
    for (; i + 4 <= nc; i += 4) {
        unsigned w = 0;
        for (int v = 0; v < 3; v++) {
            __m128 x = _mm_loadu_ps(f + 3 * i + 4 * v);
            __m128 in = _mm_and_ps(_mm_cmpgt_ps(x, lo[v]), _mm_cmplt_ps(x, hi[v]));
            w |= (unsigned)_mm_movemask_ps(in) << (4 * v);
        }
        unsigned t = w & w >> 1 & w >> 2; /* bit 3 p: all three coordinates of candidate p inside */
        unsigned inside = (t & 1) | (t >> 2 & 2) | (t >> 4 & 4) | (t >> 6 & 8), keep = ~inside & 15;
        __m128i r = _mm_add_epi32(_mm_set1_epi32((int32_t)i), _mm_loadu_si128((const __m128i *)pick[keep]));
        _mm_storeu_si128((__m128i *)(rows + m), r);
        m += (keep & 1) + (keep >> 1 & 1) + (keep >> 2 & 1) + (keep >> 3);
    }
    for (; i < nc; i++) {
        const float *w = f + 3 * i;
        rows[m] = (int32_t)i;
        m += !((w[0] > b[0]) & (w[0] < b[3]) & (w[1] > b[1]) & (w[1] < b[4]) & (w[2] > b[2]) & (w[2] < b[5]));
    }
    return m;
}
#else
static int64_t outside_box_rows(const float *f, int64_t nc, const float *b, int32_t *rows) {
    int64_t m = 0;
    for (int64_t i = 0; i < nc; i++) {
        const float *w = f + 3 * i;
        rows[m] = (int32_t)i;
        m += !((w[0] > b[0]) & (w[0] < b[3]) & (w[1] > b[1]) & (w[1] < b[4]) & (w[2] > b[2]) & (w[2] < b[5]));
    }
    return m;
}
#endif

/* The rows of the candidates not strictly inside the box skip[0:3] .. skip[3:6], ascending, into
 * rows (room for nc + 3); their bounding box into lo, hi. Returns how many. Branch-free: whether
 * a candidate is kept is unpredictable. */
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
        float b[6];
        for (int k = 0; k < 6; k++) b[k] = (float)skip[k]; /* exact: the caller gives float32 values */
        m = outside_box_rows(c, nc, b, rows);
    }
    double l0 = INFINITY, l1 = INFINITY, l2 = INFINITY, h0 = -INFINITY, h1 = -INFINITY, h2 = -INFINITY;
    for (int64_t j = 0; j < m; j++) { /* selects, not branches; NaN left out */
        double x = coord(c, wide, rows[j], 0), y = coord(c, wide, rows[j], 1), z = coord(c, wide, rows[j], 2);
        l0 = x < l0 ? x : l0;
        h0 = x > h0 ? x : h0;
        l1 = y < l1 ? y : l1;
        h1 = y > h1 ? y : h1;
        l2 = z < l2 ? z : l2;
        h2 = z > h2 ? z : h2;
    }
    lo[0] = l0, lo[1] = l1, lo[2] = l2, hi[0] = h0, hi[1] = h1, hi[2] = h2;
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
 * radius box overlaps. With labels (qlab[Q] of the queries, clab by candidate row; NULL: none) a
 * query only sees the candidates of its own label. The scratch memory is int32 and only what is
 * used is touched: on these sizes fresh pages cost more than the search. Returns 0, or -1 on
 * memory failure. */
static int search_rows(const double *q, Py_ssize_t nq, const void *c, int wide, const int32_t *rows, int64_t m,
                       const double *lo, const double *hi, double radius, const int64_t *qlab,
                       const int64_t *clab, int64_t *out, Scratch *s) {
    for (Py_ssize_t i = 0; i < nq; i++) out[i] = -1;
    if (nq == 0 || m == 0) return 0;
    int64_t limit = CELLS_PER_CANDIDATE * m + MIN_CELLS;
    if (limit > INT32_MAX - 1) limit = INT32_MAX - 1; /* cell indices are int32 */
    Grid g = make_grid(lo, hi, radius, limit);
    int64_t ncells = g.dims[0] * g.dims[1] * g.dims[2];
    int32_t *start = scratch_get(s, sizeof(int32_t) * ((size_t)ncells + 2), 1);
    int32_t *cell = scratch_get(s, sizeof(int32_t) * m, 0);
    int32_t *order = scratch_get(s, sizeof(int32_t) * m, 0);
    if (!start || !cell || !order) return -1;
    /* Counts at start[cell + 2], their running sum from there: start[cell + 1] is then the cell's
     * first slot, and the fill moves it to the next cell's first, so start[cell] .. start[cell + 1]
     * ends as the cell's slots. */
    grid_cells(&g, c, wide, rows, m, cell);
    for (int64_t j = 0; j < m; j++) start[cell[j] + 2]++;
    for (int64_t k = 2; k <= ncells; k++) start[k] += start[k - 1];
    for (int64_t j = 0; j < m; j++) order[start[cell[j] + 1]++] = rows[j]; /* ascending within a cell */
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
                    if (qlab && clab[r] != qlab[i]) continue;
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
    return 0;
}

/* search_rows over the candidates (C of them) not strictly inside the box `skip`. */
static int radius_nearest_impl(const double *q, Py_ssize_t nq, const void *c, int wide, Py_ssize_t nc,
                               const double *skip, double radius, int64_t *out, Scratch *s) {
    for (Py_ssize_t i = 0; i < nq; i++) out[i] = -1;
    if (nq == 0 || nc == 0) return 0;
    int32_t *rows = scratch_get(s, sizeof(int32_t) * (nc + 3), 0);
    if (!rows) return -1;
    double lo[3], hi[3];
    int64_t m = kept_rows(c, wide, nc, skip, rows, lo, hi);
    return search_rows(q, nq, c, wide, rows, m, lo, hi, radius, NULL, NULL, out, s);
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
        Scratch s;
        scratch_begin(&s);
        Py_BEGIN_ALLOW_THREADS
        rc = radius_nearest_impl((const double *)q.buf, nq, c.buf, itemsize == 8, nc, (const double *)skip.buf,
                                 radius, (int64_t *)out.buf, &s);
        Py_END_ALLOW_THREADS
        scratch_end(&s);
        if (rc != 0) PyErr_NoMemory();
        else result = Py_NewRef(Py_None);
    }
    PyBuffer_Release(&q);
    PyBuffer_Release(&c);
    PyBuffer_Release(&skip);
    PyBuffer_Release(&out);
    return result;
}

/* For each dropped point (rows drop[D] of xyz, float32[N, 3]) the row of the nearest kept point
 * (rows kept[K]) of the same class (label[N]) within the radius, the lowest row on ties, else -1,
 * into out[D]: cleanup._join_targets' per-class radius searches as one search over one grid.
 * Returns 0, -1 on memory failure, -2 when a row lies outside 0..N-1. */
int join_nearest_impl(const float *xyz, Py_ssize_t n, const int64_t *drop, Py_ssize_t nd, const int64_t *kept,
                      Py_ssize_t nk, const int64_t *label, double radius, int64_t *out, Scratch *s) {
    for (Py_ssize_t i = 0; i < nd; i++) {
        out[i] = -1;
        if (drop[i] < 0 || drop[i] >= n) return -2;
    }
    for (Py_ssize_t j = 0; j < nk; j++) {
        if (kept[j] < 0 || kept[j] >= n) return -2;
    }
    if (nd == 0 || nk == 0) return 0;
    double *q = scratch_get(s, sizeof(double) * 3 * nd, 0);
    int64_t *qlab = scratch_get(s, sizeof(int64_t) * nd, 0);
    int32_t *rows = scratch_get(s, sizeof(int32_t) * nk, 0);
    if (!q || !qlab || !rows) return -1;
    for (Py_ssize_t i = 0; i < nd; i++) {
        for (int k = 0; k < 3; k++) q[3 * i + k] = (double)xyz[3 * drop[i] + k];
        qlab[i] = label[drop[i]];
    }
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (Py_ssize_t j = 0; j < nk; j++) {
        rows[j] = (int32_t)kept[j];
        for (int k = 0; k < 3; k++) { /* selects, not branches */
            double v = (double)xyz[3 * kept[j] + k];
            lo[k] = v < lo[k] ? v : lo[k];
            hi[k] = v > hi[k] ? v : hi[k];
        }
    }
    return search_rows(q, nd, xyz, 0, rows, nk, lo, hi, radius, qlab, label, out, s);
}

static PyObject *join_nearest(PyObject *self, PyObject *args) {
    Py_buffer xyz, drop, kept, label, out;
    double radius;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*dw*", &xyz, &drop, &kept, &label, &radius, &out)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = xyz.len / (Py_ssize_t)(3 * sizeof(float)), nd = drop.len / (Py_ssize_t)sizeof(int64_t);
    Py_ssize_t nk = kept.len / (Py_ssize_t)sizeof(int64_t);
    if (xyz.len != n * (Py_ssize_t)(3 * sizeof(float)) || n >= INT32_MAX ||
        drop.len != nd * (Py_ssize_t)sizeof(int64_t) || kept.len != nk * (Py_ssize_t)sizeof(int64_t) ||
        label.len != n * (Py_ssize_t)sizeof(int64_t) || out.len != drop.len) {
        PyErr_SetString(PyExc_ValueError, "join_nearest: expected float32[N < 2^31, 3], int64[D], int64[K], "
                        "int64[N], int64[D]");
    } else if (!(radius >= 0.0) || !isfinite(radius)) {
        PyErr_SetString(PyExc_ValueError, "join_nearest: the radius must be finite and >= 0");
    } else {
        int rc;
        Scratch s;
        scratch_begin(&s);
        Py_BEGIN_ALLOW_THREADS
        rc = join_nearest_impl(xyz.buf, n, drop.buf, nd, kept.buf, nk, label.buf, radius, out.buf, &s);
        Py_END_ALLOW_THREADS
        scratch_end(&s);
        if (rc == -1) PyErr_NoMemory();
        else if (rc == -2) PyErr_SetString(PyExc_ValueError, "join_nearest: a row is out of bounds");
        else result = Py_NewRef(Py_None);
    }
    PyBuffer_Release(&xyz);
    PyBuffer_Release(&drop);
    PyBuffer_Release(&kept);
    PyBuffer_Release(&label);
    PyBuffer_Release(&out);
    return result;
}

/* Appends fed row i to the queries (q, qrow at *nq) when it is finite and its squared float64 gap
 * to the box ((gx*gx + gy*gy) + gz*gz) is at most r2. */
static inline void add_query(const float *fed, Py_ssize_t ncol, Py_ssize_t i, const double *box, double r2, double *q,
                             int64_t *qrow, Py_ssize_t *nq) {
    const float *w = fed + ncol * i;
    double x[3] = {w[0], w[1], w[2]}, d2 = 0.0;
    if (!(isfinite(x[0]) && isfinite(x[1]) && isfinite(x[2]))) return;
    for (int k = 0; k < 3; k++) {
        double a = box[k] - x[k], b = x[k] - box[3 + k], g = a > b ? a : b;
        g = g > 0.0 ? g : 0.0;
        d2 = k == 0 ? g * g : d2 + g * g;
    }
    if (!(d2 <= r2)) return;
    memcpy(q + 3 * *nq, x, sizeof x);
    qrow[(*nq)++] = i;
}

/* The fed points (float32[F, ncol], x y z first) that are not one of the in-range rows, are
 * finite and lie within the radius of the box lo..hi (add_query) and have an in-range point
 * (float32[M, 3], those strictly inside `skip` left out) within the radius: their rows, ascending,
 * into idx and the row of the nearest such point (radius_nearest_impl) into near; *found says
 * how many. Ascending in-range rows (the predictor's) are walked gap by gap; others are marked in
 * a table of the fed rows. Only what is written is touched. Returns 0, -1 on memory failure, -2
 * when an in-range index lies outside 0..F-1. */
static int outside_nearest_impl(const float *fed, Py_ssize_t nf, Py_ssize_t ncol, const int64_t *in_range,
                                Py_ssize_t m, const float *points, const double *box, const double *skip,
                                double radius, int64_t *idx, int64_t *near, Py_ssize_t *found, Scratch *s) {
    *found = 0;
    /* Ascending from 0 up: every row and every step minus one has a clear sign bit (no step can
     * overflow when no row has it set). An or and two subtractions per row, in SIMD lanes. */
    uint64_t bits = m ? (uint64_t)in_range[0] : 0;
    Py_ssize_t j = 1;
#if defined(__SSE2__)
    __m128i acc = _mm_setzero_si128(), one = _mm_set1_epi64x(1);
    for (; j + 2 <= m; j += 2) {
        __m128i a = _mm_loadu_si128((const __m128i *)(in_range + j));
        __m128i b = _mm_loadu_si128((const __m128i *)(in_range + j - 1));
        acc = _mm_or_si128(acc, _mm_or_si128(a, _mm_sub_epi64(_mm_sub_epi64(a, b), one)));
    }
    uint64_t lanes[2];
    _mm_storeu_si128((__m128i *)lanes, acc);
    bits |= lanes[0] | lanes[1];
#endif
    for (; j < m; j++) bits |= (uint64_t)in_range[j] | ((uint64_t)in_range[j] - (uint64_t)in_range[j - 1] - 1);
    int ascending = !(bits >> 63) && !(m && in_range[m - 1] >= nf); /* else the check below names it */
    if (!ascending) {
        for (Py_ssize_t j = 0; j < m; j++) {
            if (in_range[j] < 0 || in_range[j] >= nf) return -2;
        }
    }
    Py_ssize_t cap = nf - (ascending ? m : 0);
    int64_t *qrow = scratch_get(s, sizeof(int64_t) * (cap + 1), 0);
    int64_t *best = scratch_get(s, sizeof(int64_t) * (cap + 1), 0);
    double *q = scratch_get(s, sizeof(double) * 3 * (cap + 1), 0);
    unsigned char *inside = ascending ? NULL : scratch_get(s, (size_t)nf + 1, 1);
    if (!qrow || !best || !q || (!ascending && !inside)) return -1;
    double r2 = radius * radius;
    Py_ssize_t nq = 0;
    if (ascending) {
        Py_ssize_t next = 0; /* the first fed row past the last in-range row seen */
        for (Py_ssize_t j = 0; j <= m; j++) {
            /* A block of 64 ascending rows that spans 63 holds no gap: skip it whole. */
            while (j + 64 < m && in_range[j + 63] - in_range[j] == 63 && in_range[j] == next) {
                j += 64;
                next = in_range[j - 1] + 1;
            }
            Py_ssize_t stop = j < m ? (Py_ssize_t)in_range[j] : nf;
            for (Py_ssize_t i = next; i < stop; i++) add_query(fed, ncol, i, box, r2, q, qrow, &nq);
            next = stop + 1;
        }
    } else {
        for (Py_ssize_t j = 0; j < m; j++) inside[in_range[j]] = 1;
        for (Py_ssize_t i = 0; i < nf; i++) {
            if (!inside[i]) add_query(fed, ncol, i, box, r2, q, qrow, &nq);
        }
    }
    int rc = radius_nearest_impl(q, nq, points, 0, m, skip, radius, best, s);
    if (rc == 0) {
        Py_ssize_t k = 0;
        for (Py_ssize_t j = 0; j < nq; j++) {
            if (best[j] < 0) continue;
            idx[k] = qrow[j];
            near[k++] = best[j];
        }
        *found = k;
    }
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
        Scratch s;
        scratch_begin(&s);
        Py_BEGIN_ALLOW_THREADS
        rc = outside_nearest_impl(fed.buf, nf, ncol, in_range.buf, m, points.buf, box.buf, skip.buf, radius,
                                  idx.buf, near.buf, &found, &s);
        Py_END_ALLOW_THREADS
        scratch_end(&s);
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

/* Whether none of the n floats (float32, or float64 when wide) at p is NaN or infinite: no
 * exponent field is all ones. One more unit in the exponent field carries an all-ones field, and
 * only that, into the sign bit, so the test is an and, an add and an or per value (SIMD lanes),
 * checked after each block of 4096 values. */
static int all_finite_impl(const void *p, Py_ssize_t n, int wide) {
    for (Py_ssize_t s = 0; s < n; s += 4096) {
        Py_ssize_t e = n - s < 4096 ? n : s + 4096;
        if (wide) {
            const uint64_t *u = (const uint64_t *)p;
            uint64_t acc = 0;
            for (Py_ssize_t i = s; i < e; i++) acc |= (u[i] & 0x7ff0000000000000ULL) + 0x0010000000000000ULL;
            if (acc >> 63) return 0;
        } else {
            const uint32_t *u = (const uint32_t *)p;
            uint32_t acc = 0;
            for (Py_ssize_t i = s; i < e; i++) acc |= (u[i] & 0x7f800000U) + 0x00800000U;
            if (acc >> 31) return 0;
        }
    }
    return 1;
}

static PyObject *all_finite(PyObject *self, PyObject *args) {
    Py_buffer b;
    int itemsize;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*i", &b, &itemsize)) return NULL;
    PyObject *result = NULL;
    if ((itemsize != 4 && itemsize != 8) || b.len % itemsize != 0) {
        PyErr_SetString(PyExc_ValueError, "all_finite: expected a contiguous float32 or float64 buffer");
    } else {
        int ok;
        Py_BEGIN_ALLOW_THREADS
        ok = all_finite_impl(b.buf, b.len / itemsize, itemsize == 8);
        Py_END_ALLOW_THREADS
        result = PyBool_FromLong(ok);
    }
    PyBuffer_Release(&b);
    return result;
}

static PyMethodDef methods[] = {
    {"radius_nearest", radius_nearest, METH_VARARGS,
     "radius_nearest(queries, candidates, itemsize, skip, radius, out): for each query (float64[Q, 3])\n"
     "the row of the nearest candidate (float32 or float64 [C, 3], itemsize 4 or 8; those strictly\n"
     "inside the box skip = float64[lo_x, lo_y, lo_z, hi_x, hi_y, hi_z] left out) within `radius`\n"
     "(squared float64 distance <= radius**2), the lowest row on ties, else -1, written to out\n"
     "(int64[Q])."},
    {"join_nearest", join_nearest, METH_VARARGS,
     "join_nearest(xyz, drop, kept, label, radius, out): for each dropped row (int64[D]) of the points\n"
     "(float32[N, 3]) the nearest kept row (int64[K]) of the same label (int64[N]) within `radius`\n"
     "(squared float64 distance <= radius**2), the lowest row on ties, else -1, written to out (int64[D])."},
    {"outside_nearest", outside_nearest, METH_VARARGS,
     "outside_nearest(fed, ncol, in_range, points, box, skip, radius, idx, near) -> K: the fed points\n"
     "(float32[F, ncol]) outside the in-range rows (int64[M]), finite, within `radius` of the box\n"
     "(float64[6]: lo, hi) and of an in-range point (float32[M, 3], those strictly inside `skip` left\n"
     "out): their rows into idx[:K] (int64[F]), ascending, and the nearest in-range rows into near[:K]."},
    {"assemble", assemble_kernel, METH_VARARGS,
     "assemble(kept, semantic, instance, confidence, fill, fill_cls, lut, labels, sem_out, inst_out, conf_out):\n"
     "the per-point outputs of a scan (uint32, int64, int64, float32 [N], written) from its in-range\n"
     "points (int64 rows, int64 classes, int32 instances, float32 confidences [M]) and the filled\n"
     "out-of-range points (int64 rows and classes [K]), the classes written as lut[class] (int64[L];\n"
     "L = 0: as they are); every other point gets 0."},
    {"nearest_centroid", nearest_centroid_kernel, METH_VARARGS,
     "nearest_centroid(qx, qy, cx, cy, out): for each point (float32[P] x and y) the index of the\n"
     "nearest centroid (float32[K] x and y, K >= 1) by float32 squared distance, the lowest on ties,\n"
     "written to out (int64[P])."},
    {"filter", filter_kernel, METH_VARARGS,
     "filter(xyz, semantic, instance, scores, members, min_points, min_score, small_points, small_min_score,\n"
     "join_radius, out, kept) -> 1 when every instance is kept (nothing written), 0 when out holds the result,\n"
     "-2 when a member row or instance id is out of bounds: cleanup.filter_instances."},
    {"group", group_kernel, METH_VARARGS,
     "group(xyz, offs, rows, cx, cy, L, semantic, instance, kept) -> 0, or -3 when a shifted position is not\n"
     "finite: the thing rows (int64[P]) shifted by their offsets to the nearest centroid, the kept centroids\n"
     "numbered, instance (int32[N]) and the majority class (semantic int64[N], classes 1..L-1) written."},
    {"classes", classes_kernel, METH_VARARGS,
     "classes(argmax, is_thing, semantic, things) -> P: semantic = argmax + 1 (int64[N], written) and\n"
     "the rows whose class is a thing (is_thing: uint8[L] by class) into things[:P] (int64[N]);\n"
     "-1 when an argmax lies outside 0..L-2."},
    {"all_finite", all_finite, METH_VARARGS,
     "all_finite(buffer, itemsize) -> bool: whether no value of the contiguous float32 (itemsize 4) or\n"
     "float64 (8) buffer is NaN or infinite."},
    {"ground_height", ground_height, METH_VARARGS,
     "ground_height(xyz, min_points, params) -> float | None: sensor_frame.ground_height_numpy on\n"
     "float32[N, >=3] points (any strides), params the float64 array of its constants\n"
     "(sensor_frame._GROUND_PARAMS); None where it gives None."},
    {"bev_cells", bev_cells, METH_VARARGS,
     "bev_cells(coords, w, h, lin) -> status: the linear cells ix * h + iy of the (ix, iy) pairs\n"
     "(int64[M, 2]) into lin (int64[M]); 0, or 1 when a pair lies off the w x h grid, 2 when a cell\n"
     "is listed twice."},
    {"nms_cells", nms_cells, METH_VARARGS,
     "nms_cells(heat, lin, w, h, kernel, threshold, keep) -> K: the indices, ascending, of the cells\n"
     "(float32[M] scores at the distinct int64[M] cells of the w x h grid) that no occupied cell of\n"
     "the kernel x kernel window exceeds and whose score exceeds float32(threshold), into keep[:K]."},
    {"points_summary", points_summary, METH_VARARGS,
     "points_summary(points) -> (origin, finite, lo, hi): of float32[N, >=4] points (any strides), the\n"
     "rows at exactly (0, 0, 0), and over the others the finite intensities (column 3), their minimum\n"
     "and maximum (inf and -inf when there is none)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_postprocess_c",
                                    "Compiled kernels of the post-processing searches.", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__postprocess_c(void) { return PyModule_Create(&module); }

