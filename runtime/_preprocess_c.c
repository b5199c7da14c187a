/* Compiled pre-processing kernels: the loops of scan.runtime.preprocess_compiled.
 *
 * Every function takes C-contiguous buffers (numpy arrays through the buffer protocol, so no numpy
 * headers are needed to build this) and plain integers; outputs are allocated by the caller and
 * passed in, and a function whose output size depends on the data returns it (the caller allocates
 * the largest size and slices). Buffer sizes and item sizes are checked; the caller guarantees the
 * dtypes (int64 unless said otherwise) and the invariants of the grid (sorted unique keys, padded
 * cells). Each kernel is single-threaded and releases the GIL around its loops.
 *
 * Floating point: compiled with -ffp-contract=off (no fused multiply-add) and without -ffast-math,
 * so every float32 and float64 operation rounds as numpy's does, one by one (-fno-trapping-math
 * only lets floor run in SIMD lanes: it changes which FP exception flags are raised, no value).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int64_t i64;
typedef uint64_t u64;
typedef uint32_t u32;

/* The hot loops are built twice on x86-64 with glibc: for AVX2 (8 float lanes, vroundps; popcnt,
 * which the baseline build calls a library routine for) and for any x86-64; the loader picks one
 * on the running CPU. */
#if defined(__x86_64__) && defined(__GLIBC__) && defined(__GNUC__) && !defined(__clang__)
#define VECTOR_CLONES __attribute__((target_clones("avx2", "default")))
#define POPCNT_CLONES __attribute__((target_clones("popcnt", "default")))
#else
#define POPCNT_CLONES
#define VECTOR_CLONES
#endif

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
            pbatch[first + r] = sc;
            keys[first + r] = (i64)key[r] + sc * cells;
        }
    }
    return m;
}

/* points_pass(points f32[N, C], N, C, lo f32[3], hi f32[3], lo f64[3], voxel f32[3], voxel f64[3],
 *             centre f32[3], half f32[3], intensity_unit, use_intensity, grid[3], dims[3],
 *             batch[N] or None, keep[N], feats f32[N, 7], xyz f32[N, 3], keys[N], point_batch[N]) -> M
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
    OUT(i64, pbatch, 19, n);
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

/* The bits needed for values below x (x >= 1): the smallest s with 2**s >= x. */
static int bits_for(i64 x) {
    int s = 0;
    while (((i64)1 << s) < x) s++;
    return s;
}

/* An LSD radix sort of the n packed items a[i] = key << shift | payload (keys in [0, cells)),
 * digits of at most 12 bits, histograms from one read; returns the sorted array (one of a, tmp) or
 * NULL when out of memory. */
static i64 *radix_sort(i64 n, i64 cells, int shift, i64 *a, i64 *tmp) {
    const int bits = cells > 1 ? bits_for(cells) : 1;
    const int passes = (bits + 11) / 12, width = (bits + passes - 1) / passes;
    const i64 mask = ((i64)1 << width) - 1, size = ((i64)1 << width) + 1;
    i64 *count = calloc((size_t)(passes * size), sizeof(i64));
    if (!count) return NULL;
    for (i64 i = 0; i < n; i++) {
        const i64 key = a[i] >> shift;
        for (int q = 0; q < passes; q++) count[q * size + ((key >> (q * width)) & mask) + 1]++;
    }
    for (int q = 0; q < passes; q++) {
        i64 *cq = count + q * size;
        for (i64 d = 0; d < size - 1; d++) cq[d + 1] += cq[d];
        const int digit_shift = shift + q * width;
        for (i64 i = 0; i < n; i++) tmp[cq[(a[i] >> digit_shift) & mask]++] = a[i];
        i64 *swap = a;
        a = tmp;
        tmp = swap;
    }
    free(count);
    return a;
}

/* group(keys[S], S, cells, uniq[S], sources[S + 3], runs[S], scratch[3 * S + 1]) -> M: sources
 * grouped by key (keys in [0, cells), (key, index) must fit in 62 bits), as voxel_hash.group_keys:
 * uniq[:M] the sorted unique keys, sources the indices by key and by index within a key, runs[:M]
 * sources per key. Runs of equal consecutive keys are sorted as one item (a stable sort keeps
 * their index order): consecutive points of a scan often share a voxel (60 % of the real sample's). */
