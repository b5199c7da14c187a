/* The centroid cells and the input summary of scan.runtime._postprocess_c (runtime/_postprocess_c.c
 * says how the module is built and why its floating point matches numpy). */
#include "postprocess_c.h"
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

/* ----- the centroid cells: postprocess._check_heatmap's grid checks and the max-pool NMS ------ */

/* The linear cells ix * h + iy of the m (ix, iy) pairs (int64 [M, 2] at strides s0, s1 bytes: a
 * column slice is read in place) into lin. Returns 0, 1 when a pair lies off the w x h grid, 2
 * when a cell is listed twice (the caller words either error), -1 on memory failure. */
static int bev_cells_impl(const char *coords, Py_ssize_t s0, Py_ssize_t s1, Py_ssize_t m, int64_t w, int64_t h,
                          int64_t *lin, Scratch *s) {
    int off = 0;
    for (Py_ssize_t i = 0; i < m; i++) { /* selects, not branches */
        int64_t x, y;
        memcpy(&x, coords + i * s0, sizeof x);
        memcpy(&y, coords + i * s0 + s1, sizeof y);
        off |= (x < 0) | (x >= w) | (y < 0) | (y >= h);
        lin[i] = (int64_t)((uint64_t)x * (uint64_t)h + (uint64_t)y); /* wraps off the grid: unused then */
    }
    if (off) return 1;
    unsigned char *seen = scratch_get(s, (size_t)(w * h), 1);
    if (!seen) return -1;
    int dup = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        dup |= seen[lin[i]];
        seen[lin[i]] = 1;
    }
    return dup ? 2 : 0;
}

PyObject *bev_cells(PyObject *self, PyObject *args) {
    PyObject *obj;
    Py_buffer coords, lin;
    Py_ssize_t w, h;
    (void)self;
    if (!PyArg_ParseTuple(args, "Onnw*", &obj, &w, &h, &lin)) return NULL;
    if (PyObject_GetBuffer(obj, &coords, PyBUF_RECORDS_RO) != 0) {
        PyBuffer_Release(&lin);
        return NULL;
    }
    PyObject *result = NULL;
    const char *fmt = native_format(&coords);
    Py_ssize_t m = lin.len / (Py_ssize_t)sizeof(int64_t);
    if (lin.len != m * (Py_ssize_t)sizeof(int64_t) || coords.ndim != 2 || coords.shape[0] != m ||
        coords.shape[1] != 2 || coords.itemsize != 8 || (strcmp(fmt, "q") != 0 && strcmp(fmt, "l") != 0) || w < 1 ||
        h < 1 || w > (1 << 20) || h > (1 << 20)) {
        PyErr_SetString(PyExc_ValueError, "bev_cells: expected int64[M, 2] (any strides), 1 <= w, h <= 2^20, int64[M]");
    } else {
        int rc;
        Scratch s;
        scratch_begin(&s);
        Py_BEGIN_ALLOW_THREADS
        rc = bev_cells_impl(coords.buf, coords.strides[0], coords.strides[1], m, w, h, lin.buf, &s);
        Py_END_ALLOW_THREADS
        scratch_end(&s);
        if (rc == -1) PyErr_NoMemory();
        else result = PyLong_FromLong(rc);
    }
    PyBuffer_Release(&coords);
    PyBuffer_Release(&lin);
    return result;
}

/* The cells (heat float32[M] at the distinct linear cells lin, ix * h + iy, on the w x h grid)
 * that no occupied cell of the kernel x kernel window centred on them exceeds, with a score above
 * thr (float32 comparisons): their indices, ascending, into keep. Returns how many, -1 on memory
 * failure. A cell equal to the window's maximum is kept, as numpy's heat >= pooled keeps it. */
static Py_ssize_t nms_cells_impl(const float *heat, const int64_t *lin, Py_ssize_t m, int64_t w, int64_t h, int64_t r,
                                 float thr, int64_t *keep, Scratch *s) {
    float *grid = scratch_get(s, sizeof(float) * (size_t)(w * h), 0);
    if (!grid) return -1;
    for (int64_t c = 0; c < w * h; c++) grid[c] = -INFINITY;
    for (Py_ssize_t i = 0; i < m; i++) grid[lin[i]] = heat[i];
    Py_ssize_t k = 0;
    for (Py_ssize_t i = 0; i < m; i++) {
        float v = heat[i];
        if (!(v > thr)) continue;
        int64_t ix = lin[i] / h, iy = lin[i] - ix * h, greater = 0;
        int64_t x0 = ix - r < 0 ? 0 : ix - r, x1 = ix + r >= w ? w - 1 : ix + r;
        int64_t y0 = iy - r < 0 ? 0 : iy - r, y1 = iy + r >= h ? h - 1 : iy + r;
        for (int64_t x = x0; x <= x1; x++) {
            const float *row = grid + x * h;
            for (int64_t y = y0; y <= y1; y++) greater |= row[y] > v;
        }
        keep[k] = i;
        k += !greater;
    }
    return k;
}

