/* The per-point kernels of scan.runtime._postprocess_c: the classes from the graph's argmax, the
 * grouping around the centroids, the instance filter and join, and the per-point outputs
 * (runtime/_postprocess_c.c says how the module is built and why its floating point matches
 * numpy). */
#include "postprocess_c.h"
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

/* cleanup.filter_instances in one call. instance int32[N] holds 1..k at the member rows (int64[P],
 * ascending) and 0 elsewhere, scores float32[k] the centroid scores. An instance is kept when it
 * has a point, at least min_points of them and a score >= min_score, and at least small_points
 * points or a score >= small_min; kept[k] (0 or 1) says which. Unless every instance is kept
 * (returns 1, nothing written), out (int32[N]) gets 0 everywhere but the members of kept
 * instances, renumbered 1.. in their order, and a member of a dropped one the new number of the
 * nearest kept member of its class (semantic int64[N]) within join_radius (join_nearest_impl; a
 * radius <= 0 joins none). Returns 0 or 1, -1 on memory failure, -2 when a row or id is out of
 * bounds. */
static int filter_impl(const float *xyz, Py_ssize_t n, const int64_t *semantic, const int32_t *instance,
                       const float *scores, Py_ssize_t k, const int64_t *members, Py_ssize_t p, int64_t min_points,
                       float min_score, int64_t small_points, float small_min, double join_radius, int32_t *out,
                       unsigned char *kept, Scratch *s) {
    int64_t *counts = scratch_get(s, sizeof(int64_t) * (k + 1), 1);
    int32_t *new_id = scratch_get(s, sizeof(int32_t) * (k + 1), 0);
    if (!counts || !new_id) return -1;
    for (Py_ssize_t i = 0; i < p; i++) {
        if (members[i] < 0 || members[i] >= n || instance[members[i]] < 1 || instance[members[i]] > k) return -2;
        counts[instance[members[i]]]++;
    }
    int all = 1;
    int32_t next = 0;
    new_id[0] = 0;
    for (Py_ssize_t j = 0; j < k; j++) {
        int64_t c = counts[j + 1];
        float sc = scores[j];
        int keep = (c >= min_points) & (sc >= min_score) & (c > 0) & ((c >= small_points) | (sc >= small_min));
        kept[j] = (unsigned char)keep;
        all &= keep;
        next += keep;
        new_id[j + 1] = keep ? next : 0;
    }
    if (all) return 1;
    memset(out, 0, sizeof(int32_t) * n);
    Py_ssize_t nd = 0, nk = 0;
    for (Py_ssize_t i = 0; i < p; i++) {
        int32_t id = new_id[instance[members[i]]];
        out[members[i]] = id;
        nd += id == 0;
    }
    nk = p - nd;
    if (!(join_radius > 0.0) || nd == 0 || nk == 0) return 0;
    int64_t *drop = scratch_get(s, sizeof(int64_t) * nd, 0), *keep = scratch_get(s, sizeof(int64_t) * nk, 0);
    int64_t *near = scratch_get(s, sizeof(int64_t) * nd, 0);
    if (!drop || !keep || !near) return -1;
    Py_ssize_t a = 0, b = 0;
    for (Py_ssize_t i = 0; i < p; i++) {
        if (out[members[i]]) keep[b++] = members[i];
        else drop[a++] = members[i];
    }
    int rc = join_nearest_impl(xyz, n, drop, nd, keep, nk, semantic, join_radius, near, s);
    if (rc) return rc;
    for (Py_ssize_t i = 0; i < nd; i++) { /* the targets are kept members: no drop row is read after it is written */
        if (near[i] >= 0) out[drop[i]] = out[near[i]];
    }
    return 0;
}