static PyObject *group(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(7);
    INT(n, 1);
    INT(cells, 2);
    IN(i64, keys, 0, n);
    OUT(i64, uniq, 3, n);
    OUT(i64, sources, 4, n + 3);
    OUT(i64, runs, 5, n);
    OUT(i64, scratch, 6, 3 * n + 1);
    i64 m = 0;
    int failed = 0;
    Py_BEGIN_ALLOW_THREADS
    /* The runs: run r is sources start[r] .. start[r + 1] - 1. The loops write before they test
     * (no branch on the data: it would mispredict). */
    i64 *start = scratch, *a = scratch + n + 1, n_runs = 0;
    for (i64 i = 0; i < n; i++) {
        start[n_runs] = i;
        n_runs += !i || keys[i] != keys[i - 1];
    }
    start[n_runs] = n;
    const int shift = bits_for(n_runs);
    for (i64 r = 0; r < n_runs; r++) a[r] = (keys[start[r]] << shift) | r;
    i64 *sorted = radix_sort(n_runs, cells, shift, a, a + n);
    if (sorted) {
        const i64 index_mask = ((i64)1 << shift) - 1;
        i64 previous = -1, w = 0, run = 0;
        for (i64 t = 0; t < n_runs; t++) {
            const i64 k = sorted[t] >> shift, r = sorted[t] & index_mask, first = start[r];
            const i64 len = start[r + 1] - first, fresh = k != previous;
            if (fresh && m) runs[m - 1] = run;
            run = fresh ? len : run + len;
            m += fresh;
            previous = k;
            uniq[m - 1] = k;
            /* Four sources at once (a run's sources are consecutive); a longer run writes on.
             * Writes past the run are overwritten by the next runs (sources has 3 more items). */
            for (int j = 0; j < 4; j++) sources[w + j] = first + j;
            for (i64 j = 4; j < len; j++) sources[w + j] = first + j;
            w += len;
        }
        if (m) runs[m - 1] = run;
    } else {
        failed = 1;
    }
    Py_END_ALLOW_THREADS
    release(&b);
    if (failed) return PyErr_NoMemory();
    return PyLong_FromLongLong(m);
fail:
    release(&b);
    return NULL;
}

/* The count-bits loop of columns (see there), a column at a time: the masks of a column's
 * neighbour columns are read once for all its voxels. */
VECTOR_CLONES
static void column_counts_loop(const u64 *col_mask, i64 nc, const int32_t *near, i64 nr, const i64 *run_valid,
                               const i64 *run_first, i64 kk, u32 *bits_of, uint8_t *counts, int32_t *voxel_col,
                               uint8_t *voxel_z, i64 *by_count) {
    /* The cells z - 1, z, z + 1 of a column, packed onto a run's offsets: entry [valid][cells]. */
    u32 packed[8][8];
    for (int valid = 0; valid < 8; valid++)
        for (int cells = 0; cells < 8; cells++) {
            u32 o = 0, bits = 0;
            for (int d = 0; d < 3; d++)
                if ((valid >> d) & 1) bits |= (u32)((cells >> d) & 1) << o++;
            packed[valid][cells] = bits;
        }
    /* acc[c][o]: the pairs of offset o of voxels with c neighbours, one lane per offset (a fixed
     * 32-lane loop that runs as SIMD, where a loop over the set bits mispredicts). */
    static const u32 lane_bit[32] = {
        1u << 0,  1u << 1,  1u << 2,  1u << 3,  1u << 4,  1u << 5,  1u << 6,  1u << 7,
        1u << 8,  1u << 9,  1u << 10, 1u << 11, 1u << 12, 1u << 13, 1u << 14, 1u << 15,
        1u << 16, 1u << 17, 1u << 18, 1u << 19, 1u << 20, 1u << 21, 1u << 22, 1u << 23,
        1u << 24, 1u << 25, 1u << 26, 1u << 27, 1u << 28, 1u << 29, 1u << 30, 1u << 31};
    u32 acc[33][32]; /* M < 2**31 */
    memset(acc, 0, sizeof(acc));
    const u32 *pk[64];
    u64 nm[64];
    i64 v = 0;
    for (i64 j = 0; j < nc; j++) {
        for (i64 r = 0; r < nr; r++) {
            nm[r] = col_mask[near[j * nr + r]];
            pk[r] = packed[run_valid[r]];
        }
        for (u64 mask = col_mask[j]; mask; mask &= mask - 1, v++) {
            const int z = __builtin_ctzll(mask), below = z - 1; /* a voxel's z is >= 1 (padding) */
            u32 nb = 0;
            for (i64 r = 0; r < nr; r++) nb |= pk[r][(nm[r] >> below) & 7u] << run_first[r];
            const int n = __builtin_popcount(nb);
            bits_of[v] = nb;
            counts[v] = (uint8_t)n;
            voxel_col[v] = (int32_t)j;
            voxel_z[v] = (uint8_t)z;
            u32 *a = acc[n];
            for (int o = 0; o < 32; o++) a[o] += (nb & lane_bit[o]) ? 1u : 0u;
        }
    }
    for (i64 o = 0; o < kk; o++)
        for (i64 n = 0; n <= kk; n++) by_count[o * (kk + 1) + n] = acc[n][o];
}

