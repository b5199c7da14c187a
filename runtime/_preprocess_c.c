/* Compiled pre-processing: the entries of scan.runtime.preprocess_compiled.
 *
 * Three entries: points_pass (the crop, the point features and the s-voxel keys of a scan) and,
 * per grid, grid_plan then grid_fill. grid_plan groups the sources, looks the neighbours up and
 * orders the voxels into a scratch buffer, and writes the grid's output layout (every table's
 * place and shape in one block) into a small int64 array; the caller takes a block of that size
 * and grid_fill writes every table of the grid into it. The kernels they run are in
 * runtime/preprocess_grid.c.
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

/* ---- One grid: grid_plan, then grid_fill ---- */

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

#define PLAN_MAGIC 0x5343414e4752494cLL /* the header of a planned scratch */
#define ALIGN(x) (((x) + 63) & ~(i64)63)

/* A grid's plan, at the start of its scratch: the sizes, the places of the temporaries in the
 * scratch and of the tables in the output block (bytes), and the small per-offset arrays. */
typedef struct {
    i64 magic, n, m, nc, columns, gy, buckets, n_pairs, q, chunk_rows, n_flat, n_p2v, need, total;
    /* the scratch */
    i64 uniq, sources, runs, keys, work, col_start, col_mask, near, bits_of, counts, voxel_col, voxel_z, line, win,
        order, rank, last_of, rows, offs, sentinel, pointers, starts;
    /* the output block */
    i64 pairs, chunk_offset, product, flat, pool_rows, coords, source_rows, p2v;
    i64 dims[3], by_count[32 * 33], hist[33], per_offset[32], sizes[62], base[32], chunk_ends[32];
} Plan;

/* Places the temporaries of the lookup and the order from p->work on, for m voxels (the column
 * masks or the merge, by p->columns); returns the scratch's end. */
static i64 work_layout(Plan *p, i64 m, const Offsets *off) {
    i64 at = p->work;
#define PLACE(field, bytes) (p->field = at, at += ALIGN(bytes))
    if (p->columns) {
        PLACE(col_start, 8 * (m + 1));
        PLACE(col_mask, 8 * (m + 1));
        PLACE(near, 4 * m * off->nr);
        PLACE(bits_of, 4 * m);
        PLACE(voxel_col, 4 * m);
        PLACE(voxel_z, m);
        PLACE(line, 8 * (m + 1));
        PLACE(win, 4 * 3 * (p->gy + 2));
    } else {
        PLACE(rows, 4 * m * off->k);
        PLACE(offs, m * off->k);
        PLACE(sentinel, 8 * (m + 4));
        PLACE(pointers, 8 * (off->k + 1)); /* the merge's pointers (R <= K), then pair_tables' cursors */
        PLACE(starts, 8 * (m + 1));
    }
    PLACE(counts, m);
    PLACE(order, 8 * m);
    PLACE(rank, 8 * m);
    PLACE(last_of, 8 * m);
#undef PLACE
    return at;
}

/* Whether a grid of m voxels on lines of gz cells uses the column masks (else the merge). */
static int use_columns(i64 m, i64 gz, i64 gy, i64 max_column_voxels) {
    return gz >= 3 && gz <= 64 && gy >= 3 && m < max_column_voxels && m < INT32_MAX;
}

/* The scratch layout of n sources up to the work area, and the bytes the largest work takes. */
static i64 scratch_layout(Plan *p, i64 n, i64 factor, i64 gz, i64 max_column_voxels, const Offsets *off) {
    i64 at = ALIGN((i64)sizeof(Plan));
    p->uniq = at, at += ALIGN(8 * n);
    p->sources = at, at += ALIGN(8 * (n + 3));
    p->runs = at, at += ALIGN(8 * n);
    p->keys = at, at += factor ? ALIGN(8 * n) : 0;
    p->work = at;
    i64 need = at + ALIGN(8 * (3 * n + 1)); /* the grouping's */
    for (int columns = 0; columns < 2; columns++) {
        /* Both lookups where the voxels (at most n) might take either. */
        if (columns ? !use_columns(0, gz, p->gy, max_column_voxels) : use_columns(n, gz, p->gy, max_column_voxels))
            continue;
        p->columns = columns;
        const i64 end = work_layout(p, n, off);
        need = end > need ? end : need;
    }
    return need;
}