PyObject *filter_kernel(PyObject *self, PyObject *args) {
    Py_buffer xyz, sem, inst, scores, members, out, kept;
    long long min_points, small_points;
    float min_score, small_min;
    double radius;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*LfLfdw*w*", &xyz, &sem, &inst, &scores, &members, &min_points, &min_score,
                          &small_points, &small_min, &radius, &out, &kept)) {
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t n = sem.len / 8, k = scores.len / 4, p = members.len / 8;
    if (sem.len != n * 8 || xyz.len != n * 12 || inst.len != n * 4 || scores.len != k * 4 || members.len != p * 8 ||
        out.len != inst.len || kept.len != k || n >= INT32_MAX || k >= INT32_MAX || !isfinite(radius)) {
        PyErr_SetString(PyExc_ValueError, "filter: expected float32[N < 2^31, 3], int64[N], int32[N], float32[K], "
                        "int64[P], a finite radius, then int32[N], uint8[K]");
    } else {
        int rc;
        Scratch s;
        scratch_begin(&s);
        Py_BEGIN_ALLOW_THREADS
        rc = filter_impl(xyz.buf, n, sem.buf, inst.buf, scores.buf, k, members.buf, p, min_points, min_score,
                         small_points, small_min, radius, out.buf, kept.buf, &s);
        Py_END_ALLOW_THREADS
        scratch_end(&s);
        if (rc == -1) PyErr_NoMemory();
        else result = PyLong_FromLong(rc); /* -2: the caller's numpy code says what is wrong */
    }
    PyBuffer_Release(&xyz);
    PyBuffer_Release(&sem);
    PyBuffer_Release(&inst);
    PyBuffer_Release(&scores);
    PyBuffer_Release(&members);
    PyBuffer_Release(&out);
    PyBuffer_Release(&kept);
    return result;
}

/* For each point (qx[i], qy[i]) the index of the nearest of the k centroids (cx, cy) by float32
 * squared distance (dx*dx + dy*dy), the lowest index on ties: numpy's blocked brute force and its
 * argmin, operation for operation. With SSE2 four centroids at a time: each lane keeps its first
 * minimum, and of the lanes' minima the smallest, then the lowest index, is the first minimum of
 * all (a lane that saw only infinities keeps index 0, numpy's argmin of a row of infinities). */