/* The neighbour columns of the sorted lines line[:C] of a grid with GY lines per x step: for run r
 * the line run_dx[r] x steps and run_dy[r] lines away (each in -1..1), as near[j * R + r] (C for
 * none). The lines are swept an x step (a "row") at a time through a window of three rows, each
 * line's column or C (win: 3 * (GY + 2) items of scratch, a row's lines at 1 .. GY): every lookup
 * is in the window (in L1), where a merge of the sorted lines mispredicts its pointer steps. */
static void neighbour_columns(const i64 *line, i64 nc, i64 gy, const i64 *run_dx, const i64 *run_dy, i64 nr,
                              int32_t *win, int32_t *near) {
    const i64 w = gy + 2;
    /* slot_row[s]: the row whose lines the window's slot s ((row + 3) % 3) holds, from its columns
     * slot_first[s] .. slot_end[s] - 1. */
    i64 slot_row[3] = {-2, -2, -2}, slot_first[3] = {0, 0, 0}, slot_end[3] = {0, 0, 0}, base[64];
    for (i64 i = 0; i < 3 * w; i++) win[i] = (int32_t)nc;
    i64 first = 0, row = nc ? line[0] / gy : 0;
    while (first < nc) {
        /* This row's columns first .. end - 1; the next row's (if it is row + 1) end .. after - 1. */
        i64 end = first, after;
        while (end < nc && line[end] / gy == row) end++;
        const i64 next = end < nc ? line[end] / gy : -1;
        for (after = end; next == row + 1 && after < nc && line[after] / gy == next;) after++;
        for (i64 x = row - 1; x <= row + 1; x++) {
            const i64 sl = (x + 3) % 3;
            if (slot_row[sl] == x) continue;
            for (i64 c = slot_first[sl]; c < slot_end[sl]; c++) win[sl * w + 1 + line[c] - slot_row[sl] * gy] = (int32_t)nc;
            /* Row - 1 not held yet has no columns (it would have been this row or the next before). */
            slot_row[sl] = x;
            slot_first[sl] = x == row ? first : end;
            slot_end[sl] = x == row ? end : x == row + 1 ? after : end;
            for (i64 c = slot_first[sl]; c < slot_end[sl]; c++) win[sl * w + 1 + line[c] - x * gy] = (int32_t)c;
        }
        for (i64 r = 0; r < nr; r++) base[r] = ((row + run_dx[r] + 3) % 3) * w + 1 + run_dy[r] - row * gy;
        for (i64 j = first; j < end; j++)
            for (i64 r = 0; r < nr; r++) near[j * nr + r] = win[base[r] + line[j]];
        first = end;
        row = next;
    }
}

/* columns(keys[M], M, GZ, run_dxy[2 * R], R, run_valid[R], run_first[R], K, col_start[M + 1],
 *         col_mask u64[M + 1], near i32[M * R], bits_of u32[M], counts u8[M], voxel_col i32[M],
 *         voxel_z u8[M], by_count[K * (K + 1)], line[M + 1], GY, win i32[3 * (GY + 2)]) -> C
 * The z columns of sorted unique keys (a column is a (batch, x, y) line of 3 <= GZ <= 64 cells,
 * one bit each in col_mask; col_start its first voxel), their neighbour columns near[:C * R] (C
 * for a missing one; column C is empty; run r's column is run_dxy[r] x steps and run_dxy[R + r]
 * lines away, at most 64 runs, GY lines per x step), and then which offsets of each voxel
 * have a neighbour (bit o of bits_of for offset o, K <= 32), their count, the voxel's column and
 * z, and by_count[o, c]: the pairs of offset o whose output voxel has c neighbours. A run is the offsets of one neighbour column (run_valid: bit
 * d + 1 for each z step d, run_first: its first offset). line, win: scratch. */
