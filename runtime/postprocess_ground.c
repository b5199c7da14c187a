/* The ground check of scan.runtime._postprocess_c (runtime/_postprocess_c.c says how the
 * module is built and why its floating point matches numpy). */
#include "postprocess_c.h"

/* ----- the ground check: sensor_frame.ground_height_numpy, operation for operation ----------- */

/* The layout of the float64 parameter array sensor_frame passes (its GROUND_* constants). */
enum { GP_RING_LO, GP_RING_HI, GP_Z_LO, GP_Z_HI, GP_MAX_POINTS, GP_SECTORS, GP_BIN, GP_DENSE, GP_LEVEL_BIN,
       GP_LEVEL_WINDOW, GP_NEAR, GP_REFITS, GP_CELL_MIN, GP_MIN_CELLS, GP_N_RADII, GP_RADII };
#define G_MAX_RADII 8
#define G_MAX_BANDS 8
#define G_MAX_SECTORS 64

typedef struct {
    double ring_lo2, ring_hi2, z_lo, z_hi, bin, dense, level_bin, window, near, scale;
    double radii[G_MAX_RADII], bands[G_MAX_BANDS], tans[G_MAX_SECTORS / 4];
    int64_t max_points, sectors, refits, cell_min, min_cells, n_radii, n_bands;
} GroundParams;

/* The ring points in stride order, float32 as the scan holds them (exact in float64), with their
 * cell and height bin. */
typedef struct {
    float *x, *y, *z;
    uint16_t *cell, *zbin;
    int32_t *pick; /* scratch: the rows a pass selects */
    int64_t m;
    float z0; /* their lowest height */
} Ring;

/* The sector numpy computes: trunc((atan2(y, x) + pi) * scale), at most sectors - 1, for a point
 * off the origin. The sectors split each quadrant at the angles whose tangents g->tans holds, so
 * the quadrant (the signs) and how many of those ay / ax exceeds give it without a libm call;
 * where the point lies within 1e-6 (relative) of an edge or an axis, libm's atan2 decides, as
 * numpy's arctan2 (which calls it on x86-64 without AVX-512) does. Branch-free but for that. */
static inline int64_t sector_of(double x, double y, const GroundParams *g) {
    double ax = fabs(x), ay = fabs(y), tol = 1e-6 * (ax + ay), gap = ax < ay ? ax : ay;
    int64_t sub = 0, q = g->sectors / 4;
    for (int64_t j = 0; j + 1 < q; j++) {
        double e = ay - ax * g->tans[j];
        sub += e > 0.0;
        gap = fabs(e) < gap ? fabs(e) : gap;
    }
    if (gap < tol) {
        int64_t s = (int64_t)((atan2(y, x) + M_PI) * g->scale);
        return s < g->sectors - 1 ? s : g->sectors - 1;
    }
    /* Quadrants from -pi: (-x, -y), (+x, -y), (+x, +y), (-x, +y); the angle from the x axis grows
     * with sub in the first and third, falls in the others. */
    int64_t neg_x = x < 0.0, neg_y = y < 0.0;
    int64_t quadrant = neg_y ? (neg_x ? 0 : 1) : (neg_x ? 3 : 2);
    int64_t rising = quadrant == 0 || quadrant == 2;
    return quadrant * q + (rising ? sub : q - 1 - sub);
}

/* numpy's searchsorted(radii[1:-1], hypot(x, y)) (left side: how many inner radii lie below the
 * distance); r2 = x*x + y*y decides unless it lies within 1e-9 (relative) of a radius squared. */
static inline int64_t band_of(double x, double y, double r2, const GroundParams *g) {
    int64_t b = 0;
    for (int64_t k = 1; k + 1 < g->n_radii; k++) {
        double e = g->radii[k] * g->radii[k];
        b += fabs(r2 - e) > 1e-9 * e ? r2 > e : hypot(x, y) > g->radii[k];
    }
    return b;
}