static void nearest_centroid_impl(const float *qx, const float *qy, Py_ssize_t n, const float *cx, const float *cy,
                                  Py_ssize_t k, int64_t *out) {
    Py_ssize_t k4 = 0;
#if defined(__SSE2__)
    k4 = k & ~(Py_ssize_t)3;
#endif
    for (Py_ssize_t i = 0; i < n; i++) {
        float x = qx[i], y = qy[i], best = INFINITY;
        int64_t arg = 0;
#if defined(__SSE2__)
        if (k4) {
            __m128 vx = _mm_set1_ps(x), vy = _mm_set1_ps(y), vbest = _mm_set1_ps(INFINITY);
            __m128i varg = _mm_setzero_si128(), idx = _mm_setr_epi32(0, 1, 2, 3), four = _mm_set1_epi32(4);
            for (Py_ssize_t j = 0; j < k4; j += 4) {
                __m128 dx = _mm_sub_ps(vx, _mm_loadu_ps(cx + j)), dy = _mm_sub_ps(vy, _mm_loadu_ps(cy + j));
                __m128 d = _mm_add_ps(_mm_mul_ps(dx, dx), _mm_mul_ps(dy, dy));
                __m128 lt = _mm_cmplt_ps(d, vbest);
                vbest = _mm_or_ps(_mm_and_ps(lt, d), _mm_andnot_ps(lt, vbest));
                __m128i lti = _mm_castps_si128(lt);
                varg = _mm_or_si128(_mm_and_si128(lti, idx), _mm_andnot_si128(lti, varg));
                idx = _mm_add_epi32(idx, four);
            }
            float lb[4];
            int32_t la[4];
            _mm_storeu_ps(lb, vbest);
            _mm_storeu_si128((__m128i *)la, varg);
            best = lb[0];
            arg = la[0];
            for (int l = 1; l < 4; l++) {
                if (lb[l] < best || (lb[l] == best && la[l] < arg)) {
                    best = lb[l];
                    arg = la[l];
                }
            }
        }
#endif
        for (Py_ssize_t j = k4; j < k; j++) {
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

PyObject *nearest_centroid_kernel(PyObject *self, PyObject *args) {
    Py_buffer qx, qy, cx, cy, out;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*w*", &qx, &qy, &cx, &cy, &out)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = qx.len / (Py_ssize_t)sizeof(float), k = cx.len / (Py_ssize_t)sizeof(float);
    if (qx.len != n * (Py_ssize_t)sizeof(float) || qy.len != qx.len || cx.len != k * (Py_ssize_t)sizeof(float) ||
        cy.len != cx.len || k == 0 || k >= INT32_MAX || out.len != n * (Py_ssize_t)sizeof(int64_t)) {
        PyErr_SetString(PyExc_ValueError, "nearest_centroid: expected float32[P] twice, float32[1 <= K < 2^31] twice, "
                        "int64[P]");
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

/* postprocess._assign_instances in one call: each thing row t (rows[P] of xyz float32[N, 3] and
 * offs float32[N, 2]) shifted by its offset (float32 adds) goes to the nearest of the k centroids
 * (nearest_centroid_impl); the centroids that get a point are kept (kept[K], 0 or 1) and numbered
 * 1.. in their order, instance[t] (int32[N], 0 elsewhere) takes that number, and every thing row
 * takes its centroid's most frequent class (semantic int64[N], classes 1..nl-1 at the thing rows;
 * the lower class on equal votes), in place. Returns 0, -1 on memory failure, -2 when a row or
 * class is out of bounds, -3 when a shifted position is not finite (nothing is written then). */
static int group_impl(const float *xyz, const float *offs, Py_ssize_t n, const int64_t *rows, Py_ssize_t p,
                      const float *cx, const float *cy, Py_ssize_t k, int64_t *semantic, Py_ssize_t nl,
                      int32_t *instance, unsigned char *kept, Scratch *s) {
    float *qx = scratch_get(s, sizeof(float) * p, 0), *qy = scratch_get(s, sizeof(float) * p, 0);
    int64_t *assign = scratch_get(s, sizeof(int64_t) * p, 0);
    int64_t *votes = scratch_get(s, sizeof(int64_t) * (size_t)k * nl, 1);
    int32_t *new_id = scratch_get(s, sizeof(int32_t) * k, 1);
    if (!qx || !qy || !assign || !votes || !new_id) return -1;
    uint32_t bad = 0;
    for (Py_ssize_t i = 0; i < p; i++) {
        int64_t t = rows[i];
        if (t < 0 || t >= n || semantic[t] < 1 || semantic[t] >= nl) return -2;
        qx[i] = xyz[3 * t] + offs[2 * t];
        qy[i] = xyz[3 * t + 1] + offs[2 * t + 1];
        uint32_t ux, uy;
        memcpy(&ux, qx + i, 4);
        memcpy(&uy, qy + i, 4);
        bad |= ((ux & 0x7f800000U) == 0x7f800000U) | ((uy & 0x7f800000U) == 0x7f800000U);
    }
    if (bad) return -3;
    nearest_centroid_impl(qx, qy, p, cx, cy, k, assign);
    for (Py_ssize_t i = 0; i < p; i++) {
        new_id[assign[i]] = 1;
        votes[assign[i] * nl + semantic[rows[i]]]++;
    }
    int32_t next = 0;
    for (Py_ssize_t j = 0; j < k; j++) {
        kept[j] = (unsigned char)new_id[j];
        next += new_id[j];
        new_id[j] = next;
        const int64_t *v = votes + j * nl; /* the first maximum: the lower class */
        Py_ssize_t best = 0;
        for (Py_ssize_t c = 1; c < nl; c++) best = v[c] > v[best] ? c : best;
        votes[j * nl] = best; /* slot 0 (never a class) keeps the majority */
    }
    memset(instance, 0, sizeof(int32_t) * n);
    for (Py_ssize_t i = 0; i < p; i++) {
        instance[rows[i]] = new_id[assign[i]];
        semantic[rows[i]] = votes[assign[i] * nl];
    }
    return 0;
}

PyObject *group_kernel(PyObject *self, PyObject *args) {
    Py_buffer xyz, offs, rows, cx, cy, sem, inst, kept;
    Py_ssize_t nl;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*nw*w*w*", &xyz, &offs, &rows, &cx, &cy, &nl, &sem, &inst, &kept)) {
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t n = sem.len / 8, p = rows.len / 8, k = cx.len / 4;
    if (sem.len != n * 8 || xyz.len != n * 12 || offs.len != n * 8 || rows.len != p * 8 || cx.len != k * 4 ||
        cy.len != cx.len || k == 0 || k >= INT32_MAX || inst.len != n * 4 || kept.len != k || nl < 2 ||
        nl > (1 << 16)) {
        PyErr_SetString(PyExc_ValueError, "group: expected float32[N, 3], float32[N, 2], int64[P], float32[K >= 1] "
                        "twice, 2 <= L <= 65536 classes + 1, int64[N], int32[N], uint8[K]");
    } else {
        int rc;
        Scratch s;
        scratch_begin(&s);
        Py_BEGIN_ALLOW_THREADS
        rc = group_impl(xyz.buf, offs.buf, n, rows.buf, p, cx.buf, cy.buf, k, sem.buf, nl, inst.buf, kept.buf, &s);
        Py_END_ALLOW_THREADS
        scratch_end(&s);
        if (rc == -1) PyErr_NoMemory();
        else if (rc == -2) PyErr_SetString(PyExc_ValueError, "group: a row or a class is out of bounds");
        else result = PyLong_FromLong(rc);
    }
    PyBuffer_Release(&xyz);
    PyBuffer_Release(&offs);
    PyBuffer_Release(&rows);
    PyBuffer_Release(&cx);
    PyBuffer_Release(&cy);
    PyBuffer_Release(&sem);
    PyBuffer_Release(&inst);
    PyBuffer_Release(&kept);
    return result;
}

/* semantic[i] = argmax[i] + 1 and the rows i whose class is a thing (is_thing[argmax[i] + 1], a
 * table of nl bytes: argmax in 0..nl-2) into things, ascending; returns how many, or -1 when an
 * argmax lies outside 0..nl-2. One pass, branch-free. */
static Py_ssize_t classes_impl(const int64_t *argmax, Py_ssize_t n, const unsigned char *is_thing, Py_ssize_t nl,
                               int64_t *semantic, int64_t *things) {
    Py_ssize_t p = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        int64_t s = argmax[i] + 1;
        if (s < 1 || s >= nl) return -1;
        semantic[i] = s;
        things[p] = i;
        p += is_thing[s] != 0;
    }
    return p;
}

PyObject *classes_kernel(PyObject *self, PyObject *args) {
    Py_buffer am, lut, sem, th;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*w*w*", &am, &lut, &sem, &th)) return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = am.len / 8;
    if (am.len != n * 8 || sem.len != am.len || th.len != am.len) {
        PyErr_SetString(PyExc_ValueError, "classes: expected int64[N], uint8[L], int64[N] twice");
    } else {
        Py_ssize_t p;
        Py_BEGIN_ALLOW_THREADS
        p = classes_impl(am.buf, n, lut.buf, lut.len, sem.buf, th.buf);
        Py_END_ALLOW_THREADS
        result = PyLong_FromSsize_t(p);
    }
    PyBuffer_Release(&am);
    PyBuffer_Release(&lut);
    PyBuffer_Release(&sem);
    PyBuffer_Release(&th);
    return result;
}

/* The per-point outputs of a scan of n points: label words (uint32), classes and instances
 * (int64), confidences (float32); point kept[j] gets instance[j] << 16 | id(semantic[j]) and
 * confidence[j], point fill[k] the class id(fill_cls[k]) (instance 0, confidence 0), every other
 * point 0; id(s) is lut[s] (nl entries) or, without a table (nl == 0), s itself. One pass over
 * all outputs where the kept and the fill points ascend (assemble_ascending), else one pass per
 * output. Returns 0, -1 when an index lies outside 0..n-1, -2 when a class lies outside the table. */
/* Points a .. b-1 of the outputs: 0, but the fill points among them (from fill[*k] on, ascending)
 * take their class. Returns 0, or -1 where the fill is not ascending, leaves the outputs or holds
 * a class outside the table (assemble_impl's general path then says which). */
static int assemble_gap(Py_ssize_t a, Py_ssize_t b, const int64_t *fill, const int64_t *fill_cls, Py_ssize_t k,
                        Py_ssize_t *next, const int64_t *lut, Py_ssize_t nl, uint32_t *labels, int64_t *sem_out,
                        int64_t *inst_out, float *conf_out) {
    for (Py_ssize_t i = a; i < b; i++) {
        labels[i] = 0;
        sem_out[i] = inst_out[i] = 0;
        conf_out[i] = 0.0f;
    }
    for (; *next < k && fill[*next] < b; ++*next) {
        int64_t t = fill[*next], s = fill_cls[*next];
        if (t < a || (nl && (s < 0 || s >= nl))) return -1;
        uint32_t w = (uint32_t)(nl ? lut[s] : s);
        labels[t] = w;
        sem_out[t] = w & 0xFFFF;
        inst_out[t] = w >> 16;
    }
    return 0;
}

/* assemble_impl where the kept and the fill points ascend (the predictor's): each output written
 * once, in order. Returns 0, or -1 where they do not (or an index or class is out of bounds). */
static int assemble_ascending(Py_ssize_t n, const int64_t *kept, const int64_t *semantic, const int32_t *instance,
                              const float *conf, Py_ssize_t m, const int64_t *fill, const int64_t *fill_cls,
                              Py_ssize_t k, const int64_t *lut, Py_ssize_t nl, uint32_t *labels, int64_t *sem_out,
                              int64_t *inst_out, float *conf_out) {
    Py_ssize_t done = 0, next = 0; /* points 0 .. done-1 written; fill[next] the next fill point */
    for (Py_ssize_t j = 0; j < m; j++) {
        int64_t t = kept[j], s = semantic[j];
        if (t < done || t >= n || (nl && (s < 0 || s >= nl))) return -1;
        if (t > done && assemble_gap(done, t, fill, fill_cls, k, &next, lut, nl, labels, sem_out, inst_out, conf_out)) {
            return -1;
        }
        if (next < k && fill[next] == t) return -1; /* a point both kept and filled */
        uint32_t w = (uint32_t)instance[j] << 16 | (uint32_t)(nl ? lut[s] : s);
        labels[t] = w;
        sem_out[t] = w & 0xFFFF;
        inst_out[t] = w >> 16;
        conf_out[t] = conf[j];
        done = t + 1;
    }
    if (assemble_gap(done, n, fill, fill_cls, k, &next, lut, nl, labels, sem_out, inst_out, conf_out)) return -1;
    return next == k ? 0 : -1;
}

static int assemble_impl(Py_ssize_t n, const int64_t *kept, const int64_t *semantic, const int32_t *instance,
                         const float *conf, Py_ssize_t m, const int64_t *fill, const int64_t *fill_cls, Py_ssize_t k,
                         const int64_t *lut, Py_ssize_t nl, uint32_t *labels, int64_t *sem_out, int64_t *inst_out,
                         float *conf_out) {
    if (assemble_ascending(n, kept, semantic, instance, conf, m, fill, fill_cls, k, lut, nl, labels, sem_out, inst_out,
                           conf_out) == 0) {
        return 0;
    }
    memset(labels, 0, sizeof(uint32_t) * n);
    memset(conf_out, 0, sizeof(float) * n);
    for (Py_ssize_t j = 0; j < m; j++) {
        int64_t s = semantic[j];
        if (kept[j] < 0 || kept[j] >= n) return -1;
        if (nl && (s < 0 || s >= nl)) return -2;
        labels[kept[j]] = (uint32_t)instance[j] << 16 | (uint32_t)(nl ? lut[s] : s);
        conf_out[kept[j]] = conf[j];
    }
    for (Py_ssize_t j = 0; j < k; j++) {
        int64_t s = fill_cls[j];
        if (fill[j] < 0 || fill[j] >= n) return -1;
        if (nl && (s < 0 || s >= nl)) return -2;
        labels[fill[j]] = (uint32_t)(nl ? lut[s] : s);
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        sem_out[i] = labels[i] & 0xFFFF;
        inst_out[i] = labels[i] >> 16;
    }
    return 0;
}

PyObject *assemble_kernel(PyObject *self, PyObject *args) {
    Py_buffer b[11];
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*w*w*w*w*", &b[0], &b[1], &b[2], &b[3], &b[4], &b[5], &b[6], &b[7],
                          &b[8], &b[9], &b[10])) {
        return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t m = b[0].len / 8, k = b[4].len / 8, nl = b[6].len / 8, n = b[7].len / 4;
    if (b[0].len != m * 8 || b[1].len != m * 8 || b[2].len != m * 4 || b[3].len != m * 4 || b[4].len != k * 8 ||
        b[5].len != k * 8 || b[6].len != nl * 8 || b[7].len != n * 4 || b[8].len != n * 8 || b[9].len != n * 8 ||
        b[10].len != n * 4) {
        PyErr_SetString(PyExc_ValueError, "assemble: expected int64[M], int64[M], int32[M], float32[M], int64[K] "
                        "twice, int64[L], then uint32[N], int64[N] twice, float32[N]");
    } else {
        int rc;
        Py_BEGIN_ALLOW_THREADS
        rc = assemble_impl(n, b[0].buf, b[1].buf, b[2].buf, b[3].buf, m, b[4].buf, b[5].buf, k, b[6].buf, nl, b[7].buf,
                           b[8].buf, b[9].buf, b[10].buf);
        Py_END_ALLOW_THREADS
        if (rc == -1) PyErr_SetString(PyExc_ValueError, "assemble: a point index is out of bounds");
        else if (rc == -2) PyErr_SetString(PyExc_ValueError, "assemble: a class lies outside the id table");
        else result = Py_NewRef(Py_None);
    }
    for (int i = 0; i < 11; i++) PyBuffer_Release(&b[i]);
    return result;
}