static PyObject *columns(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(19);
    INT(m, 1);
    INT(gz, 2);
    INT(nr, 4);
    INT(kk, 7);
    INT(gy, 17);
    IN(i64, keys, 0, m);
    IN(i64, run_dxy, 3, 2 * nr);
    IN(i64, run_valid, 5, nr);
    IN(i64, run_first, 6, nr);
    const i64 *run_dx = run_dxy, *run_dy = run_dxy + nr;
    OUT(i64, col_start, 8, m + 1);
    OUT(u64, col_mask, 9, m + 1);
    OUT(int32_t, near, 10, m * nr);
    OUT(u32, bits_of, 11, m);
    OUT(uint8_t, counts, 12, m);
    OUT(int32_t, voxel_col, 13, m);
    OUT(uint8_t, voxel_z, 14, m);
    OUT(i64, by_count, 15, kk * (kk + 1));
    OUT(i64, line, 16, m + 1);
    OUT(int32_t, win, 18, 3 * (gy + 2));
    if (gz > 64 || gz < 3 || gy < 3 || kk > 32 || nr > 64 || m >= INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "columns: GZ must be in 3..64 and GY at least 3, with at most 32 offsets, "
                                          "64 runs and fewer than 2**31 - 1 voxels");
        goto fail;
    }
    for (i64 r = 0; r < nr; r++)
        if (run_dx[r] < -1 || run_dx[r] > 1 || run_dy[r] < -1 || run_dy[r] > 1) {
            PyErr_SetString(PyExc_ValueError, "columns: neighbour columns must be within one step");
            goto fail;
        }
    i64 nc = 0;
    Py_BEGIN_ALLOW_THREADS
    /* Without a branch on the data (a column holds 1 to 3 voxels, a branch would mispredict):
     * the current column's start and mask are rewritten with every voxel. */
    i64 previous = -1, start = 0;
    u64 mask = 0;
    for (i64 i = 0; i < m; i++) {
        const i64 ck = keys[i] / gz, fresh = ck != previous;
        nc += fresh;
        start = fresh ? i : start;
        mask = (fresh ? 0 : mask) | (u64)1 << (keys[i] - ck * gz);
        line[nc - 1] = previous = ck;
        col_start[nc - 1] = start;
        col_mask[nc - 1] = mask;
    }
    col_start[nc] = m;
    col_mask[nc] = 0;
    neighbour_columns(line, nc, gy, run_dx, run_dy, nr, win, near);
    column_counts_loop(col_mask, nc, near, nr, run_valid, run_first, kk, bits_of, counts, voxel_col, voxel_z,
                       by_count);
    Py_END_ALLOW_THREADS
    RETURN_COUNT_OR_FAIL(nc);
}

/* count_order(counts u8[M], M, K, order[M], rank[M], hist[K + 1]): the contract's order from
 * neighbour counts in [0, K] (K < 256), a stable counting sort; rank is its inverse. */
static PyObject *count_order(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(6);
    INT(m, 1);
    INT(kk, 2);
    IN(uint8_t, counts, 0, m);
    OUT(i64, order, 3, m);
    OUT(i64, rank, 4, m);
    OUT(i64, hist, 5, kk + 1);
    if (kk < 0 || kk > 255) {
        PyErr_SetString(PyExc_ValueError, "count_order: K must be in 0..255");
        goto fail;
    }
    i64 start[257];
    Py_BEGIN_ALLOW_THREADS
    memset(hist, 0, (size_t)(kk + 1) * sizeof(i64));
    for (i64 i = 0; i < m; i++) hist[counts[i]]++;
    start[0] = 0;
    for (i64 j = 0; j <= kk; j++) start[j + 1] = start[j] + hist[j];
    for (i64 i = 0; i < m; i++) {
        const i64 r = start[counts[i]]++;
        order[r] = i;
        rank[i] = r;
    }
    Py_END_ALLOW_THREADS
    RETURN_NONE_OR_FAIL;
}

POPCNT_CLONES
static void column_pairs_loop(const i64 *col_start, const u64 *col_mask, const int32_t *near, i64 nr,
                              const int32_t *voxel_col, const uint8_t *voxel_z, const u32 *bits_of, const uint8_t *counts,
                              const i64 *rank, i64 m, const i64 *run_of, const i64 *step_of, i64 kk, i64 *cursor,
                              const i64 *product_start, const i64 *row_start, i64 *pairs, i64 *product) {
    for (i64 v = 0; v < m; v++) {
        const i64 n = counts[v], below = (i64)voxel_z[v] - 1;
        i64 w = product_start[n] + (rank[v] - row_start[n]) * n;
        const int32_t *nb_cols = near + (i64)voxel_col[v] * nr;
        for (u32 nb = bits_of[v]; nb; nb &= nb - 1) {
            const int o = __builtin_ctz(nb);
            const int32_t c = nb_cols[run_of[o]];
            const i64 row = col_start[c] + __builtin_popcountll(col_mask[c] & (((u64)1 << (below + step_of[o])) - 1));
            const i64 pos = cursor[o * (kk + 1) + n]++;
            pairs[pos] = rank[row];
            product[w++] = pos;
        }
    }
}