/* The pair chunk size Q of n_pairs pairs over K offsets: preprocess.pair_chunk_size. */
static i64 chunk_size(i64 n_pairs, i64 kk) {
    i64 q = n_pairs / (4 * (kk > 1 ? kk : 1));
    q = q < 16 ? 16 : q;
    i64 p2 = 1;
    while (p2 * 2 <= q) p2 *= 2;
    return p2 < 1024 ? p2 : 1024;
}

/* The output block: every table's place (64-byte aligned), and the views' (byte offset, rows,
 * columns or 0 for one axis) into layout[1:], the block's bytes into layout[0]. */
static void output_layout(Plan *p, const Offsets *off, i64 *layout) {
    const i64 kk = off->k, g = p->m;
    i64 at = 0, *v = layout + 1;
#define PLACE(field, bytes) (p->field = at, at += ALIGN(bytes))
    PLACE(pairs, 8 * p->chunk_rows * p->q);
    PLACE(chunk_offset, 8 * p->chunk_rows);
    PLACE(product, 8 * p->n_pairs);
    PLACE(flat, 8 * p->n_flat);
    PLACE(pool_rows, 8 * g);
    PLACE(coords, 32 * g);
    PLACE(source_rows, 8 * p->n);
    PLACE(p2v, 8 * p->n_p2v);
#undef PLACE
    p->total = layout[0] = at;
#define VIEW(offset, rows, cols) (v[0] = (offset), v[1] = (rows), v[2] = (cols), v += 3)
    VIEW(p->pairs, p->chunk_rows, p->q);
    VIEW(p->chunk_offset, p->chunk_rows, 0);
    for (i64 j = 1, start = 0; j <= kk; start += p->hist[j] * j, j++) VIEW(p->product + 8 * start, p->hist[j], j);
    for (i64 b = 0, start = 0; b < p->buckets; start += p->sizes[b] << b, b++)
        VIEW(p->flat + 8 * start, p->sizes[b], (i64)1 << b);
    VIEW(p->pool_rows, g, 0);
    VIEW(p->coords, g, 4);
    VIEW(p->source_rows, p->n, 0);
    VIEW(p->p2v, p->n_p2v, 0);
#undef VIEW
}

/* The views of a grid's output block: pairs, chunk offsets, K buckets, the pooling buckets,
 * the pooling order, the coordinates, the source rows and the points' rows. */
static i64 view_count(const Offsets *off, i64 buckets) { return 2 + off->k + buckets + 4; }

/* The checks and the arguments that grid_scratch, grid_plan and grid_fill share. */
static int grid_args(const i64 *params, i64 params_len, Offsets *off, i64 buckets) {
    if (!parse_offsets(params, params_len, off)) {
        PyErr_SetString(PyExc_ValueError, "grid: the kernel offsets' parameters are inconsistent");
        return 0;
    }
    if (buckets < 1 || buckets > 62) {
        PyErr_SetString(PyExc_ValueError, "grid: pooling buckets must be in 1..62");
        return 0;
    }
    return 1;
}

#define PARAMS(i)                                                                  \
    Py_buffer *pv = &b.view[b.n];                                                  \
    IN(i64, params, i, 0);                                                         \
    Offsets off;                                                                   \
    if (!grid_args(params, pv->len / 8, &off, buckets)) goto fail;

/* grid_scratch(N, factor, dims[3], params, buckets, max_column_voxels) -> bytes of scratch that
 * grid_plan needs for a grid of N sources. */
static PyObject *grid_scratch(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(6);
    INT(n, 0);
    INT(factor, 1);
    INT(buckets, 4);
    INT(max_column_voxels, 5);
    IN(i64, dims, 2, 3);
    PARAMS(3);
    Plan p = {.gy = dims[1]};
    const i64 need = n < 0 ? 0 : scratch_layout(&p, n, factor, dims[2], max_column_voxels, &off);
    RETURN_COUNT_OR_FAIL(need);
}

