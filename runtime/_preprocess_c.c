/* Compiled pre-processing: the entries of scan.runtime.preprocess_compiled.
 *
 * points_pass takes a scan's points (the crop, the point features and the s-voxel keys); then each
 * grid is three calls. grid_group groups the sources into a buffer the caller sized (grid_scratch)
 * and says how much work memory the lookup needs; grid_plan looks the neighbours up and orders the
 * voxels into that memory and writes the grid's output layout (every table's place and shape in
 * one block) into a small int64 array; the caller takes a block of that size and grid_fill writes
 * every table of the grid into it. The kernels they run are in runtime/preprocess_grid.c.
 *
 * Every entry takes C-contiguous buffers (numpy arrays through the buffer protocol, so no numpy
 * headers are needed to build this) and plain integers; buffer sizes and item sizes are checked,
 * and so are the kernel parameters. Each entry is single-threaded and releases the GIL around its
 * loops.
 *
 * Floating point: compiled with -ffp-contract=off (no fused multiply-add) and without -ffast-math,
 * so every float32 and float64 operation rounds as numpy's does, one by one (-fno-trapping-math
 * only lets floor run in SIMD lanes: it changes which FP exception flags are raised, no value).
 */
#include "preprocess_c.h"

#define MAX_BUFFERS 24

/* The buffers a call holds, released together on every way out. */
typedef struct {
    Py_buffer view[MAX_BUFFERS];
    int n;
} Buffers;

static void release(Buffers *b) {
    for (int i = 0; i < b->n; i++) PyBuffer_Release(&b->view[i]);
    b->n = 0;
}