/* column_pairs(col_start[C + 1], col_mask u64[C + 1], near i32[C * R], C, R, voxel_col i32[M],
 *              voxel_z u8[M], bits_of u32[M], counts u8[M], rank[M], M, run_of[K], step_of[K], K,
 *              by_count[K * (K + 1)], hist[K + 1], base[K], per_offset[K], chunk_ends[K], pairs[P'],
 *              P', product[P], P)
 * The pairs (offset-major, by output row) and product rows (voxel-major in the new order, each
 * voxel's pairs by offset) from ``columns``' output, visiting the voxels in key order (their data
 * is read in sequence: in the new order, with the caches cold after the graph, it costs more).
 * run_of / step_of: each offset's run and z step + 1. Offset o's pairs fill pairs[base[o] ..
 * base[o] + per_offset[o]), those of output voxels with fewer neighbours first (by_count:
 * ``columns``', hist: ``count_order``'), and its last chunk, up to chunk_ends[o], is padded with its last pair
 * (the offsets' runs must not overlap: checked). K <= 32. */
static PyObject *column_pairs(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(23);
    INT(nc, 3);
    INT(nr, 4);
    INT(m, 10);
    INT(kk, 13);
    INT(n_pairs_rows, 20);
    INT(n_product, 22);
    IN(i64, col_start, 0, nc + 1);
    IN(u64, col_mask, 1, nc + 1);
    IN(int32_t, near, 2, nc * nr);
    IN(int32_t, voxel_col, 5, m);
    IN(uint8_t, voxel_z, 6, m);
    IN(u32, bits_of, 7, m);
    IN(uint8_t, counts, 8, m);
    IN(i64, rank, 9, m);
    IN(i64, run_of, 11, kk);
    IN(i64, step_of, 12, kk);
    IN(i64, by_count, 14, kk * (kk + 1));
    IN(i64, hist, 15, kk + 1);
    IN(i64, base, 16, kk);
    IN(i64, per_offset, 17, kk);
    IN(i64, chunk_ends, 18, kk);
    OUT(i64, pairs, 19, n_pairs_rows);
    OUT(i64, product, 21, n_product);
    if (kk < 0 || kk > 32) {
        PyErr_SetString(PyExc_ValueError, "column_pairs: at most 32 offsets");
        goto fail;
    }
    /* cursor[o, c]: offset o's next flat pair row for output voxels with c neighbours; voxel v's
     * product rows start at product_start[c] + (rank[v] - row_start[c]) * c. */
    i64 cursor[32 * 33], product_start[34], row_start[34];
    row_start[0] = product_start[0] = 0;
    for (i64 n = 0; n <= kk; n++) {
        row_start[n + 1] = row_start[n] + hist[n];
        product_start[n + 1] = product_start[n] + hist[n] * n;
    }
    int bad = row_start[kk + 1] != m || product_start[kk + 1] > n_product;
    for (i64 o = 0; o < kk; o++) {
        i64 at = base[o];
        for (i64 n = 0; n <= kk; n++) {
            cursor[o * (kk + 1) + n] = at;
            at += by_count[o * (kk + 1) + n];
        }
        bad |= at != base[o] + per_offset[o] || base[o] < (o ? chunk_ends[o - 1] : 0) || at > chunk_ends[o] ||
               chunk_ends[o] > n_pairs_rows;
    }
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "column_pairs: the chunks or the product table do not fit the counts");
        goto fail;
    }
    Py_BEGIN_ALLOW_THREADS
    column_pairs_loop(col_start, col_mask, near, nr, voxel_col, voxel_z, bits_of, counts, rank, m, run_of, step_of, kk,
                      cursor, product_start, row_start, pairs, product);
    for (i64 o = 0; o < kk; o++) {
        const i64 end = base[o] + per_offset[o];
        if (per_offset[o])
            for (i64 j = end; j < chunk_ends[o]; j++) pairs[j] = pairs[end - 1];
    }
    Py_END_ALLOW_THREADS
    RETURN_NONE_OR_FAIL;
}

/* neighbours_merge(keys[M], M, delta[K], K, run_first[R], run_len[R], R, rows i32[M * K],
 *                  offsets u8[M * K], counts[M], per_offset[K]) -> P
 * The neighbours of sorted unique keys, by a merge against themselves shifted by each offset's key
 * delta (ascending): rows[:P] / offsets[:P] the neighbour row and offset of each pair, voxel by
 * voxel; counts and per_offset the pairs per voxel and per offset. The offsets come in runs of
 * consecutive deltas, and each run's first key >= key + its first delta only moves forward. */