/* The rows of the scan read (every step-th), those in the ring and the height range into r.
 * Branch-free: whether a row is in the ring is unpredictable; a row outside it is processed as
 * a point inside a sector (no atan2 call) and not kept. */
static void ring_points(const char *base, Py_ssize_t n, Py_ssize_t s0, Py_ssize_t s1, const GroundParams *g,
                        Ring *r) {
    Py_ssize_t step = n / g->max_points > 1 ? n / g->max_points : 1;
    double far = sqrt(g->ring_lo2);
    float z0 = INFINITY;
    r->m = 0;
    for (Py_ssize_t i = 0; i < n; i += step) {
        float c[3];
        for (int k = 0; k < 3; k++) memcpy(&c[k], base + i * s0 + k * s1, sizeof(float));
        double x = c[0], y = c[1], z = c[2], r2 = x * x + y * y;
        int in = (r2 >= g->ring_lo2) & (r2 <= g->ring_hi2) & (z > g->z_lo) & (z < g->z_hi);
        double sx = in ? x : far, sy = in ? y : 0.25 * far, sr2 = in ? r2 : 1.0625 * g->ring_lo2;
        r->x[r->m] = c[0];
        r->y[r->m] = c[1];
        r->z[r->m] = c[2];
        r->cell[r->m] = (uint16_t)(sector_of(sx, sy, g) * (g->n_radii - 1) + band_of(sx, sy, sr2, g));
        z0 = in && c[2] < z0 ? c[2] : z0;
        r->m += in;
    }
    r->z0 = z0;
}

/* Least-squares plane z = a x + b y + c (coef) through the ring points with mask[i] (all when
 * mask is NULL), or through the cell grounds: the normal equations plus 1e-9 on the diagonal, as
 * _plane, solved by Gaussian elimination with partial pivoting. */
static void solve3(double m[3][4], double *coef) {
    for (int c = 0; c < 3; c++) {
        int p = c;
        for (int r = c + 1; r < 3; r++) if (fabs(m[r][c]) > fabs(m[p][c])) p = r;
        for (int k = 0; k < 4; k++) { double t = m[c][k]; m[c][k] = m[p][k]; m[p][k] = t; }
        for (int r = c + 1; r < 3; r++) {
            double f = m[r][c] / m[c][c];
            for (int k = c; k < 4; k++) m[r][k] -= f * m[c][k];
        }
    }
    for (int c = 2; c >= 0; c--) {
        double s = m[c][3];
        for (int k = c + 1; k < 3; k++) s -= m[c][k] * coef[k];
        coef[c] = s / m[c][c];
    }
}

typedef struct { double sxx, sxy, sx, syy, sy, n, sxz, syz, sz; } Moments;

/* |z - plane(x, y)| as _residual: ((x a + y b) + c) - z. */
static inline double residual(double x, double y, double z, const double *c) {
    return fabs(x * c[0] + y * c[1] + c[2] - z);
}

/* Adds the point with weight w (1 or 0: a point left out adds zeros, which change no sum). */
static inline void add_point(Moments *s, double x, double y, double z, double w) {
    x *= w; y *= w; z *= w;
    s->sxx += x * x; s->sxy += x * y; s->sx += x; s->syy += y * y; s->sy += y; s->n += w;
    s->sxz += x * z; s->syz += y * z; s->sz += z;
}

/* Moments of the ring points within g->near of the plane coef; returns how many. */
static int64_t near_moments(const Ring *r, const GroundParams *g, const double *coef, Moments *s) {
    int64_t near = 0;
    for (int64_t i = 0; i < r->m; i++) { /* branch-free selection, then a plain sum */
        r->pick[near] = (int32_t)i;
        near += residual(r->x[i], r->y[i], r->z[i], coef) < g->near;
    }
    double sxx = 0, sxy = 0, sx = 0, syy = 0, sy = 0, sxz = 0, syz = 0, sz = 0;
    for (int64_t j = 0; j < near; j++) {
        int64_t i = r->pick[j];
        double x = r->x[i], y = r->y[i], z = r->z[i];
        sxx += x * x; sxy += x * y; sx += x; syy += y * y; sy += y;
        sxz += x * z; syz += y * z; sz += z;
    }
    *s = (Moments){sxx, sxy, sx, syy, sy, (double)near, sxz, syz, sz};
    return near;
}

