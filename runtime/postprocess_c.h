/* Shared by the translation units of scan.runtime._postprocess_c: the includes, the scratch
 * arena (runtime/_postprocess_c.c) and the Python-level kernels of the other units. */
#ifndef SCAN_POSTPROCESS_C_H
#define SCAN_POSTPROCESS_C_H
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif
#ifndef M_PI_2
#define M_PI_2 1.57079632679489661923
#endif

/* Scratch memory of one kernel call (runtime/_postprocess_c.c says why and how). */
#define SCRATCH_EXTRA 16
typedef struct {
    char *base;
    size_t cap, used, need;
    void *extra[SCRATCH_EXTRA];
    int n_extra, owned;
} Scratch;

void scratch_begin(Scratch *s);
void *scratch_get(Scratch *s, size_t n, int zero);
void scratch_end(Scratch *s);

/* runtime/_postprocess_c.c: the nearest kept point of the same class within a radius, for each
 * dropped point (0, -1 on memory failure, -2 for a row out of bounds) */
int join_nearest_impl(const float *xyz, Py_ssize_t n, const int64_t *drop, Py_ssize_t nd, const int64_t *kept,
                      Py_ssize_t nk, const int64_t *label, double radius, int64_t *out, Scratch *s);
/* runtime/postprocess_instances.c */
PyObject *classes_kernel(PyObject *self, PyObject *args);
PyObject *nearest_centroid_kernel(PyObject *self, PyObject *args);
PyObject *group_kernel(PyObject *self, PyObject *args);
PyObject *filter_kernel(PyObject *self, PyObject *args);
PyObject *assemble_kernel(PyObject *self, PyObject *args);
/* runtime/postprocess_ground.c */
PyObject *ground_height(PyObject *self, PyObject *args);
/* runtime/postprocess_cells.c */
/* A buffer's struct format without its byte-order prefix ("B" when it gives none), so that a
 * native int64 reads "q" or "l" and a float32 "f" whichever prefix numpy wrote. */
static inline const char *native_format(const Py_buffer *b) {
    const char *fmt = b->format ? b->format : "B";
    return (*fmt == '<' || *fmt == '=' || *fmt == '@') ? fmt + 1 : fmt;
}

PyObject *bev_cells(PyObject *self, PyObject *args);
PyObject *nms_cells(PyObject *self, PyObject *args);
PyObject *points_summary(PyObject *self, PyObject *args);

#endif