static PyObject *neighbours_merge(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(11);
    INT(m, 1);
    INT(kk, 3);
    INT(nr, 6);
    IN(i64, keys, 0, m);
    IN(i64, delta, 2, kk);
    IN(i64, run_first, 4, nr);
    IN(i64, run_len, 5, nr);
    OUT(int32_t, rows, 7, m * kk);
    OUT(uint8_t, offsets, 8, m * kk);
    OUT(i64, counts, 9, m);
    OUT(i64, per_offset, 10, kk);
    /* A sentinel past the last key ends every search without a bounds test. */
    i64 *sk = malloc((size_t)(m + 4) * sizeof(i64));
    i64 *ptr = calloc((size_t)(nr ? nr : 1), sizeof(i64));
    if (!sk || !ptr) {
        free(sk);
        free(ptr);
        PyErr_NoMemory();
        goto fail;
    }
    i64 w = 0;
    Py_BEGIN_ALLOW_THREADS
    memcpy(sk, keys, (size_t)m * sizeof(i64));
    for (int j = 0; j < 4; j++) sk[m + j] = INT64_MAX;
    memset(per_offset, 0, (size_t)kk * sizeof(i64));
    for (i64 i = 0; i < m; i++) {
        const i64 key = sk[i], w0 = w;
        for (i64 r = 0; r < nr; r++) {
            const i64 o = run_first[r], t = key + delta[o];
            i64 p = ptr[r];
            /* Two branch-free steps cover most moves; the loop takes the long ones. */
            p += sk[p] < t;
            p += sk[p] < t;
            while (sk[p] < t) p++;
            ptr[r] = p;
            for (i64 j = 0; j < run_len[r]; j++) {
                const i64 h = sk[p] == t + j;
                rows[w] = (int32_t)p;
                offsets[w] = (uint8_t)(o + j);
                per_offset[o + j] += h;
                w += h;
                p += h;
            }
        }
        counts[i] = w - w0;
    }
    Py_END_ALLOW_THREADS
    free(sk);
    free(ptr);
    RETURN_COUNT_OR_FAIL(w);
}

/* pair_tables(rows i32[P], offsets u8[P], P, counts[M], order[M], rank[M], M, base[K],
 *             chunk_ends[K], K, pairs[P'], product[P])
 * Pairs (offset-major, by output row, each offset's last chunk padded with its last pair) and
 * product rows (voxel-major in the new order) from neighbours_merge's output. */
static PyObject *pair_tables(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(12);
    INT(np_, 2);
    INT(m, 6);
    INT(kk, 9);
    IN(int32_t, rows, 0, np_);
    IN(uint8_t, offsets, 1, np_);
    IN(i64, counts, 3, m);
    IN(i64, order, 4, m);
    IN(i64, rank, 5, m);
    IN(i64, base, 7, kk);
    IN(i64, chunk_ends, 8, kk);
    OUT(i64, pairs, 10, kk ? chunk_ends[kk - 1] : 0);
    OUT(i64, product, 11, np_);
    i64 *start = malloc((size_t)(m + 1) * sizeof(i64));
    i64 *cur = malloc((size_t)(kk ? kk : 1) * sizeof(i64));
    if (!start || !cur) {
        free(start);
        free(cur);
        PyErr_NoMemory();
        goto fail;
    }
    Py_BEGIN_ALLOW_THREADS
    start[0] = 0;
    for (i64 i = 0; i < m; i++) start[i + 1] = start[i] + counts[i];
    memcpy(cur, base, (size_t)kk * sizeof(i64));
    i64 w = 0;
    for (i64 r = 0; r < m; r++) {
        const i64 v = order[r];
        for (i64 s = start[v]; s < start[v + 1]; s++) {
            const i64 o = offsets[s], pos = cur[o]++;
            pairs[pos] = rank[rows[s]];
            product[w++] = pos;
        }
    }
    for (i64 o = 0; o < kk; o++)
        if (cur[o] > base[o])
            for (i64 j = cur[o]; j < chunk_ends[o]; j++) pairs[j] = pairs[cur[o] - 1];
    Py_END_ALLOW_THREADS
    free(start);
    free(cur);
    RETURN_NONE_OR_FAIL;
}

/* The pooling bucket of a destination with c >= 1 sources: ceil(log2 c) (the bit length of
 * c - 1), capped at buckets - 1. */
static inline i64 bucket_of(i64 c, i64 buckets) {
    const i64 bk = c > 1 ? 64 - __builtin_clzll((u64)(c - 1)) : 0;
    return bk < buckets - 1 ? bk : buckets - 1;
}

/* pool_sizes(runs[G], G, buckets, sizes[buckets]): the destinations (groups, each with runs[g]
 * sources) per pooling bucket. */