/* The work of grid_plan, without the GIL: 0, or -1 when out of memory. */
static int plan_grid(Plan *p, const i64 *src, i64 factor, int flatten, i64 cells, i64 max_column_voxels,
                     const Offsets *off, char *s) {
    const i64 n = p->n, kk = off->k;
    const i64 *keys = src;
    if (factor) {
        coarse_keys(src, n, factor, p->dims, flatten, (i64 *)(s + p->keys));
        keys = (const i64 *)(s + p->keys);
    }
    i64 *uniq = (i64 *)(s + p->uniq), *runs = (i64 *)(s + p->runs);
    const i64 m = group_sources(keys, n, cells, uniq, (i64 *)(s + p->sources), runs, (i64 *)(s + p->work));
    if (m < 0) return -1;
    p->m = m;
    pool_sizes(runs, m, p->buckets, p->sizes);
    p->columns = use_columns(m, p->dims[2], p->gy, max_column_voxels);
    work_layout(p, m, off);
    uint8_t *counts = (uint8_t *)(s + p->counts);
    if (p->columns) {
        p->nc = grid_columns(uniq, m, p->dims[2], p->gy, off, (i64 *)(s + p->col_start), (u64 *)(s + p->col_mask),
                             (int32_t *)(s + p->near), (u32 *)(s + p->bits_of), counts, (int32_t *)(s + p->voxel_col),
                             (uint8_t *)(s + p->voxel_z), p->by_count, (i64 *)(s + p->line), (int32_t *)(s + p->win));
        for (i64 o = 0; o < kk; o++) {
            p->per_offset[o] = 0;
            for (i64 c = 0; c <= kk; c++) p->per_offset[o] += p->by_count[o * (kk + 1) + c];
        }
    } else {
        p->nc = -1;
        neighbours_merge(uniq, m, off, (int32_t *)(s + p->rows), (uint8_t *)(s + p->offs), counts, p->per_offset,
                         (i64 *)(s + p->sentinel), (i64 *)(s + p->pointers));
    }
    count_order(counts, m, kk, (i64 *)(s + p->order), (i64 *)(s + p->rank), p->hist);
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
    for (i64 bk = 0; bk < p->buckets; bk++) p->n_flat += p->sizes[bk] << bk;
    return 0;
}

/* grid_plan(sources, N, factor, flatten, dims[3], cells, params, buckets, max_column_voxels, P,
 *           scratch u8[grid_scratch(...)], layout[1 + 3 * views])
 * The first half of a grid: its sources' keys (sources: keys[N] of cells in [0, cells) on the
 * padded grid dims, or with factor >= 1 the (batch, x, y, z) coords[N, 4] of the finer grid's
 * voxels, floored by factor, z dropped with flatten), the grouping, the pooling buckets' sizes,
 * the neighbour lookup (column masks where the grid's lines have 3 to 64 cells and it has fewer
 * than max_column_voxels voxels, else the merge), the count order and the pairs per offset, into
 * scratch; then the output block's layout (output_layout) for grid_fill, with P rows of points'
 * voxel rows (0: none). */
static PyObject *grid_plan(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(12);
    INT(n, 1);
    INT(factor, 2);
    INT(flatten, 3);
    INT(cells, 5);
    INT(buckets, 7);
    INT(max_column_voxels, 8);
    INT(n_p2v, 9);
    IN(i64, dims, 4, 3);
    PARAMS(6);
    IN(i64, sources, 0, factor ? 4 * n : n);
    Plan p = {.magic = 0, .n = n, .gy = dims[1], .buckets = buckets, .n_p2v = n_p2v};
    memcpy(p.dims, dims, sizeof(p.dims));
    if (n < 0 || factor < 0 || n_p2v < 0 || cells < 1 || dims[0] < 1 || dims[1] < 1 || dims[2] < 1) {
        PyErr_SetString(PyExc_ValueError, "grid_plan: sizes must be positive");
        goto fail;
    }
    p.need = scratch_layout(&p, n, factor, dims[2], max_column_voxels, &off);
    OUT(char, scratch, 10, p.need);
    OUT(i64, layout, 11, 1 + 3 * view_count(&off, buckets));
    int failed = 0;
    Py_BEGIN_ALLOW_THREADS
    failed = plan_grid(&p, sources, factor, (int)flatten, cells, max_column_voxels, &off, scratch);
    Py_END_ALLOW_THREADS
    if (failed) {
        PyErr_NoMemory();
        goto fail;
    }
    output_layout(&p, &off, layout);
    p.magic = PLAN_MAGIC;
    memcpy(scratch, &p, sizeof(p));
    RETURN_NONE_OR_FAIL;
}