PyObject *nms_cells(PyObject *self, PyObject *args) {
    Py_buffer heat, lin, keep;
    Py_ssize_t w, h, kernel;
    double thr;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*nnndw*", &heat, &lin, &w, &h, &kernel, &thr, &keep)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t m = lin.len / (Py_ssize_t)sizeof(int64_t);
    if (lin.len != m * (Py_ssize_t)sizeof(int64_t) || heat.len != m * (Py_ssize_t)sizeof(float) ||
        keep.len != lin.len || w < 1 || h < 1 || w > (1 << 20) || h > (1 << 20) || kernel < 1 || kernel % 2 == 0) {
        PyErr_SetString(PyExc_ValueError, "nms_cells: expected float32[M], int64[M] cells of the w x h grid, an odd "
                        "kernel, int64[M]");
    } else {
        Py_ssize_t k;
        Scratch s;
        scratch_begin(&s);
        Py_BEGIN_ALLOW_THREADS
        k = nms_cells_impl(heat.buf, lin.buf, m, w, h, kernel / 2, (float)thr, keep.buf, &s);
        Py_END_ALLOW_THREADS
        scratch_end(&s);
        if (k < 0) PyErr_NoMemory();
        else result = PyLong_FromSsize_t(k);
    }
    PyBuffer_Release(&heat);
    PyBuffer_Release(&lin);
    PyBuffer_Release(&keep);
    return result;
}

/* ----- the input summary: inputs.prepare_points' two passes in one -------------------------- */

#if defined(__SSE2__)
/* points_summary_impl's packed rows four at a time: into *lo, *hi (the intensity keys' extremes),
 * *cnt0 and *cntf (the counts), from their values so far; returns how many rows it took. */
static Py_ssize_t summary_sse2(const uint32_t *u, Py_ssize_t n, int32_t *lo, int32_t *hi, int32_t *cnt0,
                               int32_t *cntf) {
    /* Four rows at a time, transposed into x, y, z and intensity lanes: the same tests and
     * selects per lane (SSE2 has no 32-bit min or max: a compare and a select), then the lanes'
     * counts, minimum and maximum. */
    __m128i vlo = _mm_set1_epi32(INT32_MAX), vhi = _mm_set1_epi32(INT32_MIN), v0 = _mm_setzero_si128();
    __m128i vf = _mm_setzero_si128(), expo = _mm_set1_epi32(0x7f800000), zero = _mm_setzero_si128();
    Py_ssize_t i = 0;
    for (; i + 4 <= n; i += 4) {
        __m128 r0 = _mm_loadu_ps((const float *)(u + 4 * i)), r1 = _mm_loadu_ps((const float *)(u + 4 * i + 4));
        __m128 r2 = _mm_loadu_ps((const float *)(u + 4 * i + 8)), r3 = _mm_loadu_ps((const float *)(u + 4 * i + 12));
        _MM_TRANSPOSE4_PS(r0, r1, r2, r3);
        __m128i x = _mm_castps_si128(r0), y = _mm_castps_si128(r1), z = _mm_castps_si128(r2);
        __m128i v = _mm_castps_si128(r3);
        __m128i at0 = _mm_cmpeq_epi32(_mm_slli_epi32(_mm_or_si128(_mm_or_si128(x, y), z), 1), zero);
        __m128i ok = _mm_andnot_si128(_mm_or_si128(at0, _mm_cmpeq_epi32(_mm_and_si128(v, expo), expo)),
                                      _mm_set1_epi32(-1));
        __m128i key = _mm_xor_si128(v, _mm_srli_epi32(_mm_srai_epi32(v, 31), 1));
        v0 = _mm_sub_epi32(v0, at0);
        vf = _mm_sub_epi32(vf, ok);
        __m128i a = _mm_or_si128(_mm_and_si128(ok, key), _mm_andnot_si128(ok, _mm_set1_epi32(INT32_MAX)));
        __m128i b = _mm_or_si128(_mm_and_si128(ok, key), _mm_andnot_si128(ok, _mm_set1_epi32(INT32_MIN)));
        __m128i lt = _mm_cmplt_epi32(a, vlo), gt = _mm_cmpgt_epi32(b, vhi);
        vlo = _mm_or_si128(_mm_and_si128(lt, a), _mm_andnot_si128(lt, vlo));
        vhi = _mm_or_si128(_mm_and_si128(gt, b), _mm_andnot_si128(gt, vhi));
    }
    int32_t l[4], h[4], c0[4], cf[4];
    _mm_storeu_si128((__m128i *)l, vlo);
    _mm_storeu_si128((__m128i *)h, vhi);
    _mm_storeu_si128((__m128i *)c0, v0);
    _mm_storeu_si128((__m128i *)cf, vf);
    for (int k = 0; k < 4; k++) {
        *lo = l[k] < *lo ? l[k] : *lo;
        *hi = h[k] > *hi ? h[k] : *hi;
        *cnt0 += c0[k];
        *cntf += cf[k];
    }
    return i;
}
#endif