static PyObject *pool_sizes(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(4);
    INT(g_n, 1);
    INT(buckets, 2);
    IN(i64, runs, 0, g_n);
    OUT(i64, sizes, 3, buckets);
    if (buckets < 1 || buckets > 62) {
        PyErr_SetString(PyExc_ValueError, "pool_sizes: buckets must be in 1..62");
        goto fail;
    }
    Py_BEGIN_ALLOW_THREADS
    /* Four histograms, for four groups at a time: most groups share a bucket, and one histogram
     * would make every count wait for the last. */
    i64 part[4][62] = {{0}};
    i64 g = 0;
    for (; g + 4 <= g_n; g += 4)
        for (int q = 0; q < 4; q++) part[q][bucket_of(runs[g + q], buckets)]++;
    for (; g < g_n; g++) part[0][bucket_of(runs[g], buckets)]++;
    for (i64 k = 0; k < buckets; k++) sizes[k] = part[0][k] + part[1][k] + part[2][k] + part[3][k];
    Py_END_ALLOW_THREADS
    RETURN_NONE_OR_FAIL;
}

/* gather(table[T], T, rows[N], N, out[N]): out[i] = table[rows[i]] (np.take), every row checked. */
static PyObject *gather(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(5);
    INT(t_n, 1);
    INT(n, 3);
    IN(i64, table, 0, t_n);
    IN(i64, rows, 2, n);
    OUT(i64, out, 4, n);
    i64 bad = 0;
    Py_BEGIN_ALLOW_THREADS
    for (i64 i = 0; i < n; i++) {
        const u64 r = (u64)rows[i];
        bad |= r >= (u64)t_n;
        out[i] = table[r < (u64)t_n ? r : 0];
    }
    Py_END_ALLOW_THREADS
    if (bad) {
        PyErr_SetString(PyExc_IndexError, "gather: a row is out of the table's range");
        goto fail;
    }
    RETURN_NONE_OR_FAIL;
}

/* pool(sources[S], S, runs[G], G, order[G], sizes[B], B, flat[F], F, rows[G], last_of[G], keys[G],
 *      dims[3], source_rows[S], coords[G, 4])
 * preprocess.pool_tables, each source's voxel row and the voxels' coordinates in one loop over the
 * destinations (the groups in the new order: order), so each group's sources are read once for
 * both tables. flat holds the buckets' tables one after another (bucket b: sizes[b] rows of 2**b
 * sources, padded by repeating the last source), rows each destination's row in the
 * concatenation of the buckets, source_rows[s] the destination of source s, coords the
 * (batch, x, y, z) of each destination from its sorted key keys[order[d]] on the padded grid dims.
 * last_of: scratch. */
static PyObject *pool(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(15);
    INT(s_n, 1);
    INT(g_n, 3);
    INT(buckets, 6);
    INT(f_n, 8);
    IN(i64, sources, 0, s_n);
    IN(i64, runs, 2, g_n);
    IN(i64, order, 4, g_n);
    IN(i64, sizes, 5, buckets);
    OUT(i64, flat, 7, f_n);
    OUT(i64, rows, 9, g_n);
    OUT(i64, last_of, 10, g_n);
    IN(i64, keys, 11, g_n);
    IN(i64, dims, 12, 3);
    OUT(i64, source_rows, 13, s_n);
    OUT(i64, coords, 14, g_n * 4);
    i64 need = 0;
    for (i64 k = 0; k < buckets && k < 62; k++) need += sizes[k] << k;
    if (buckets < 1 || buckets > 62 || need > f_n) {
        PyErr_SetString(PyExc_ValueError, "pool: the flat table is smaller than the buckets need");
        goto fail;
    }
    i64 first_row[62], first_flat[62];
    Py_BEGIN_ALLOW_THREADS
    i64 acc = 0;
    for (i64 k = 0; k < g_n; k++) {
        acc += runs[k];
        last_of[k] = acc - 1;
    }
    first_row[0] = first_flat[0] = 0;
    for (i64 k = 1; k < buckets; k++) {
        first_row[k] = first_row[k - 1] + sizes[k - 1];
        first_flat[k] = first_flat[k - 1] + (sizes[k - 1] << (k - 1));
    }
    const i64 gx = dims[0], gy = dims[1], gz = dims[2];
    for (i64 d = 0; d < g_n; d++) {
        const i64 gr = order[d], n = runs[gr], bk = bucket_of(n, buckets), last = last_of[gr], w = first_flat[bk];
        rows[d] = first_row[bk]++;
        if (bk == 0) {
            flat[w] = sources[last];
        } else {
            const i64 before = last - n, width = (i64)1 << bk;
            for (i64 t = 1; t <= width; t++) flat[w + t - 1] = sources[before + t < last ? before + t : last];
        }
        first_flat[bk] = w + ((i64)1 << bk);
        for (i64 t = last - n + 1; t <= last; t++) source_rows[sources[t]] = d;
        const i64 key = keys[gr], column = key / gz, line = column / gy, scan = line / gx;
        i64 *c = coords + d * 4;
        c[3] = key - column * gz - 1;
        c[2] = column - line * gy - 1;
        c[1] = line - scan * gx - 1;
        c[0] = scan;
    }
    Py_END_ALLOW_THREADS
    RETURN_NONE_OR_FAIL;
}