/* The work of grid_fill, without the GIL. */
static void fill_grid(const Plan *p, const Offsets *off, char *s, char *out) {
    const i64 kk = off->k, m = p->m;
    const uint8_t *counts = (const uint8_t *)(s + p->counts);
    const i64 *order = (const i64 *)(s + p->order), *rank = (const i64 *)(s + p->rank);
    i64 *pairs = (i64 *)(out + p->pairs), *product = (i64 *)(out + p->product);
    if (p->columns)
        column_pairs((const i64 *)(s + p->col_start), (const u64 *)(s + p->col_mask), (const int32_t *)(s + p->near),
                     (const int32_t *)(s + p->voxel_col), (const uint8_t *)(s + p->voxel_z),
                     (const u32 *)(s + p->bits_of), counts, rank, m, off, p->by_count, p->hist, p->base, p->per_offset,
                     p->chunk_ends, pairs, product);
    else
        pair_tables((const int32_t *)(s + p->rows), (const uint8_t *)(s + p->offs), counts, order, rank, m, kk,
                    p->base, p->chunk_ends, pairs, product, (i64 *)(s + p->starts), (i64 *)(s + p->pointers));
    i64 *chunk_offset = (i64 *)(out + p->chunk_offset);
    for (i64 o = 0, r = 0; o < kk; o++)
        for (i64 end = p->chunk_ends[o] / p->q; r < end; r++) chunk_offset[r] = off->kernel_index[o];
    pool_tables((const i64 *)(s + p->sources), (const i64 *)(s + p->runs), m, order, p->sizes, p->buckets,
                (i64 *)(out + p->flat), (i64 *)(out + p->pool_rows), (i64 *)(s + p->last_of),
                (const i64 *)(s + p->uniq), p->dims, (i64 *)(out + p->source_rows), (i64 *)(out + p->coords));
}

/* grid_fill(scratch, params, out u8[layout[0]], finer_rows[P] or None)
 * The second half of a grid planned into scratch by grid_plan (the same params): the pair
 * chunks, the chunks' kernel indices, the bucket tables, the pooling tables and order, the
 * coordinates and the source rows into out, at the places of the layout; and with finer_rows
 * (the points' rows at the finer grid, each a source of this one) the points' rows here. */
static PyObject *grid_fill(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(4);
    OUT(char, scratch, 0, (i64)sizeof(Plan));
    Plan p;
    memcpy(&p, scratch, sizeof(p));
    const i64 buckets = p.buckets;
    if (p.magic != PLAN_MAGIC || b.view[0].len < p.need) {
        PyErr_SetString(PyExc_ValueError, "grid_fill: the scratch was not planned by grid_plan");
        goto fail;
    }
    PARAMS(1);
    OUT(char, out, 2, p.total);
    const i64 *finer = NULL;
    if (args[3] != Py_None) {
        finer = (const i64 *)buffer(&b, args[3], sizeof(i64), p.n_p2v, 0, "finer_rows");
        if (!finer) goto fail;
    } else if (p.n_p2v) {
        PyErr_SetString(PyExc_ValueError, "grid_fill: the plan has points' rows but no finer_rows were given");
        goto fail;
    }
    i64 bad = 0;
    Py_BEGIN_ALLOW_THREADS
    fill_grid(&p, &off, scratch, out);
    const i64 *rows = (const i64 *)(out + p.source_rows);
    i64 *p2v = (i64 *)(out + p.p2v);
    for (i64 i = 0; i < p.n_p2v; i++) {
        const u64 r = (u64)finer[i];
        bad |= r >= (u64)p.n;
        p2v[i] = rows[r < (u64)p.n ? r : 0];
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
    FAST(grid_scratch, "grid_scratch(N, factor, dims, params, buckets, max_column_voxels) -> scratch bytes"),
    FAST(grid_plan, "grid_plan(sources, N, factor, flatten, dims, cells, params, buckets, max_column_voxels, P, "
                    "scratch, layout)"),
    FAST(grid_fill, "grid_fill(scratch, params, out, finer_rows)"),
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_preprocess_c",
    "Compiled pre-processing (the entries of scan.runtime.preprocess_compiled).", -1, methods,
};

PyMODINIT_FUNC PyInit__preprocess_c(void) { return PyModule_Create(&module); }