static void plane_of(const Moments *s, double *coef) {
    double m[3][4] = {{s->sxx + 1e-9, s->sxy, s->sx, s->sxz}, {s->sxy, s->syy + 1e-9, s->sy, s->syz},
                      {s->sx, s->sy, s->n + 1e-9, s->sz}};
    solve3(m, coef);
}


/* The mean point of each cell's lowest dense height mode (_cell_grounds) into cells[K][3], in
 * cell order; returns K, or -1 on memory failure. */
static int64_t cell_grounds(Ring *r, const GroundParams *g, double (*cells)[3], Scratch *s) {
    int64_t n_cells = g->sectors * (g->n_radii - 1);
    /* Rows as long as the highest bin the height range allows, not the highest one used: the bins
     * past it are empty, and an empty bin is never dense. */
    double z0 = r->z0;
    int64_t n_bins = (int64_t)((g->z_hi - z0) / g->bin) + 2;
    int64_t *counts = scratch_get(s, sizeof(int64_t) * (size_t)(n_cells * n_bins), 1);
    if (!counts) return -1;
    for (int64_t i = 0; i < r->m; i++) {
        int64_t b = (int64_t)(((double)r->z[i] - z0) / g->bin);
        r->zbin[i] = (uint16_t)b;
        counts[r->cell[i] * n_bins + b]++;
    }
    int64_t low[G_MAX_SECTORS * (G_MAX_RADII - 1)];
    unsigned char full[G_MAX_SECTORS * (G_MAX_RADII - 1)];
    for (int64_t c = 0; c < n_cells; c++) {
        const int64_t *row = counts + c * n_bins;
        int64_t top = 0, total = 0;
        for (int64_t b = 0; b < n_bins; b++) { top = row[b] > top ? row[b] : top; total += row[b]; }
        double dense = fmax(g->dense * (double)top, 1.0);
        low[c] = 0;
        for (int64_t b = 0; b < n_bins; b++) if ((double)row[b] >= dense) { low[c] = b; break; }
        full[c] = (double)total >= (double)g->cell_min;
    }
    double sums[G_MAX_SECTORS * (G_MAX_RADII - 1)][3] = {{0}};
    int64_t n[G_MAX_SECTORS * (G_MAX_RADII - 1)] = {0}, picked = 0;
    for (int64_t i = 0; i < r->m; i++) { /* branch-free: which points are taken is unpredictable */
        int64_t c = r->cell[i], b = r->zbin[i];
        r->pick[picked] = (int32_t)i;
        picked += full[c] & ((b == low[c]) | (b == low[c] + 1));
    }
    for (int64_t j = 0; j < picked; j++) { /* in point order, as numpy's bincount adds them */
        int64_t i = r->pick[j], c = r->cell[i];
        n[c]++;
        sums[c][0] += r->x[i];
        sums[c][1] += r->y[i];
        sums[c][2] += r->z[i];
    }
    int64_t k = 0;
    for (int64_t c = 0; c < n_cells; c++) {
        if (n[c] == 0) continue;
        for (int j = 0; j < 3; j++) cells[k][j] = sums[c][j] / (double)n[c];
        k++;
    }
    return k;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* _robust_plane: from the level plane at the cells' median height, refitted on the cells within
 * each band in turn while enough are. */
static void robust_plane(double (*cells)[3], int64_t k, const GroundParams *g, double *coef) {
    double zs[G_MAX_SECTORS * (G_MAX_RADII - 1)];
    for (int64_t i = 0; i < k; i++) zs[i] = cells[i][2];
    qsort(zs, (size_t)k, sizeof(double), cmp_double);
    coef[0] = coef[1] = 0.0;
    coef[2] = k % 2 ? zs[k / 2] : (zs[k / 2 - 1] + zs[k / 2]) / 2.0;
    for (int64_t j = 0; j < g->n_bands; j++) {
        Moments s = {0};
        int64_t inl = 0;
        for (int64_t i = 0; i < k; i++) {
            int in = residual(cells[i][0], cells[i][1], cells[i][2], coef) < g->bands[j];
            add_point(&s, cells[i][0], cells[i][1], cells[i][2], in);
            inl += in;
        }
        if (inl < g->min_cells) break;
        plane_of(&s, coef);
    }
}

/* _lowest_dense_level: coef moved along z to the lowest dense level of the ring points around it. */
static int lowest_dense_level(const Ring *r, const GroundParams *g, double *coef, Scratch *s) {
    int64_t n_bins = (int64_t)ceil(2.0 * g->window / g->level_bin) + 2, top = 0, last = -1;
    int64_t *counts = scratch_get(s, sizeof(int64_t) * (size_t)n_bins, 1);
    if (!counts) return -1;
    for (int64_t i = 0; i < r->m; i++) {
        double d = (double)r->z[i] - ((double)r->x[i] * coef[0] + (double)r->y[i] * coef[1] + coef[2]);
        int in = fabs(d) < g->window; /* branch-free: a point outside adds 0 to bin 0 */
        double u = in ? (d + g->window) / g->level_bin : 0.0;
        int64_t b = (int64_t)u;
        b = b < n_bins - 1 ? b : n_bins - 1;
        counts[b] += in;
        last = in && b > last ? b : last;
    }
    if (last >= 0) {
        for (int64_t b = 0; b <= last; b++) top = counts[b] > top ? counts[b] : top;
        int64_t lowest = 0;
        for (int64_t b = 0; b <= last; b++) if ((double)counts[b] >= g->dense * (double)top) { lowest = b; break; }
        coef[2] = coef[2] + (g->level_bin * ((double)lowest + 0.5) - g->window);
    }
    return 0;
}

/* ground_height_numpy after its ring selection: the height into *height (NAN when too few points
 * or cells say). Returns 0, or -1 on memory failure. */
static int ground_from_ring(Ring *r, const GroundParams *g, int64_t min_points, double *height, Scratch *s) {
    *height = NAN;
    if (r->m < min_points) return 0;
    double cells[G_MAX_SECTORS * (G_MAX_RADII - 1)][3], coef[3];
    int64_t k = cell_grounds(r, g, cells, s);
    if (k < 0) return -1;
    if (k < g->min_cells) return 0;
    robust_plane(cells, k, g, coef);
    if (lowest_dense_level(r, g, coef, s) != 0) return -1;
    for (int64_t it = 0; it < g->refits; it++) {
        Moments s;
        if (near_moments(r, g, coef, &s) < min_points / 2) break;
        plane_of(&s, coef);
    }
    *height = -coef[2];
    return 0;
}

/* The parameter array (float64, the layout of the GP_ enum) into g; 0, or -1 when it is malformed. */
static int ground_params(const double *p, Py_ssize_t len, GroundParams *g) {
    if (len < GP_RADII + 1) return -1;
    g->n_radii = (int64_t)p[GP_N_RADII];
    if (g->n_radii < 2 || g->n_radii > G_MAX_RADII || len < GP_RADII + g->n_radii + 1) return -1;
    g->n_bands = (int64_t)p[GP_RADII + g->n_radii];
    if (g->n_bands < 0 || g->n_bands > G_MAX_BANDS || len != GP_RADII + g->n_radii + 1 + g->n_bands) return -1;
    for (int64_t k = 0; k < g->n_radii; k++) g->radii[k] = p[GP_RADII + k];
    for (int64_t k = 0; k < g->n_bands; k++) g->bands[k] = p[GP_RADII + g->n_radii + 1 + k];
    g->ring_lo2 = p[GP_RING_LO] * p[GP_RING_LO];
    g->ring_hi2 = p[GP_RING_HI] * p[GP_RING_HI];
    g->z_lo = p[GP_Z_LO];
    g->z_hi = p[GP_Z_HI];
    g->max_points = (int64_t)p[GP_MAX_POINTS];
    g->sectors = (int64_t)p[GP_SECTORS];
    g->bin = p[GP_BIN];
    g->dense = p[GP_DENSE];
    g->level_bin = p[GP_LEVEL_BIN];
    g->window = p[GP_LEVEL_WINDOW];
    g->near = p[GP_NEAR];
    g->refits = (int64_t)p[GP_REFITS];
    g->cell_min = (int64_t)p[GP_CELL_MIN];
    g->min_cells = (int64_t)p[GP_MIN_CELLS];
    g->scale = (double)g->sectors / (2.0 * M_PI);
    for (int64_t j = 0; j + 1 < g->sectors / 4; j++) {
        g->tans[j] = tan((double)(j + 1) * 2.0 * M_PI / (double)g->sectors); /* the edges inside a quadrant */
    }
    /* Height bins are uint16 (the height range over the bin), cells too (sectors by bands). */
    if (!((g->z_hi - g->z_lo) / (g->bin > 0.0 ? g->bin : 1.0) < 65000.0)) return -1;
    if (g->max_points < 1 || g->sectors < 4 || g->sectors % 4 != 0 || g->sectors > G_MAX_SECTORS || !(g->bin > 0.0) ||
        !(g->level_bin > 0.0) || !(g->window > 0.0) || g->min_cells < 1) {
        return -1;
    }
    return 0;
}

PyObject *ground_height(PyObject *self, PyObject *args) {
    PyObject *obj;
    Py_buffer params, v;
    Py_ssize_t min_points;
    GroundParams g;
    (void)self;
    if (!PyArg_ParseTuple(args, "Ony*", &obj, &min_points, &params)) return NULL;
    if (PyObject_GetBuffer(obj, &v, PyBUF_RECORDS_RO) != 0) {
        PyBuffer_Release(&params);
        return NULL;
    }
    PyObject *result = NULL;
    const char *fmt = native_format(&v);
    if (v.ndim != 2 || v.shape[1] < 3 || v.itemsize != 4 || strcmp(fmt, "f") != 0 || min_points < 1) {
        PyErr_SetString(PyExc_ValueError, "ground_height: expected float32[N, >=3] and min_points >= 1");
    } else if (params.len % (Py_ssize_t)sizeof(double) != 0 ||
               ground_params(params.buf, params.len / (Py_ssize_t)sizeof(double), &g) != 0) {
        PyErr_SetString(PyExc_ValueError, "ground_height: malformed parameter array");
    } else {
        Py_ssize_t n = v.shape[0], step = n / g.max_points > 1 ? n / g.max_points : 1, rows = (n + step - 1) / step;
        double height = NAN;
        int rc = -1;
        Scratch s;
        scratch_begin(&s);
        /* One block, touched only as far as the ring's points reach. */
        char *block = scratch_get(&s, (size_t)(rows + 1) * (4 * sizeof(float) + 2 * sizeof(uint16_t)), 0);
        if (block) {
            float *f = (float *)block;
            uint16_t *tags = (uint16_t *)(f + 4 * (rows + 1));
            Ring r = {f, f + (rows + 1), f + 2 * (rows + 1), tags, tags + (rows + 1), (int32_t *)(f + 3 * (rows + 1)),
                      0, 0.0f};
            Py_BEGIN_ALLOW_THREADS
            ring_points(v.buf, n, v.strides[0], v.strides[1], &g, &r);
            rc = ground_from_ring(&r, &g, (int64_t)min_points, &height, &s);
            Py_END_ALLOW_THREADS
        }
        scratch_end(&s);
        if (rc != 0) PyErr_NoMemory();
        else result = isnan(height) ? Py_NewRef(Py_None) : PyFloat_FromDouble(height);
    }
    PyBuffer_Release(&v);
    PyBuffer_Release(&params);
    return result;
}