/* Over the n rows of float32 points (x, y, z, intensity at strides s0, s1): how many lie at
 * exactly (0, 0, 0) (the no-return marker; -0.0 counts, NaN does not, as numpy's ==), and over the
 * other rows how many intensities are finite, with their minimum and maximum (+inf / -inf when
 * none is). Branch-free: the marker and finiteness tests select, they do not jump. */
static void points_summary_impl(const char *base, Py_ssize_t n, Py_ssize_t s0, Py_ssize_t s1, int64_t *origin,
                                int64_t *finite, float *lo, float *hi) {
    int64_t no = 0, nf = 0;
    float mn = INFINITY, mx = -INFINITY;
    if (s1 == (Py_ssize_t)sizeof(float) && s0 == 4 * (Py_ssize_t)sizeof(float) && n < INT32_MAX) {
        /* Packed x, y, z, intensity rows (a .bin scan): the intensity's bits as an int32 ordered as
         * the floats are, so that the minimum and maximum are integer selects (SIMD lanes). */
        const uint32_t *u = (const uint32_t *)base;
        int32_t lo = INT32_MAX, hi = INT32_MIN, cnt0 = 0, cntf = 0;
        Py_ssize_t i = 0;
#if defined(__SSE2__)
        i = summary_sse2(u, n, &lo, &hi, &cnt0, &cntf);
#endif
        for (; i < n; i++) {
            uint32_t x = u[4 * i] << 1, y = u[4 * i + 1] << 1, z = u[4 * i + 2] << 1, v = u[4 * i + 3];
            int32_t at0 = (x | y | z) == 0; /* +0 or -0 on every axis */
            int32_t ok = !at0 & ((v & 0x7f800000U) != 0x7f800000U);
            int32_t key = (int32_t)(v ^ ((uint32_t)((int32_t)v >> 31) >> 1)); /* order of the floats */
            cnt0 += at0;
            cntf += ok;
            int32_t a = ok ? key : INT32_MAX, b = ok ? key : INT32_MIN;
            lo = a < lo ? a : lo;
            hi = b > hi ? b : hi;
        }
        no = cnt0;
        nf = cntf;
        if (nf) {
            uint32_t a = (uint32_t)(lo ^ (int32_t)((uint32_t)(lo >> 31) >> 1)), b = (uint32_t)(hi ^ (int32_t)((uint32_t)(hi >> 31) >> 1));
            memcpy(&mn, &a, sizeof mn);
            memcpy(&mx, &b, sizeof mx);
        }
        n = 0; /* done */
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        const char *r = base + i * s0;
        float x = *(const float *)r, y = *(const float *)(r + s1), z = *(const float *)(r + 2 * s1);
        float v = *(const float *)(r + 3 * s1);
        uint32_t u;
        memcpy(&u, &v, sizeof u);
        int at0 = (x == 0.0f) & (y == 0.0f) & (z == 0.0f);
        int ok = !at0 & ((u & 0x7f800000U) != 0x7f800000U);
        no += at0;
        nf += ok;
        float a = ok ? v : INFINITY, b = ok ? v : -INFINITY;
        mn = a < mn ? a : mn;
        mx = b > mx ? b : mx;
    }
    *origin = no;
    *finite = nf;
    *lo = mn;
    *hi = mx;
}

PyObject *points_summary(PyObject *self, PyObject *args) {
    PyObject *obj;
    Py_buffer v;
    (void)self;
    if (!PyArg_ParseTuple(args, "O", &obj)) return NULL;
    if (PyObject_GetBuffer(obj, &v, PyBUF_RECORDS_RO) != 0) return NULL;
    PyObject *result = NULL;
    const char *fmt = native_format(&v);
    if (v.ndim != 2 || v.shape[1] < 4 || v.itemsize != 4 || strcmp(fmt, "f") != 0) {
        PyErr_SetString(PyExc_ValueError, "points_summary: expected float32[N, >=4]");
    } else {
        int64_t origin, finite;
        float lo, hi;
        Py_BEGIN_ALLOW_THREADS
        points_summary_impl(v.buf, v.shape[0], v.strides[0], v.strides[1], &origin, &finite, &lo, &hi);
        Py_END_ALLOW_THREADS
        result = Py_BuildValue("LLdd", (long long)origin, (long long)finite, (double)lo, (double)hi);
    }
    PyBuffer_Release(&v);
    return result;
}