/* Floor division of a by a positive b (Python's //). */
static inline i64 floordiv(i64 a, i64 b) {
    const i64 q = a / b;
    return q - ((a % b != 0) & (a < 0));
}

/* coarse_keys(coords[M, 4], M, factor, dims[3], flatten, keys[M]): keys on the padded grid dims of
 * the coarse cells of (batch, x, y, z) coordinates floored by factor (z set to 0 with flatten). */
static PyObject *coarse_keys(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    BEGIN_ARGS(6);
    INT(m, 1);
    INT(factor, 2);
    INT(flatten, 4);
    IN(i64, coords, 0, m * 4);
    IN(i64, dims, 3, 3);
    OUT(i64, keys, 5, m);
    if (factor < 1) {
        PyErr_SetString(PyExc_ValueError, "coarse_keys: factor must be >= 1");
        goto fail;
    }
    Py_BEGIN_ALLOW_THREADS
    const i64 gx = dims[0], gy = dims[1], gz = dims[2];
    if ((factor & (factor - 1)) == 0) { /* a power of two: floor division is an arithmetic shift */
        const int sh = __builtin_ctzll((u64)factor);
        for (i64 i = 0; i < m; i++) {
            const i64 *c = coords + i * 4;
            const i64 zc = flatten ? 0 : c[3] >> sh;
            keys[i] = ((c[0] * gx + (c[1] >> sh) + 1) * gy + (c[2] >> sh) + 1) * gz + zc + 1;
        }
    } else {
        for (i64 i = 0; i < m; i++) {
            const i64 *c = coords + i * 4;
            const i64 zc = flatten ? 0 : floordiv(c[3], factor);
            keys[i] = ((c[0] * gx + floordiv(c[1], factor) + 1) * gy + floordiv(c[2], factor) + 1) * gz + zc + 1;
        }
    }
    Py_END_ALLOW_THREADS
    RETURN_NONE_OR_FAIL;
}

#define FAST(name, doc) {#name, (PyCFunction)(void (*)(void))name, METH_FASTCALL, doc}
static PyMethodDef methods[] = {
    FAST(points_pass, "points_pass(points, N, C, lo32, hi32, lo64, vs32, vs64, centre, half, scale, use_intensity, "
                      "grid, dims, batch, keep, feats, xyz, keys, point_batch) -> kept count"),
    FAST(group, "group(keys, S, cells, uniq, sources, runs, scratch) -> unique keys"),
    FAST(columns, "columns(keys, M, GZ, run_dxy, R, run_valid, run_first, K, col_start, col_mask, near, bits_of, "
                  "counts, voxel_col, voxel_z, by_count, line, GY, win) -> columns"),
    FAST(count_order, "count_order(counts, M, K, order, rank, hist)"),
    FAST(column_pairs, "column_pairs(col_start, col_mask, near, C, R, voxel_col, voxel_z, bits_of, counts, rank, M, "
                       "run_of, step_of, K, by_count, hist, base, per_offset, chunk_ends, pairs, P', product, P)"),
    FAST(neighbours_merge, "neighbours_merge(keys, M, delta, K, run_first, run_len, R, rows, offsets, counts, "
                           "per_offset) -> pairs"),
    FAST(pair_tables, "pair_tables(rows, offsets, P, counts, order, rank, M, base, chunk_ends, K, pairs, product)"),
    FAST(pool_sizes, "pool_sizes(runs, G, buckets, sizes)"),
    FAST(gather, "gather(table, T, rows, N, out)"),
    FAST(pool, "pool(sources, S, runs, G, order, sizes, B, flat, F, rows, last_of, keys, dims, source_rows, "
               "coords)"),
    FAST(coarse_keys, "coarse_keys(coords, M, factor, dims, flatten, keys)"),
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_preprocess_c",
    "Compiled pre-processing kernels (the loops of scan.runtime.preprocess_compiled).", -1, methods,
};

PyMODINIT_FUNC PyInit__preprocess_c(void) { return PyModule_Create(&module); }