/* The memory of ``obj``: C-contiguous, items of ``itemsize`` bytes, at least ``count`` of them. */
static void *buffer(Buffers *b, PyObject *obj, Py_ssize_t itemsize, i64 count, int writable, const char *name) {
    Py_buffer *v = &b->view[b->n];
    if (PyObject_GetBuffer(obj, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return NULL;
    b->n++;
    if (v->itemsize != itemsize || count < 0 || v->len < (Py_ssize_t)count * itemsize) {
        PyErr_Format(PyExc_ValueError, "%s: needs %lld items of %zd bytes, got %zd bytes of %zd-byte items", name,
                     (long long)count, itemsize, v->len, v->itemsize);
        return NULL;
    }
    return v->buf;
}

/* A kernel's wrapper: BEGIN_ARGS(n) checks the argument count and starts the buffers it holds;
 * RETURN_..._OR_FAIL releases them on the way out, also from ``goto fail`` (an error is set). */
#define BEGIN_ARGS(want)                                                                        \
    Buffers b = {.n = 0};                                                                       \
    if (nargs != (want)) {                                                                      \
        PyErr_Format(PyExc_TypeError, "%s takes %d arguments, got %zd", __func__, (want), nargs); \
        return NULL;                                                                            \
    }
#define RETURN_NONE_OR_FAIL \
    release(&b);            \
    Py_RETURN_NONE;         \
    fail:                   \
    release(&b);            \
    return NULL
#define RETURN_COUNT_OR_FAIL(count)        \
    release(&b);                           \
    return PyLong_FromLongLong(count);     \
    fail:                                  \
    release(&b);                           \
    return NULL
#define INT(var, i)                                    \
    i64 var = PyLong_AsLongLong(args[i]);              \
    if (var == -1 && PyErr_Occurred()) goto fail;
#define IN(type, var, i, count)                                                   \
    const type *var = (const type *)buffer(&b, args[i], sizeof(type), (count), 0, #var); \
    if (!var) goto fail;
#define OUT(type, var, i, count)                                             \
    type *var = (type *)buffer(&b, args[i], sizeof(type), (count), 1, #var); \
    if (!var) goto fail;

/* Points per block of the point loops: their columns stay in L1. */
#define POINT_BLOCK 256

/* Whether p[0..2] lie in [lo, hi) and p[0..3] are finite (a NaN fails every comparison, an
 * infinity the bound test |x| <= FLT_MAX). */
static inline int point_ok(const float *q, const float *lo, const float *hi) {
    int ok = fabsf(q[3]) <= FLT_MAX;
    for (int a = 0; a < 3; a++) ok &= (q[a] >= lo[a]) & (q[a] < hi[a]) & (fabsf(q[a]) <= FLT_MAX);
    return ok;
}

/* The loop of points_pass, a block of points at a time: the crop's tests as SIMD lanes and the
 * kept rows listed, one gather of those rows into contiguous columns, the float operations axis
 * by axis as SIMD lanes (the AVX2 build rounds with vroundps where the baseline build calls
 * floor), then each kept point's row of outputs. Returns the points kept. */
VECTOR_CLONES
static i64 points_loop(const float *p, i64 n, i64 c, const float *lo32, const float *hi32, const double *lo64,
                       const float *vs32, const double *vs64, const float *centre, const float *half, float scale,
                       int use_intensity, const i64 *grid, const i64 *dims, const i64 *batch, i64 *keep,
                       float *feats, float *xyz, i64 *keys, i64 *pbatch) {
    float col[4][POINT_BLOCK], scaled[3][POINT_BLOCK], offset[3][POINT_BLOCK];
    double key[POINT_BLOCK];
    uint8_t ok[POINT_BLOCK];
    const i64 cells = dims[0] * dims[1] * dims[2];
    i64 m = 0;
    for (i64 block = 0; block < n; block += POINT_BLOCK) {
        const int np_ = (int)(n - block < POINT_BLOCK ? n - block : POINT_BLOCK);
        const float *q = p + block * c;
        if (c == 4) /* the usual layout: a fixed stride the compiler can vectorise */
            for (int r = 0; r < np_; r++) ok[r] = (uint8_t)point_ok(q + r * 4, lo32, hi32);
        else
            for (int r = 0; r < np_; r++) ok[r] = (uint8_t)point_ok(q + r * c, lo32, hi32);
        const i64 first = m;
        for (int r = 0; r < np_; r++) {
            keep[m] = block + r;
            m += ok[r];
        }
        const int nb = (int)(m - first);
        const i64 *kept = keep + first;
        for (int r = 0; r < nb; r++) {
            const float *q = p + kept[r] * c;
            col[0][r] = q[0];
            col[1][r] = q[1];
            col[2][r] = q[2];
            col[3][r] = q[3];
        }
        for (int a = 0; a < 3; a++) {
            const float ce = centre[a], h = half[a], lo = lo32[a], vs = vs32[a];
            const double lo_d = lo64[a], vs_d = vs64[a], top = (double)(grid[a] - 1);
            const double step = a ? (double)dims[a] : 0.0;
            const float *v = col[a];
            for (int r = 0; r < nb; r++) {
                scaled[a][r] = (v[r] - ce) / h;
                const float rel = (v[r] - lo) / vs;
                offset[a][r] = (rel - floorf(rel)) - 0.5f;
            }
            for (int r = 0; r < nb; r++) {
                double cell = floor(((double)v[r] - lo_d) / vs_d);
                cell = cell < 0.0 ? 0.0 : cell;
                cell = cell > top ? top : cell;
                key[r] = (a ? key[r] * step : 0.0) + (cell + 1.0);
            }
        }
        for (int r = 0; r < nb; r++) {
            float *f = feats + (first + r) * 7, *x = xyz + (first + r) * 3;
            float t = col[3][r] * scale;
            t = t < 0 ? 0.0f : t; /* np.clip's order of tests: -0.0 stays -0.0 */
            for (int a = 0; a < 3; a++) {
                x[a] = col[a][r];
                f[a] = scaled[a][r];
                f[4 + a] = offset[a][r];
            }
            f[3] = use_intensity ? (t > 1 ? 1.0f : t) : 0.0f;
            const i64 sc = batch ? batch[kept[r]] : 0;
            if (pbatch) pbatch[first + r] = sc;
            keys[first + r] = (i64)key[r] + sc * cells;
        }
    }
    return m;
}

/* points_pass(points f32[N, C], N, C, lo f32[3], hi f32[3], lo f64[3], voxel f32[3], voxel f64[3],
 *             centre f32[3], half f32[3], intensity_unit, use_intensity, grid[3], dims[3],
 *             batch[N] or None, keep[N], feats f32[N, 7], xyz f32[N, 3], keys[N], point_batch[N] or None) -> M
 * The rows of the points with finite values inside [lo, hi) (preprocess.crop) in keep[:M], and
 * the features (preprocess.point_features), s-voxel keys (voxel_hash.point_keys) and batch of
 * those points in the first M rows of the outputs, with the same float operations one by one. */
static PyObject *points_pass(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(20);
    INT(n, 1);
    INT(c, 2);
    INT(use_intensity, 11);
    double scale_d = PyFloat_AsDouble(args[10]);
    if (scale_d == -1.0 && PyErr_Occurred()) goto fail;
    IN(float, p, 0, n * c);
    IN(float, lo32, 3, 3);
    IN(float, hi32, 4, 3);
    IN(double, lo64, 5, 3);
    IN(float, vs32, 6, 3);
    IN(double, vs64, 7, 3);
    IN(float, centre, 8, 3);
    IN(float, half, 9, 3);
    IN(i64, grid, 12, 3);
    IN(i64, dims, 13, 3);
    const i64 *batch = NULL;
    if (args[14] != Py_None) {
        batch = (const i64 *)buffer(&b, args[14], sizeof(i64), n, 0, "batch");
        if (!batch) goto fail;
    }
    OUT(i64, keep, 15, n);
    OUT(float, feats, 16, n * 7);
    OUT(float, xyz, 17, n * 3);
    OUT(i64, keys, 18, n);
    i64 *pbatch = NULL; /* None for one scan: every point's batch is 0 */
    if (args[19] != Py_None) {
        pbatch = (i64 *)buffer(&b, args[19], sizeof(i64), n, 1, "point_batch");
        if (!pbatch) goto fail;
    }
    if (c < 4) {
        PyErr_SetString(PyExc_ValueError, "points_pass: points need at least 4 columns");
        goto fail;
    }
    i64 m = 0;
    Py_BEGIN_ALLOW_THREADS
    m = points_loop(p, n, c, lo32, hi32, lo64, vs32, vs64, centre, half, (float)scale_d, (int)use_intensity, grid,
                    dims, batch, keep, feats, xyz, keys, pbatch);
    Py_END_ALLOW_THREADS
    RETURN_COUNT_OR_FAIL(m);
}

/* ---- One grid: grid_group, grid_plan, grid_fill ---- */

/* The offsets' parameters (preprocess_compiled._params): K, R, the merge's runs, then the arrays
 * of Offsets in its order. Checked here so that no kernel reads or writes out of its tables. */
static int parse_offsets(const i64 *p, i64 len, Offsets *off) {
    if (len < 3) return 0;
    const i64 k = p[0], nr = p[1], n_runs = p[2];
    if (k < 0 || k > 32 || nr < 0 || nr > 64 || n_runs < 0 || n_runs > k || len != 3 + 4 * nr + 4 * k + 2 * n_runs)
        return 0;
    off->k = k;
    off->nr = nr;
    off->n_runs = n_runs;
    const i64 *q = p + 3;
    off->col_dx = q, q += nr;
    off->col_dy = q, q += nr;
    off->col_valid = q, q += nr;
    off->col_first = q, q += nr;
    off->run_of = q, q += k;
    off->step_of = q, q += k;
    off->delta = q, q += k;
    off->run_first = q, q += n_runs;
    off->run_len = q, q += n_runs;
    off->kernel_index = q;
    for (i64 r = 0; r < nr; r++)
        if (off->col_dx[r] < -1 || off->col_dx[r] > 1 || off->col_dy[r] < -1 || off->col_dy[r] > 1 ||
            off->col_valid[r] < 0 || off->col_valid[r] > 7 || off->col_first[r] < 0 ||
            off->col_first[r] + __builtin_popcountll((u64)off->col_valid[r]) > k)
            return 0;
    for (i64 o = 0; o < k; o++)
        if (off->run_of[o] < 0 || off->run_of[o] >= nr || off->step_of[o] < 0 || off->step_of[o] > 2) return 0;
    for (i64 r = 0; r < n_runs; r++)
        if (off->run_first[r] < 0 || off->run_len[r] < 1 || off->run_first[r] + off->run_len[r] > k) return 0;
    return 1;
}

/* Whether a grid's lines (gz cells, gy lines per x step) fit the column masks. */
static int gz_ok(i64 gz, i64 gy) { return gz >= 3 && gz <= 64 && gy >= 3; }

/* Magic numbers at the head of a grid's groups buffer: grouped by grid_group, planned by grid_plan. */
#define GROUPED 0x5343414e47525031LL
#define PLANNED 0x5343414e47525032LL
#define ALIGN(x) (((x) + 63) & ~(i64)63)

/* A grid's plan, at the head of its groups buffer: the sizes, the places (bytes) of the arrays in
 * the three buffers (the groups, the grouping's work, the lookup's work) and of the tables in the
 * output block, and the small per-offset arrays. */
typedef struct {
    i64 magic, n, m, nc, columns, gy, k, nr, n_runs, buckets, n_pairs, q, chunk_rows, n_flat, n_p2v, total, source_runs;
    i64 groups_need, sort_need, work_need;
    i64 uniq, sources, runs, run_start, run_group;                             /* the groups */
    i64 keys, sort;                                                           /* the grouping's work */
    i64 col_start, col_mask, near, bits_of, counts, voxel_col, voxel_z, line, /* the lookup's work */
        win, order, rank, last_of, rows, offs, sentinel, pointers, starts;
    i64 pairs, chunk_offset, product, flat, pool_rows, coords, source_rows, p2v; /* the output block */
    i64 dims[3], by_count[32 * 33], hist[33], per_offset[32], sizes[62], base[32], chunk_ends[32];
} Plan;

#define PLACE(field, bytes) (p->field = at, at += ALIGN(bytes))

/* The groups buffer (this header, then the groups of n sources) and the grouping's work buffer
 * (the coarse keys, then the sort's). */
static void group_layout(Plan *p, i64 n, i64 factor) {
    i64 at = ALIGN((i64)sizeof(Plan));
    PLACE(uniq, 8 * n);
    PLACE(sources, 8 * (n + 3));
    PLACE(runs, 8 * n);
    PLACE(run_start, 8 * (n + 1));
    PLACE(run_group, 8 * n);
    p->groups_need = at;
    at = 0;
    PLACE(keys, factor ? 8 * n : 0);
    PLACE(sort, 8 * 2 * n);
    p->sort_need = at;
}

/* The lookup's work buffer for m voxels (the column masks or the merge, by p->columns). */
static void work_layout(Plan *p, i64 m) {
    i64 at = 0;
    if (p->columns) {
        PLACE(col_start, 8 * (m + 1));
        PLACE(col_mask, 8 * (m + 1));
        PLACE(near, 4 * m * p->nr);
        PLACE(bits_of, 4 * m);
        PLACE(voxel_col, 4 * m);
        PLACE(voxel_z, m);
        PLACE(line, 8 * (m + 1));
        PLACE(win, 4 * 3 * (p->gy + 2));
    } else {
        PLACE(rows, 4 * m * p->k);
        PLACE(offs, m * p->k);
        PLACE(sentinel, 8 * (m + 4));
        PLACE(pointers, 8 * (p->k + 1)); /* the merge's pointers (R <= K), then pair_tables' cursors */
        PLACE(starts, 8 * (m + 1));
    }
    PLACE(counts, m);
    PLACE(order, 8 * m);
    PLACE(rank, 8 * m);
    PLACE(last_of, 8 * m);
    p->work_need = at;
}

/* The output block: every table's place (64-byte aligned), and the views' (byte offset, rows,
 * columns or 0 for one axis) into layout[1:], the block's bytes into layout[0]. */
static void output_layout(Plan *p, i64 *layout) {
    const i64 g = p->m;
    i64 at = 0, *v = layout + 1;
    PLACE(pairs, 8 * p->chunk_rows * p->q);
    PLACE(chunk_offset, 8 * p->chunk_rows);
    PLACE(product, 8 * p->n_pairs);
    PLACE(flat, 8 * p->n_flat);
    PLACE(pool_rows, 8 * g);
    PLACE(coords, 32 * g);
    PLACE(source_rows, 8 * (p->n + ROW_SLACK));
    PLACE(p2v, 8 * p->n_p2v);
    p->total = layout[0] = at;
#define VIEW(offset, rows, cols) (v[0] = (offset), v[1] = (rows), v[2] = (cols), v += 3)
    VIEW(p->pairs, p->chunk_rows, p->q);
    VIEW(p->chunk_offset, p->chunk_rows, 0);
    for (i64 j = 1, start = 0; j <= p->k; start += p->hist[j] * j, j++) VIEW(p->product + 8 * start, p->hist[j], j);
    for (i64 b = 0, start = 0; b < p->buckets; start += (p->sizes[b] << b) + ROW_SLACK, b++)
        VIEW(p->flat + 8 * start, p->sizes[b], (i64)1 << b);
    VIEW(p->pool_rows, g, 0);
    VIEW(p->coords, g, 4);
    VIEW(p->source_rows, p->n, 0);
    VIEW(p->p2v, p->n_p2v, 0);
#undef VIEW
}
#undef PLACE

/* The views of a grid's output block: pairs, chunk offsets, K buckets, the pooling buckets,
 * the pooling order, the coordinates, the source rows and the points' rows. */
static i64 view_count(const Plan *p) { return 2 + p->k + p->buckets + 4; }

/* The pair chunk size Q of n_pairs pairs over K offsets: preprocess.pair_chunk_size. */
static i64 chunk_size(i64 n_pairs, i64 kk) {
    i64 q = n_pairs / (4 * (kk > 1 ? kk : 1));
    q = q < 16 ? 16 : q;
    i64 p2 = 1;
    while (p2 * 2 <= q) p2 *= 2;
    return p2 < 1024 ? p2 : 1024;
}

/* The kernel parameters (checked) into off, and whether they are the ones the grid was grouped
 * with (a plan's buffers are sized by them). */
static int grid_params(PyObject *obj, Buffers *b, Offsets *off, const Plan *p) {
    Py_buffer *v = &b->view[b->n];
    const i64 *params = (const i64 *)buffer(b, obj, sizeof(i64), 0, 0, "params");
    if (!params) return 0;
    if (!parse_offsets(params, v->len / 8, off) || (p && (off->k != p->k || off->nr != p->nr))) {
        PyErr_SetString(PyExc_ValueError, "grid: the kernel offsets' parameters are inconsistent");
        return 0;
    }
    return 1;
}

/* The plan at the head of a groups buffer, if its magic is ``magic`` and the buffers hold what
 * it says; NULL with an error set otherwise. */
static Plan *held_plan(Buffers *b, PyObject *groups, PyObject *work, i64 magic, char **groups_buf, char **work_buf) {
    *groups_buf = buffer(b, groups, 1, (i64)sizeof(Plan), 1, "groups");
    if (!*groups_buf) return NULL;
    Plan *p = (Plan *)*groups_buf;
    if (p->magic != magic || b->view[b->n - 1].len < p->groups_need) {
        PyErr_SetString(PyExc_ValueError, magic == GROUPED ? "grid: the groups were not written by grid_group"
                                                           : "grid: the groups were not planned by grid_plan");
        return NULL;
    }
    *work_buf = buffer(b, work, 1, p->work_need, 1, "work");
    return *work_buf ? p : NULL;
}

/* grid_scratch(N, factor) -> (bytes of the groups buffer, bytes of the grouping's work buffer)
 * that grid_group needs for N sources (factor >= 1: they are coordinates). */
static PyObject *grid_scratch(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(2);
    INT(n, 0);
    INT(factor, 1);
    if (n < 0) {
        PyErr_SetString(PyExc_ValueError, "grid_scratch: N must be >= 0");
        goto fail;
    }
    Plan p;
    group_layout(&p, n, factor);
    release(&b);
    return Py_BuildValue("(LL)", (long long)p.groups_need, (long long)p.sort_need);
fail:
    release(&b);
    return NULL;
}

/* grid_group(sources, N, factor, flatten, dims[3], cells, params, buckets, max_column_voxels,
 *            groups u8[grid_scratch()[0]], sort u8[grid_scratch()[1]]) -> bytes of grid_plan's work
 * The first step of a grid: its sources' keys (sources: keys[N] of cells in [0, cells) on the
 * padded grid dims, or with factor >= 1 the (batch, x, y, z) coords[N, 4] of the finer grid's
 * voxels, floored by factor, z dropped with flatten), grouped into the groups buffer (sort: the
 * sort's scratch, free again on return), the pooling buckets' sizes, and which lookup the grid
 * takes: the column masks where its lines have 3 to 64 cells and it has fewer than
 * max_column_voxels voxels, else the merge. */
static PyObject *grid_group(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(11);
    INT(n, 1);
    INT(factor, 2);
    INT(flatten, 3);
    INT(cells, 5);
    INT(buckets, 7);
    INT(max_column_voxels, 8);
    IN(i64, dims, 4, 3);
    IN(i64, sources, 0, factor ? 4 * n : n);
    Offsets off;
    if (!grid_params(args[6], &b, &off, NULL)) goto fail;
    if (n < 0 || factor < 0 || cells < 1 || dims[0] < 1 || dims[1] < 1 || dims[2] < 1 || buckets < 1 ||
        buckets > 62) {
        PyErr_SetString(PyExc_ValueError, "grid_group: sizes must be positive, with 1 to 62 pooling buckets");
        goto fail;
    }
    Plan *p = calloc(1, sizeof(Plan));
    if (!p) {
        PyErr_NoMemory();
        goto fail;
    }
    *p = (Plan){.n = n, .gy = dims[1], .k = off.k, .nr = off.nr, .n_runs = off.n_runs, .buckets = buckets,
                .dims = {dims[0], dims[1], dims[2]}};
    group_layout(p, n, factor);
    char *groups = buffer(&b, args[9], 1, p->groups_need, 1, "groups"), *sort = NULL;
    if (groups) sort = buffer(&b, args[10], 1, p->sort_need, 1, "sort");
    if (!sort) {
        free(p);
        goto fail;
    }
    i64 m = 0;
    Py_BEGIN_ALLOW_THREADS
    const i64 *keys = sources;
    if (factor) {
        coarse_keys(sources, n, factor, p->dims, (int)flatten, (i64 *)(sort + p->keys));
        keys = (const i64 *)(sort + p->keys);
    }
    i64 *runs = (i64 *)(groups + p->runs);
    m = group_sources(keys, n, cells, (i64 *)(groups + p->uniq), (i64 *)(groups + p->sources), runs,
                      (i64 *)(groups + p->run_start), (i64 *)(groups + p->run_group), &p->source_runs,
                      (i64 *)(sort + p->sort), buckets, p->sizes);
    Py_END_ALLOW_THREADS
    if (m < 0) {
        free(p);
        PyErr_NoMemory();
        goto fail;
    }
    p->m = m;
    p->columns = gz_ok(p->dims[2], p->gy) && m < max_column_voxels && m < INT32_MAX;
    work_layout(p, m);
    p->magic = GROUPED;
    memcpy(groups, p, sizeof(Plan));
    const i64 need = p->work_need;
    free(p);
    RETURN_COUNT_OR_FAIL(need);
}

/* The work of grid_plan, without the GIL. */
static void plan_grid(Plan *p, const Offsets *off, char *g, char *w) {
    const i64 m = p->m, kk = off->k;
    const i64 *uniq = (const i64 *)(g + p->uniq);
    uint8_t *counts = (uint8_t *)(w + p->counts);
    if (p->columns) {
        p->nc = grid_columns(uniq, m, p->dims[2], p->gy, off, (i64 *)(w + p->col_start), (u64 *)(w + p->col_mask),
                             (int32_t *)(w + p->near), (u32 *)(w + p->bits_of), counts, (int32_t *)(w + p->voxel_col),
                             (uint8_t *)(w + p->voxel_z), p->by_count, (i64 *)(w + p->line), (int32_t *)(w + p->win));
        for (i64 o = 0; o < kk; o++) {
            p->per_offset[o] = 0;
            for (i64 c = 0; c <= kk; c++) p->per_offset[o] += p->by_count[o * (kk + 1) + c];
        }
    } else {
        p->nc = -1;
        neighbours_merge(uniq, m, off, (int32_t *)(w + p->rows), (uint8_t *)(w + p->offs), counts, p->per_offset,
                         (i64 *)(w + p->sentinel), (i64 *)(w + p->pointers));
    }
    count_order(counts, m, kk, (i64 *)(w + p->order), (i64 *)(w + p->rank), p->hist);
    p->n_pairs = 0;
    for (i64 o = 0; o < kk; o++) p->n_pairs += p->per_offset[o];
    p->q = chunk_size(p->n_pairs, kk);
    p->chunk_rows = 0;
    for (i64 o = 0; o < kk; o++) {
        p->base[o] = p->chunk_rows * p->q;
        p->chunk_rows += (p->per_offset[o] + p->q - 1) / p->q;
        p->chunk_ends[o] = p->chunk_rows * p->q;
    }
    p->n_flat = 0;
    for (i64 bk = 0; bk < p->buckets; bk++) p->n_flat += (p->sizes[bk] << bk) + ROW_SLACK;
}

/* grid_plan(groups, params, P, work u8[grid_group(...)], layout[1 + 3 * views])
 * The second step of a grid grouped by grid_group (the same params): the neighbour lookup, the
 * count order and the pairs per offset into work, then the output block's layout (output_layout)
 * for grid_fill, with P rows of points' voxel rows (0: none). */
static PyObject *grid_plan(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(5);
    INT(n_p2v, 2);
    char *g, *w;
    Plan *p = held_plan(&b, args[0], args[3], GROUPED, &g, &w);
    if (!p) goto fail;
    Offsets off;
    if (!grid_params(args[1], &b, &off, p)) goto fail;
    OUT(i64, layout, 4, 1 + 3 * view_count(p));
    if (n_p2v < 0) {
        PyErr_SetString(PyExc_ValueError, "grid_plan: P must be >= 0");
        goto fail;
    }
    p->n_p2v = n_p2v;
    Py_BEGIN_ALLOW_THREADS
    plan_grid(p, &off, g, w);
    Py_END_ALLOW_THREADS
    output_layout(p, layout);
    p->magic = PLANNED;
    RETURN_NONE_OR_FAIL;
}

/* The work of grid_fill, without the GIL. */
static void fill_grid(const Plan *p, const Offsets *off, const char *g, char *w, char *out) {
    const i64 kk = off->k, m = p->m;
    const uint8_t *counts = (const uint8_t *)(w + p->counts);
    const i64 *order = (const i64 *)(w + p->order), *rank = (const i64 *)(w + p->rank);
    i64 *pairs = (i64 *)(out + p->pairs), *product = (i64 *)(out + p->product);
    if (p->columns)
        column_pairs((const i64 *)(w + p->col_start), (const u64 *)(w + p->col_mask), (const int32_t *)(w + p->near),
                     (const int32_t *)(w + p->voxel_col), (const uint8_t *)(w + p->voxel_z),
                     (const u32 *)(w + p->bits_of), counts, rank, m, off, p->by_count, p->hist, p->base, p->per_offset,
                     p->chunk_ends, pairs, product);
    else
        pair_tables((const int32_t *)(w + p->rows), (const uint8_t *)(w + p->offs), counts, order, rank, m, kk,
                    p->base, p->chunk_ends, pairs, product, (i64 *)(w + p->starts), (i64 *)(w + p->pointers));
    i64 *chunk_offset = (i64 *)(out + p->chunk_offset);
    for (i64 o = 0, r = 0; o < kk; o++)
        for (i64 end = p->chunk_ends[o] / p->q; r < end; r++) chunk_offset[r] = off->kernel_index[o];
    pool_tables((const i64 *)(g + p->sources), (const i64 *)(g + p->runs), m, order, p->sizes, p->buckets,
                (i64 *)(out + p->flat), (i64 *)(out + p->pool_rows), (i64 *)(w + p->last_of),
                (const i64 *)(g + p->uniq), p->dims, (i64 *)(out + p->coords));
    source_rows_by_run((const i64 *)(g + p->run_start), (const i64 *)(g + p->run_group), p->source_runs, rank,
                       (i64 *)(out + p->source_rows));
}

/* grid_fill(groups, work, params, out u8[layout[0]], finer_rows[P] or None)
 * The last step of a grid planned by grid_plan (the same params and buffers): the pair chunks,
 * the chunks' kernel indices, the bucket tables, the pooling tables and order, the coordinates
 * and the source rows into out, at the places of the layout; and with finer_rows (the points'
 * rows at the finer grid, each a source of this one) the points' rows here. */
static PyObject *grid_fill(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(5);
    char *g, *w;
    const Plan *p = held_plan(&b, args[0], args[1], PLANNED, &g, &w);
    if (!p) goto fail;
    Offsets off;
    if (!grid_params(args[2], &b, &off, p)) goto fail;
    OUT(char, out, 3, p->total);
    const i64 *finer = NULL;
    if (args[4] != Py_None) {
        finer = (const i64 *)buffer(&b, args[4], sizeof(i64), p->n_p2v, 0, "finer_rows");
        if (!finer) goto fail;
    } else if (p->n_p2v) {
        PyErr_SetString(PyExc_ValueError, "grid_fill: the plan has points' rows but no finer_rows were given");
        goto fail;
    }
    i64 bad = 0;
    Py_BEGIN_ALLOW_THREADS
    fill_grid(p, &off, g, w, out);
    const i64 *rows = (const i64 *)(out + p->source_rows);
    i64 *p2v = (i64 *)(out + p->p2v);
    for (i64 i = 0; i < p->n_p2v; i++) {
        const u64 r = (u64)finer[i];
        bad |= r >= (u64)p->n;
        p2v[i] = rows[r < (u64)p->n ? r : 0];
    }
    Py_END_ALLOW_THREADS
    if (bad) {
        PyErr_SetString(PyExc_IndexError, "grid_fill: a finer row is out of this grid's sources");
        goto fail;
    }
    RETURN_NONE_OR_FAIL;
}

#define FAST(name, doc) {#name, (PyCFunction)(void (*)(void))name, METH_FASTCALL, doc}
static PyMethodDef methods[] = {
    FAST(points_pass, "points_pass(points, N, C, lo32, hi32, lo64, vs32, vs64, centre, half, scale, use_intensity, "
                      "grid, dims, batch, keep, feats, xyz, keys, point_batch) -> kept count"),
    FAST(grid_scratch, "grid_scratch(N, factor) -> (groups bytes, sort bytes)"),
    FAST(grid_group, "grid_group(sources, N, factor, flatten, dims, cells, params, buckets, max_column_voxels, "
                     "groups, sort) -> work bytes"),
    FAST(grid_plan, "grid_plan(groups, params, P, work, layout)"),
    FAST(grid_fill, "grid_fill(groups, work, params, out, finer_rows)"),
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_preprocess_c",
    "Compiled pre-processing (the entries of scan.runtime.preprocess_compiled).", -1, methods,
};

PyMODINIT_FUNC PyInit__preprocess_c(void) { return PyModule_Create(&module); }
